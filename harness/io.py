"""Small I/O mechanisms every part of the harness shares: atomic writes, JSON Lines, versions.

One place, so that every file the harness writes survives a crash the same way, every
JSON Lines input is read with the same per-line errors, and every result records the
same package versions. Nothing here imports click: the library raises :class:`InputError`
and the command line turns it into its own error.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from collections.abc import Iterable, Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from harness.errors import HarnessError

#: the packages a result depends on, recorded in dataset manifests, checkpoints and run.json
VERSIONED = ("rmpc-harness", "numpy", "scipy", "casadi", "torch", "pyarrow", "onnxruntime", "matplotlib")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: mkstemp creates files 0600; a replaced file gets the mode ``open()`` would have given it
_FILE_MODE = 0o666 & ~_umask()


class InputError(HarnessError):
    """An input file that cannot be read at all (missing, unreadable, not UTF-8)."""


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` so that a crash leaves either the old or the new file, never half.

    The temporary file gets a unique name in the same directory (``mkstemp``, which never
    follows an existing symlink, so a planted link cannot redirect the write); it is
    fsynced, renamed over ``path`` and the directory is fsynced so the rename survives a
    power cut. On any failure the temporary file is removed.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), _FILE_MODE)
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_text_atomic(path: Path, text: str) -> None:
    """:func:`write_atomic` of ``text`` as UTF-8."""
    write_atomic(path, text.encode("utf-8"))


def read_jsonl(path: Path) -> Iterator[tuple[int, dict[str, Any] | None, str | None]]:
    """``(line_number, object, error)`` per non-blank line; a bad line yields its error, not a crash.

    A file that cannot be read at all raises :class:`InputError` with a one-line message.
    """
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise InputError(f"cannot read {path}: not UTF-8 text (byte {err.start})") from None
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            yield number, None, f"not valid JSON ({err.msg})"
            continue
        if not isinstance(obj, dict):
            yield number, None, "expected a JSON object"
            continue
        yield number, obj, None


def package_versions(names: Iterable[str]) -> dict[str, str]:
    """``{name: version}``; a package that is not installed says so instead of failing."""
    out = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def versions() -> dict[str, str]:
    """Python and :data:`VERSIONED`: what a result (dataset, checkpoint, run) was made with."""
    return {"python": platform.python_version(), **package_versions(VERSIONED)}
