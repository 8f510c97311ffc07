"""Progress bars that suit where they are written: a live bar on a terminal, whole lines in a log.

tqdm redraws its bar with carriage returns; written to a file or a pipe (a CI log, ``2> log``)
that is hundreds of overwritten fragments on one line. :func:`bar` gives tqdm on a terminal and,
elsewhere, :class:`LineBar`: the same text as a full line each time another tenth of the work is
done (every :data:`LINE_EVERY` items when the total is unknown), and once at the end.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm

#: a line per this many items when the total is not known
LINE_EVERY = 100


class LineBar(tqdm):
    """tqdm that writes a newline-terminated line per tenth done instead of redrawing one line."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._shown: int | None = None
        kwargs.setdefault("mininterval", 0)
        kwargs["dynamic_ncols"] = False
        kwargs.setdefault("ncols", 100)
        super().__init__(*args, **kwargs)

    def _step(self) -> int:
        return int(10 * self.n / self.total) if self.total else self.n // LINE_EVERY

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        step = self._step()
        done = bool(self.total) and self.n >= self.total
        if step == self._shown and not (done and self._shown != -1):
            return True
        self._shown = -1 if done else step
        self.fp.write((msg or self.__str__()) + "\n")
        self.fp.flush()
        return True

    def clear(self, *args: Any, **kwargs: Any) -> None:  # lines are never erased
        pass

    def close(self) -> None:
        if not self.disable and self._shown != -1:
            self._shown = None
            self.display()
        self.disable = True  # tqdm's own close would redraw once more
        super().close()


def bar(iterable: Iterable | None = None, *, progress: bool = True, **kwargs: Any) -> tqdm:
    """A progress bar over ``iterable`` (or ``total=...``): off without ``progress``, tqdm's live
    bar when stderr is a terminal, :class:`LineBar` lines otherwise."""
    if not progress:
        return tqdm(iterable, disable=True, **kwargs)
    stream = kwargs.get("file") or sys.stderr
    live = getattr(stream, "isatty", lambda: False)()
    return (tqdm if live else LineBar)(iterable, **kwargs)
