"""How cost grows with work (performance target 5): four sweeps of a few sizes each, and the slope of
log(time) against log(size), so a reader can tell a cost that is linear in the work (slope 1) from
one that a fixed cost still dominates (slope well below 1) without extrapolating a single timing.

- ``dataset_samples``: wall time of ``build_dataset`` (vehicle, horizons 1-15, ipopt) against the
  number of samples, in process (1 worker), after a warm-up build;
- ``verify_states``: wall time of the library call ``harness.verify`` (the shipped pretrained
  policy, check ``closed_loop`` only, :data:`VERIFY_STEPS` steps, every c = 1..15, 1 worker)
  against the number of initial states, after a warm-up verify; the persistent exact-MPC cache
  is off (``mpc_cache=False``), so every run solves its MPC closed loops as a first verify does;
- ``train_batch`` / ``train_width``: seconds per iteration of :class:`harness.policies.training.Trainer`
  (the "fast, accurate" settings: balanced objective, lr 1e-3, 1 torch thread) against the batch
  size (small arch) and against the network width W (``gru=W,head=Wx2``, batch 256; W = 64 is the
  small preset), each after warm-up iterations.

Policy latency against c is not measured again: the report fits the policy-timing benchmarks.
Sizes are timed interleaved (every size once per repeat), so a change of load hits all of them;
``seconds`` is the median over the repeats (training: over the timed iterations). Under
``--benchmark-disable`` (``make test``) each sweep runs its smallest size once, without warm-up.

``extra_info`` (one benchmark per sweep; the benchmark's own statistics are the whole sweep):

- ``kind``: ``"scaling"``; ``sweep``: ``dataset_samples`` | ``verify_states`` | ``train_batch`` |
  ``train_width``; ``unit``: what a size counts;
- ``sizes``: the sizes (ints); ``seconds``: per size, the median time (same length);
  ``timings``: per size, every timing taken;
- ``per_unit``: per size, ``seconds / size`` (s per sample, per initial state, per batch row, per
  unit of width);
- ``slope``: the log-log least-squares slope (:func:`harness.timing.runs.loglog_fit`), null
  with a single size;
- ``repeats``: timings per size; ``load_average`` / ``load_average_end``: ``load_average()`` at
  the sweep's start and end;
- the sweep's settings: ``problem``, ``horizons`` (dataset); ``policy``, ``steps``, ``checks``,
  ``mpc_cache`` (verify); ``batch``, ``arch``, ``threads``, ``warmup`` (training).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence

import numpy as np
import pytest
import torch

import harness
from harness.dataset import build_dataset
from harness.machine import load_average
from harness.parallel import executor
from harness.policies.loaders import PRETRAINED
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings
from harness.problems import get_problem
from harness.timing.runs import loglog_fit

DATASET_SAMPLES, DATASET_HORIZONS, DATASET_REPEATS = (4, 8, 16), range(1, 16), 3
VERIFY_STATES, VERIFY_STEPS, VERIFY_REPEATS, DISABLED_VERIFY_STEPS = (1, 2, 4), 20, 3, 5
SHIPPED = PRETRAINED / "vehicle-rmpc.pt"
BATCHES, WIDTHS, WIDTH_BATCH = (64, 256, 1024), (32, 64, 128), 256
TRAIN_WARMUP, TRAIN_ITERATIONS = 2, 8
#: the "fast, accurate" training settings (``harness train --arch small --objective balanced --lr 1e-3``)
OBJECTIVE, LR = "balanced", 1e-3
_builds = itertools.count()


def interleaved(sizes: Sequence[int], repeats: int, run: Callable[[int], float]) -> list[list[float]]:
    """``run(size) -> seconds`` for every size once per repeat; per size, its timings."""
    times: list[list[float]] = [[] for _ in sizes]
    for _ in range(repeats):
        for i, size in enumerate(sizes):
            times[i].append(run(size))
    return times


def sweep(benchmark, name: str, unit: str, sizes: Sequence[int], repeats: int, run, **settings) -> None:
    """Time the sweep once (one round) and store its sizes, medians and fit in ``extra_info``."""
    load, times = load_average(), []
    benchmark.pedantic(lambda: times.extend(interleaved(sizes, repeats, run)), rounds=1, iterations=1)
    seconds = [float(np.median(t)) for t in times]
    fit = loglog_fit(sizes, seconds)
    benchmark.group = "scaling"
    benchmark.extra_info.update(
        kind="scaling", sweep=name, unit=unit, sizes=list(sizes), seconds=seconds, timings=times,
        per_unit=[s / n for s, n in zip(seconds, sizes, strict=True)], slope=None if fit is None else fit[0],
        repeats=repeats, load_average=load, load_average_end=load_average(), **settings,
    )  # fmt: skip


def sizes_for(benchmark, sizes: Sequence[int]) -> tuple[int, ...]:
    """Every size when timing; the smallest alone under ``--benchmark-disable``."""
    return tuple(sizes[:1] if benchmark.disabled else sizes)


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield 1
    torch.set_num_threads(before)


def test_dataset_build_against_samples(benchmark, tmp_path):
    sizes = sizes_for(benchmark, DATASET_SAMPLES)
    spec = {"problem": "vehicle", "horizons": DATASET_HORIZONS, "progress": False}
    with executor(1) as pool:

        def build(samples: int) -> float:
            start = time.perf_counter()
            summary = build_dataset(tmp_path / f"d{next(_builds)}", samples=samples, pool=pool, **spec)
            elapsed = time.perf_counter() - start
            assert summary["complete"] and summary["rows"] == samples * len(DATASET_HORIZONS)
            return elapsed

        if not benchmark.disabled:
            build(2)  # untimed: imports and the first solver construction
        repeats = 1 if benchmark.disabled else DATASET_REPEATS
        sweep(benchmark, "dataset_samples", "samples", sizes, repeats, build, problem="vehicle",
              horizons=f"{DATASET_HORIZONS.start}-{DATASET_HORIZONS.stop - 1}", workers=1)  # fmt: skip


def test_verify_against_initial_states(benchmark, tmp_path):
    if not SHIPPED.exists():  # committed with the repository: missing is a broken checkout, not a skip
        pytest.fail(f"no pretrained policy at {SHIPPED} (it is committed with the repository)")
    sizes = sizes_for(benchmark, VERIFY_STATES)
    steps = DISABLED_VERIFY_STEPS if benchmark.disabled else VERIFY_STEPS
    policy = f"rmpc:{SHIPPED}"
    runs = itertools.count()

    def verify(states: int) -> float:
        start = time.perf_counter()
        report = harness.verify(
            policy, checks="closed_loop", out=tmp_path / f"v{next(runs)}", initial_states=states,
            steps=steps, workers=1, progress=False, mpc_cache=False,
        )  # fmt: skip
        elapsed = time.perf_counter() - start
        assert report.complete and report.options["initial_states"] == states
        return elapsed

    if not benchmark.disabled:
        verify(1)  # untimed: policy load, solver construction, the first figures
    repeats = 1 if benchmark.disabled else VERIFY_REPEATS
    sweep(benchmark, "verify_states", "initial states", sizes, repeats, verify, policy=policy,
          steps=steps, checks="closed_loop", workers=1, mpc_cache=False)  # fmt: skip


def trainer(batch: int, width: int) -> Trainer:
    """A fresh run of the "fast, accurate" settings at this batch size and width."""
    arch = Arch(hidden=width, head=(width, width))
    settings = TrainSettings(
        problem=get_problem("vehicle").spec, arch=arch, objective=OBJECTIVE, lr=LR, batch=batch
    )
    return Trainer(settings)


def train_sweep(benchmark, name: str, unit: str, shapes: dict[int, tuple[int, int]], threads: int, **info):
    """Seconds per iteration against the sweep's size; one step of every size in turn (interleaved)."""
    sizes = sizes_for(benchmark, list(shapes))
    trainers = {size: trainer(*shapes[size]) for size in sizes}
    warmup = 0 if benchmark.disabled else TRAIN_WARMUP
    for run in trainers.values():
        for _ in range(warmup):
            run.step()

    def step(size: int) -> float:
        start = time.perf_counter()
        loss = trainers[size].step()  # raises on a non-finite loss
        elapsed = time.perf_counter() - start
        assert np.isfinite(loss)
        return elapsed

    iterations = 1 if benchmark.disabled else TRAIN_ITERATIONS
    sweep(benchmark, name, unit, sizes, iterations, step, threads=threads, warmup=warmup,
          objective=OBJECTIVE, lr=LR, **info)  # fmt: skip


def test_training_against_batch_size(benchmark, one_thread):
    shapes = {batch: (batch, 64) for batch in BATCHES}
    train_sweep(benchmark, "train_batch", "batch size", shapes, one_thread, arch="small (gru=64,head=64x2)")


def test_training_against_network_width(benchmark, one_thread):
    shapes = {width: (WIDTH_BATCH, width) for width in WIDTHS}
    train_sweep(benchmark, "train_width", "network width", shapes, one_thread, arch="gru=W,head=Wx2",
                batch=WIDTH_BATCH)  # fmt: skip
