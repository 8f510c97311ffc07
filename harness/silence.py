"""Capture what solvers print: bonmin ignores its print options.

Its messages reach two places: the C-level stdout (file descriptor 1) and, through
CasADi's output stream, Python's ``sys.stdout``. Both are redirected.
"""

from __future__ import annotations

import contextlib
import ctypes
import io
import os
import sys
import tempfile
from collections.abc import Iterator

libc = ctypes.CDLL(None)


@contextlib.contextmanager
def captured_stdout() -> Iterator[list[str]]:
    """Redirect fd 1 and ``sys.stdout``; the yielded list receives the captured text."""
    sys.stdout.flush()
    libc.fflush(None)
    out: list[str] = []
    saved = os.dup(1)
    python_level = io.StringIO()
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            with contextlib.redirect_stdout(python_level):
                yield out
        finally:
            libc.fflush(None)
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace") + python_level.getvalue())
