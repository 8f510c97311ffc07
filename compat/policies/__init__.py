"""The deprecated top-level name ``policies``: it is ``harness.policies`` (see :mod:`harness.deprecated`)."""

from harness.deprecated import alias

alias(__name__, "harness.policies")
