"""The deprecated top-level name ``solvers``: it is ``harness.solvers`` (see :mod:`harness.deprecated`)."""

from harness.deprecated import alias

alias(__name__, "harness.solvers")
