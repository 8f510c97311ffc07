"""Dataset throughput: rows per second for 1 and 2 workers, and how much of it is solving.

Each round is a complete small build (8 vehicle samples x horizons 1-15, parts of 2
samples) into a fresh directory, so process start-up and the first NLP builds of every
worker are included: a lower bound on the steady-state rate of a large build.

``solver_share`` is the time inside the NLP solves (``solve_time_s``, both attempts)
over ``wall x workers``; with one worker ``solve_call_share`` is the same for the whole
``Solver.solve`` call (including the problem's numpy rollouts around the NLP), i.e.
the part of the wall time that is not the dataset builder's own work.
"""

from __future__ import annotations

import itertools
import time

import pytest

from harness.dataset import build_dataset
from solvers.casadi_nlp import CasadiSolver

SAMPLES, HORIZONS, PART = 8, range(1, 16), 2
_runs = itertools.count()


@pytest.mark.parametrize("workers", [1, 2])
def test_dataset_throughput(benchmark, tmp_path, monkeypatch, workers):
    timed = {"calls": 0.0}
    if workers == 1:  # in-process: the whole Solver.solve call can be timed too
        original = CasadiSolver.solve

        def timed_solve(self, *args, **kwargs):
            start = time.perf_counter()
            try:
                return original(self, *args, **kwargs)
            finally:
                timed["calls"] += time.perf_counter() - start

        monkeypatch.setattr(CasadiSolver, "solve", timed_solve)
    results = []

    def build():
        out = tmp_path / f"run{next(_runs)}"
        timed["calls"] = 0.0
        start = time.perf_counter()
        summary = build_dataset(
            out,
            problem="vehicle",
            samples=SAMPLES,
            horizons=HORIZONS,
            part_size=PART,
            workers=workers,
            progress=False,
        )
        wall = time.perf_counter() - start
        results.append((summary, wall, timed["calls"]))

    benchmark.pedantic(build, rounds=1, iterations=1)
    summary, wall, calls = results[-1]
    assert summary["rows"] == SAMPLES * len(HORIZONS) and summary["complete"]
    benchmark.extra_info.update(
        {
            "workers": workers,
            "rows": summary["rows"],
            "wall_s": wall,
            "rows_per_s": summary["rows"] / wall,
            "solver_share": summary["solve_time_s"] / (wall * workers),
            **({"solve_call_share": calls / wall} if workers == 1 else {}),
            "note": "shared machine; one round; includes worker start-up",
        }
    )
