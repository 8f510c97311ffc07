"""Generated blocks between ``<!-- NAME:start -->`` and ``<!-- NAME:end -->`` markers: found, replaced
and written in one place, for every report and README that carries one.

A block copied from a report into a README is made to read there (:func:`for_readme`): its
``##`` headings go one level down and its relative links are rewritten from the report's folder.
Every write is atomic: a crash leaves the old file or the new one, never half of each.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from harness.errors import HarnessError
from harness.io import write_text_atomic


class MarkerError(HarnessError):
    """A file that cannot be read, or that lacks a block's markers."""


def markers(name: str) -> tuple[str, str]:
    """The start and end markers of block ``name``."""
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def wrap(name: str, lines: list[str]) -> list[str]:
    """``lines`` as block ``name``: its start marker, the lines, its end marker."""
    start, end = markers(name)
    return [start, *lines, end]


def _parts(text: str, name: str, where: str) -> tuple[str, str, str]:
    start, end = markers(name)
    head, sep, rest = text.partition(start)
    inside, sep2, tail = rest.partition(end)
    if not sep or not sep2:
        raise MarkerError(f"{where} needs the markers {start} and {end}")
    return head, inside, tail


def read_marked(path: Path, *names: str) -> str:
    """The text of ``path``; :class:`MarkerError` if it cannot be read or lacks any block's markers.

    Called before long work too, so a README that cannot take a block fails in seconds, not after
    hours of stages.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        raise MarkerError(f"cannot read {path}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise MarkerError(f"cannot read {path}: not UTF-8 text") from None
    for name in names:
        _parts(text, name, str(path))
    return text


def block(text: str, name: str, where: str = "the text") -> str:
    """What is between block ``name``'s markers, stripped."""
    return _parts(text, name, where)[1].strip()


def replace(text: str, name: str, content: str, where: str = "the text") -> str:
    """``text`` with block ``name`` holding ``content`` (one newline inside each marker)."""
    head, _, tail = _parts(text, name, where)
    start, end = markers(name)
    return f"{head}{start}\n{content}\n{end}{tail}"


def splice(path: Path, name: str, content: str) -> None:
    """Put ``content`` into block ``name`` of the file at ``path``, atomically."""
    write_text_atomic(Path(path), replace(read_marked(path, name), name, content, str(path)))


#: a relative link target: no scheme, no anchor-only link
_LINK = re.compile(r"\]\(([^)#:]+)\)")


def for_readme(lines: list[str], source: Path, readme: Path) -> list[str]:
    """Lines of a report in ``source``'s folder made to read in ``readme``: ``##`` headings one level
    down, relative links rewritten to reach the same files from the README's folder."""
    base = relative_folder(source, readme)
    out = []
    for line in lines:
        line = _LINK.sub(rf"]({base}/\1)", line)
        out.append("#" + line if line.startswith("## ") else line)
    return out


def relative_folder(source: Path, readme: Path) -> str:
    """``source``'s folder as the README at ``readme`` names it."""
    return Path(os.path.relpath(Path(source).parent, Path(readme).parent)).as_posix()
