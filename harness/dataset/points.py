"""Where to solve: points ``(x0, ref)`` from JSON Lines files, the one reader every command uses.

:func:`iter_point_lines` validates line by line and reports each bad line, for callers that
go on with the good ones (``harness solve --input``); :func:`read_points` refuses a file with
any bad line, for callers that need all of them (``build-dataset --points``, verify's
``--initial-states-file``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.dataset.schema import DatasetError
from harness.io import InputError, read_jsonl
from harness.problems import Problem, ProblemError


@dataclass
class Points:
    """Where to solve: ``sample_id (S,)``, ``x0 (S, n_x)``, ``ref (S, R, n_r)``, optional ids."""

    sample_id: np.ndarray
    x0: np.ndarray
    ref: np.ndarray
    point_id: list[str | None] | None = None

    def part(self, lo: int, hi: int) -> dict[str, Any]:
        return {
            "sample_id": self.sample_id[lo:hi].tolist(),
            "point_id": None if self.point_id is None else self.point_id[lo:hi],
            "x0": self.x0[lo:hi],
            "ref": self.ref[lo:hi],
        }


@dataclass
class PointLine:
    """One good line: ``x0 (n_x,)``, every reference given ``ref (R, n_r)`` (``(0, n_r)`` when
    references are not asked for), and the line's JSON object as read (``id``, ``horizon``, ...)."""

    x0: np.ndarray
    ref: np.ndarray
    fields: dict[str, Any]


def iter_point_lines(
    path: str | Path, problem: Problem, max_horizon: int = 0, need_ref: bool = True
) -> Iterator[tuple[int, PointLine | None, str | None]]:
    """``(line_number, point, error)`` per non-blank line: exactly one of point and error is None.

    A point has a valid ``x0`` and, with ``need_ref``, a ``ref`` of at least ``max_horizon``
    finite references; without it the ``ref`` key is not read. Raises
    :class:`harness.io.InputError` when the file cannot be read at all.
    """
    for number, obj, error in read_jsonl(Path(path)):
        try:
            if error:
                raise ProblemError(error)
            if need_ref:
                if "x0" not in obj or "ref" not in obj:
                    raise ProblemError("needs keys x0 and ref")
                x0, ref = problem.check_input(obj["x0"], obj["ref"], max_horizon)
            else:
                if "x0" not in obj:
                    raise ProblemError("needs key x0")
                x0, ref = problem.check_input(obj["x0"], np.zeros((0, problem.n_r)), 0)
        except (ProblemError, TypeError, ValueError) as err:
            yield number, None, str(err)
            continue
        yield number, PointLine(x0, ref, obj), None


def read_points(path: str | Path, problem: Problem, max_horizon: int, need_ref: bool = True) -> Points:
    """Points from JSON Lines (``x0``, ``ref``, optional ``id``); any bad line refuses the file.

    ``ref`` is cut to ``max_horizon`` references; with ``need_ref=False`` it is ``(K, 0, n_r)``.
    ``sample_id`` is the 0-based line index. Raises :class:`DatasetError`.
    """
    ids, pids, x0s, refs, errors = [], [], [], [], []
    try:
        for number, point, error in iter_point_lines(path, problem, max_horizon, need_ref):
            if error is not None:
                errors.append(f"{path}:{number}: {error}")
                continue
            ids.append(number - 1)
            pids.append(None if point.fields.get("id") is None else str(point.fields["id"]))
            x0s.append(point.x0)
            refs.append(point.ref[:max_horizon] if need_ref else point.ref)
    except InputError as err:
        raise DatasetError(str(err)) from None
    if errors:
        more = f" (and {len(errors) - 1} more bad lines)" if len(errors) > 1 else ""
        raise DatasetError(errors[0] + more)
    if not ids:
        raise DatasetError(f"{path}: no points")
    return Points(np.array(ids, dtype=np.int64), np.stack(x0s), np.stack(refs), pids)
