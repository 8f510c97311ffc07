"""The error every domain module raises for bad input or an unusable file.

The CLI maps :class:`HarnessError` (and its subclasses in the problems, solvers, policies,
dataset and checks modules) to a one-line ``Error: ...`` and exit code 2, in one place.
"""

from __future__ import annotations


class HarnessError(ValueError):
    """Bad input or a file that cannot be used: the CLI prints one line and exits 2."""


class VerifyError(HarnessError):
    """Bad input to a verify run (unknown check, mismatched problems, bad files...): nothing ran."""
