"""Small I/O mechanisms every part of the harness shares: atomic writes, JSON Lines, strict JSON,
the cache root.

One place, so that every file the harness writes survives a crash the same way, every
JSON Lines input is read with the same per-line errors. Nothing here imports click: the library
raises :class:`InputError` and the command line turns it into its own error.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import platformdirs

from harness.errors import HarnessError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: mkstemp creates files 0600; a replaced file gets the mode ``open()`` would have given it
_FILE_MODE = 0o666 & ~_umask()


class InputError(HarnessError):
    """An input file that cannot be read at all (missing, unreadable, not UTF-8)."""


class OutputError(HarnessError):
    """An output path that cannot be written (a file in the way, a folder, no permission)."""


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _probe(folder: Path, what: str, path: Path) -> None:
    """Create and remove a file in ``folder``: read-only file systems and permissions show now."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".harness-probe-")
    except OSError as err:
        raise OutputError(f"{what} {path}: cannot write to {folder} ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(probe)


def writable_dir(path: Path, what: str = "output directory") -> None:
    """:class:`OutputError` unless ``path`` is, or can be made, a folder files can be written to."""
    path = Path(path)
    base = _nearest_existing(path)
    if not base.is_dir():
        raise OutputError(f"{what} {path}: {base} is not a directory")
    _probe(base, what, path)


def writable_file(path: Path, what: str = "output file", ours: Callable[[Path], bool] | None = None) -> None:
    """:class:`OutputError` unless a file can be written at ``path`` (missing folders are made on save).

    With ``ours``, an existing file is replaced only if ``ours(path)`` says the harness wrote it
    (an earlier export, checkpoint or log): a user's file named by mistake is never overwritten.
    """
    path = Path(path)
    if path.is_dir() or os.fspath(path).endswith(os.sep):
        raise OutputError(f"{what} {path} is a directory")
    writable_dir(path.parent, what)
    if ours is not None and path.exists() and not ours(path):
        raise OutputError(
            f"{what} {path} exists and was not written by the harness; move it or choose another"
        )


def linked_part(root: Path, path: Path) -> Path | None:
    """The first of the folders below ``root`` down to ``path`` (itself included) that exists and is
    a symbolic link, or None. ``root`` is the output the user named; what the harness makes inside
    it is never reached through a link (a planted one would send the writes to the user's files)."""
    rel = Path(os.path.relpath(path, root))
    for i in range(1, len(rel.parts) + 1):
        part = Path(root).joinpath(*rel.parts[:i])
        if part.is_symlink():
            return part
    return None


def make_folder(root: Path, folder: Path, what: str = "output folder") -> Path:
    """Make ``folder`` (``root`` or inside it) and the folders between; :class:`OutputError` with one
    line, before anything is made, when one below ``root`` is a link (:func:`linked_part`) or a
    file is in the way."""
    root, folder = Path(root), Path(folder)
    link = linked_part(root, folder)
    if link is not None:
        raise OutputError(f"{what} {link} is a symbolic link; the harness does not write through one")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{what} {folder}: cannot make it ({err.strerror or err})") from None
    return folder


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` so that a crash leaves either the old or the new file, never half.

    The temporary file gets a unique name in the same directory (``mkstemp``, which never
    follows an existing symlink, so a planted link cannot redirect the write); it is
    fsynced, renamed over ``path`` and the directory is fsynced so the rename survives a
    power cut. On any failure the temporary file is removed. Missing folders are made (what
    :func:`writable_file` promises).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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


def read_text(path: Path) -> str:
    """A UTF-8 text file, or :class:`InputError` with one line (missing, a folder, not UTF-8...)."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror or err}") from None
    except UnicodeDecodeError as err:
        raise InputError(f"cannot read {path}: not UTF-8 text (byte {err.start})") from None


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object whose keys are unique: a repeated key would let a file say two things."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"key {key!r} appears twice in one object")
        out[key] = value
    return out


def loads(text: str) -> Any:
    """``json.loads`` whose every failure is a ``ValueError``: deep nesting (a RecursionError)
    and a key repeated in one object (which ``json.loads`` resolves silently, last one wins)."""
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except RecursionError:
        raise ValueError("nested too deeply") from None


def read_json(path: Path) -> Any:
    """A JSON file's value, or :class:`InputError` with one line; the caller checks its shape."""
    try:
        return loads(read_text(path))
    except ValueError as err:
        raise InputError(f"{path} is not valid JSON ({getattr(err, 'msg', err)})") from None


def read_jsonl(path: Path) -> Iterator[tuple[int, dict[str, Any] | None, str | None]]:
    """``(line_number, object, error)`` per non-blank line; a bad line yields its error, not a crash.

    A file that cannot be read at all raises :class:`InputError` with a one-line message.
    """
    lines = read_text(path).splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = loads(line)
        except ValueError as err:
            yield number, None, f"not valid JSON ({getattr(err, 'msg', err)})"
            continue
        if not isinstance(obj, dict):
            yield number, None, "expected a JSON object"
            continue
        yield number, obj, None


def _finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (numpy's too) replaced by None, numpy values and paths plain."""
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite_or_none(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def strict_json(obj: Any, **dumps_kwargs: Any) -> str:
    """``json.dumps`` that writes standard JSON: NaN and +-inf become null (never ``Infinity``)."""
    return json.dumps(_finite_or_none(obj), allow_nan=False, **dumps_kwargs)


def user_cache_root() -> Path:
    """The harness's folder in the platform's user cache directory (platformdirs:
    ``$XDG_CACHE_HOME/rmpc-harness`` on Linux, ``~/.cache/rmpc-harness`` when that is unset): the one
    default root of the closed-loop, acados and native caches (each has its own override variable)."""
    return Path(platformdirs.user_cache_dir("rmpc-harness", appauthor=False))


def shipped_file(source: str | Path, folder: Path) -> Path:
    """``source`` as a file: a path that exists (or names a folder), else the ``.toml`` of that name
    shipped in ``folder`` (``vehicle-lane-change`` or ``vehicle-lane-change.toml``), else the path as
    given (reading it then says what is missing)."""
    path = Path(source)
    if path.exists() or path.parent != Path("."):
        return path
    shipped = folder / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    return shipped if shipped.is_file() else path
