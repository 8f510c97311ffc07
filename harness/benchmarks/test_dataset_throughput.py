"""Dataset throughput: rows per second for 1 and 2 workers, and how much of it is solving.

The timed build (8 vehicle samples x horizons 1-15, parts of 2 samples) runs on a pool
that is already up and has built its solvers (a warm-up build first), which is the steady
state of a long build; ``cold_wall_s`` is the warm-up build, start-up included.

``solver_share`` is the time inside the NLP solves (``solve_time_s``, both attempts) over
``wall x workers``; with one worker ``solve_call_share`` is the same for the whole
``Solver.solve`` call (including the problem's numpy rollouts around the NLP), i.e. the
part of the wall time that is not the dataset builder's own work.
"""

from __future__ import annotations

import itertools
import time

import pytest

from harness.dataset import build_dataset
from harness.parallel import executor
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
    spec = {"problem": "vehicle", "horizons": HORIZONS, "part_size": PART, "progress": False}
    results = []
    with executor(workers) as pool:
        start = time.perf_counter()
        build_dataset(tmp_path / "warm-up", samples=workers * PART, pool=pool, **spec)
        cold = time.perf_counter() - start

        def build():
            timed["calls"] = 0.0
            start = time.perf_counter()
            summary = build_dataset(tmp_path / f"run{next(_runs)}", samples=SAMPLES, pool=pool, **spec)
            results.append((summary, time.perf_counter() - start, timed["calls"]))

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
            "cold_wall_s": cold,
            "note": "shared machine; one round on a warm pool",
        }
    )
