"""Dataset throughput: rows per second for 1 and 2 workers, and how much of the wall time is solving.

The timed build (:data:`SAMPLES` vehicle samples x horizons 1-15, ipopt, parts of :data:`PART`
samples) runs :data:`ROUNDS` times on a pool that is already up and whose every worker has
built its solvers (a first build, then :func:`warm_every_worker`), which is the steady state
of a long build; ``cold_wall_s`` is the first build, start-up included. Under
``--benchmark-disable`` (``make test``) one round of :data:`DISABLED_SAMPLES` samples runs.
The round with the median wall time is reported. On a 2-core machine shared with other jobs
the 2-worker case competes with them for the second core: read it with ``load_average``.

``extra_info`` (``kind="dataset_throughput"``, one entry per worker count):

- ``workers``, ``rows``, ``solves`` (solver calls: every start of every row), ``rounds``;
- ``wall_s``: the median round's wall time, ``rounds_wall_s`` every round's;
- ``rows_per_s``: rows / ``wall_s``; ``solves_per_s_per_core``: solves / (``wall_s`` x workers);
- ``solver_share``: time inside the NLP solves (``solve_time_s`` of the rows, both attempts)
  over ``wall_s x workers``;
- ``solve_call_share`` (1 worker only: the workers of a pool cannot be timed from here): the
  whole ``CasadiSolver.solve`` calls (the NLP and the problem's rollouts around it) over ``wall_s``;
- ``speedup_vs_1_worker`` (2 workers, when the 1-worker case ran earlier in the same session):
  ``rows_per_s`` over the 1-worker case's;
- ``cold_wall_s``; ``load_average``: ``load_average()`` after the timed rounds; ``note``.

The cost of the structured starts (``kind="multistart_cost"``): the same build in one process
with the problem's default starts (every one, the vehicle being nonconvex) and with
``--starts first`` (the first certified start, the others retries: what a build did with one
start), alternating, :data:`ROUNDS` rounds each; ``extra_info`` has each mode's median
``wall_s`` and ``solves``, ``cost_ratio`` (default over first) and ``improved_rows`` (labels
the extra starts made better than the first start's).
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import time

import numpy as np
import pytest

from harness.dataset import build_dataset
from harness.machine import load_average
from harness.parallel import InlineExecutor, cached_solver, executor
from harness.problems import get_problem
from harness.solvers import Starts
from harness.solvers.casadi_nlp import CasadiSolver

SAMPLES, DISABLED_SAMPLES, HORIZONS, PART, ROUNDS = 8, 4, range(1, 16), 2, 5
PROBLEM, SOLVER = "vehicle", "ipopt"
#: rows per second of the 1-worker case in this session (the 2-worker case's baseline)
_ROWS_PER_S: dict[int, float] = {}
_runs = itertools.count()


def build_solvers(problem_spec: dict) -> None:
    """This process's cached solver, with its NLP built for every horizon (one solve each)."""
    pb = get_problem(problem_spec)
    solver = cached_solver(problem_spec, SOLVER, {})
    x0 = (pb.x0_low + pb.x0_high) / 2
    for n in HORIZONS:
        solver.solve(x0, np.zeros((n, pb.n_r)), n)


def warm_up(barrier, problem_spec: dict) -> int:
    """In a worker: :func:`build_solvers`, then wait for the others (so each worker runs one)."""
    build_solvers(problem_spec)
    barrier.wait(timeout=120)
    return os.getpid()


def warm_every_worker(pool, workers: int) -> None:
    """Every worker of ``pool`` has built its solvers (a warm-up build may miss a late-started one)."""
    spec = get_problem(PROBLEM).spec
    if isinstance(pool, InlineExecutor):
        build_solvers(spec)
        return
    with multiprocessing.get_context("spawn").Manager() as manager:
        barrier = manager.Barrier(workers)
        futures = [pool.submit(warm_up, barrier, spec) for _ in range(workers)]
        assert len({f.result() for f in futures}) == workers


@pytest.mark.parametrize("workers", [1, 2])
def test_dataset_throughput(benchmark, tmp_path, monkeypatch, workers):
    samples = DISABLED_SAMPLES if benchmark.disabled else SAMPLES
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
    spec = {"problem": PROBLEM, "horizons": HORIZONS, "part_size": PART, "progress": False}
    results = []
    with executor(workers) as pool:
        start = time.perf_counter()
        build_dataset(tmp_path / "warm-up", samples=workers * PART, pool=pool, **spec)
        cold = time.perf_counter() - start
        warm_every_worker(pool, workers)

        def build():
            timed["calls"] = 0.0
            start = time.perf_counter()
            summary = build_dataset(tmp_path / f"run{next(_runs)}", samples=samples, pool=pool, **spec)
            results.append((time.perf_counter() - start, summary, timed["calls"]))

        benchmark.pedantic(build, rounds=1 if benchmark.disabled else ROUNDS, iterations=1)
    load = load_average()
    wall, summary, calls = sorted(results, key=lambda r: r[0])[(len(results) - 1) // 2]  # the median
    assert summary["rows"] == samples * len(HORIZONS) and summary["complete"]
    solves = summary["starts"]
    rows_per_s = summary["rows"] / wall
    info = {
        "kind": "dataset_throughput",
        "workers": workers,
        "rows": summary["rows"],
        "solves": solves,
        "rounds": len(results),
        "wall_s": wall,
        "rounds_wall_s": [r[0] for r in results],
        "rows_per_s": rows_per_s,
        "solves_per_s_per_core": solves / (wall * workers),
        "solver_share": summary["solve_time_s"] / (wall * workers),
        "cold_wall_s": cold,
        "load_average": load,
        "note": "shared machine: the 2-worker case competes with other jobs for the second core",
    }
    if workers == 1:
        info["solve_call_share"] = calls / wall
        _ROWS_PER_S[1] = rows_per_s
    elif 1 in _ROWS_PER_S:
        info["speedup_vs_1_worker"] = rows_per_s / _ROWS_PER_S[1]
    benchmark.extra_info.update(info)


def test_multistart_cost(benchmark, tmp_path):
    samples = DISABLED_SAMPLES if benchmark.disabled else SAMPLES
    pb = get_problem(PROBLEM)
    spec = {
        "problem": PROBLEM,
        "horizons": HORIZONS,
        "part_size": PART,
        "progress": False,
        "samples": samples,
    }
    modes = {"default": Starts.default(pb), "first": Starts.of_mode(pb, "first")}
    timings: dict[str, list[tuple[float, dict]]] = {m: [] for m in modes}
    with executor(1) as pool:
        for mode, starts in modes.items():  # warm-up: every NLP and shooting NLP built
            build_dataset(tmp_path / f"warm-{mode}", pool=pool, starts=starts, **spec)

        def build():
            for mode, starts in modes.items():
                start = time.perf_counter()
                summary = build_dataset(tmp_path / f"{mode}{next(_runs)}", pool=pool, starts=starts, **spec)
                timings[mode].append((time.perf_counter() - start, summary))

        benchmark.pedantic(build, rounds=1 if benchmark.disabled else ROUNDS, iterations=1)
    median = {m: sorted(r, key=lambda t: t[0])[(len(r) - 1) // 2] for m, r in timings.items()}
    assert all(s["rows"] == samples * len(HORIZONS) and s["complete"] for _, s in median.values())
    benchmark.extra_info.update(
        {
            "kind": "multistart_cost",
            "problem": PROBLEM,
            "rows": median["default"][1]["rows"],
            **{f"{m}_wall_s": w for m, (w, _) in median.items()},
            **{f"{m}_solves": s["starts"] for m, (_, s) in median.items()},
            "cost_ratio": median["default"][0] / median["first"][0],
            "improved_rows": median["default"][1]["improved_by_starts"][SOLVER]["rows"],
            "load_average": load_average(),
        }
    )
