"""Time to accuracy of ``harness train``: training seconds from scratch until max e_N <= 1% and <= 0.5%.

``max e_N`` is the largest over N = 1..15 of the shrinking-horizon policy's e_N on the held-out
dataset :data:`HELDOUT` (400 vehicle samples, seed 7; built first, resumably, by
:data:`BUILD` when missing). Two variants train from scratch in the same session, one after
the other, each as the command line in :data:`COMMANDS` says (parsed by ``harness train``
itself, so the benchmark trains exactly what the command would):

- ``recommended``: the command ``harness train --help`` calls "fast, accurate", with the
  prefix-row rollout of :func:`harness.policies.training.rollout_terms`; budget :data:`BUDGET_S`;
- ``baseline``: the previous "fast, accurate" command (constant lr 1e-3, batch 256) on the
  code path it ran on (the masked rollout, :func:`harness.policies.training.masked_rollout_terms`),
  with 1 thread, the faster count of the old code (its old default of 2 gained nothing on a quiet
  machine and ran 5x slower at load 3, 20x at load 6); a shorter budget, :data:`BASELINE_BUDGET_S`.

The training clock counts only ``Trainer.step`` calls. Every :data:`EVAL_EVERY_S` seconds
of it the run is evaluated (the evaluation is not on the clock), so a time to accuracy is the
first evaluation at or below the threshold, known to within one cadence. Under
``--benchmark-disable`` a 3-sample, N = 1..3 dataset and a :data:`DISABLED_BUDGET_S` budget only
check the plumbing.

``extra_info`` (``kind="time_to_accuracy"``, one benchmark per variant):

- ``variant`` (``recommended`` | ``baseline``), ``command``: the ``harness train`` command line;
- ``time_to_1pct_s``, ``time_to_half_pct_s``: training seconds to max e_N <= 1% / 0.5% (null
  when not reached within ``budget_s``); ``budget_s``: the training-time budget;
- ``curve``: ``[train_seconds, max_eN_percent]`` per evaluation; ``final_max_eN_percent``;
- ``iterations``, ``it_per_s`` (iterations over training seconds), ``threads``, ``batch``;
- ``load_average``: ``load_average()`` at the variant's start, ``load_average_end`` at its end;
- ``eval_every_s``, ``eval_total_s`` (time spent evaluating, off the clock), ``stopped``
  (``budget`` or ``iterations``: the command's --iterations were done first);
- ``levers`` (``recommended`` only): lever -> finding. The per-iteration ones are measured in
  this session by :func:`measure_levers` (interleaved, :data:`LEVER_ROUNDS` rounds of
  :data:`LEVER_STEPS` steps, median ms per step); the others quote the measurements that
  chose the command (2 cores, 2026-12-14, loads 3-8), which took minutes each:
  ``torch.compile`` of the whole rollout (CPU-only torch 2.13, inductor with g++): 1.8x fewer
  CPU ms per step at batch 256 (115 vs 210), but its first compile took 205 s of CPU (979 s
  wall at load 4.4) and 10 s with a warm cache, and it needs static shapes (no prefix rows);
  a hand-written fused GRU (one autograd node for all cycles, manual backward) ran 0-20%
  slower than ``nn.GRU``, which already runs the cycle axis in one call; TorchScript's CPU
  fuser is absent (no LLVM in this build); everything was already float32.
"""

from __future__ import annotations

import shlex
import statistics
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from harness.cli import main
from harness.commands.train import settings_from_options
from harness.commands.train import train as train_command
from harness.machine import load_average
from harness.mpc_cache import default_root
from harness.policies import training
from harness.policies.training import Evaluator, Trainer

ROOT = Path(__file__).resolve().parents[2]
#: in a source checkout its datasets/ folder (as the README's commands use); installed from a
#: wheel, the harness cache (never the site-packages folder the suite runs in)
HELDOUT = (
    (ROOT if (ROOT / "pyproject.toml").is_file() else default_root()) / "datasets" / "vehicle-heldout-400"
)
SHOWN = HELDOUT.relative_to(ROOT) if HELDOUT.is_relative_to(ROOT) else HELDOUT
BUILD = "harness build-dataset --problem vehicle --samples 400 --seed 7 --horizons 1-15 --out {out}"
DISABLED_BUILD = (
    "harness build-dataset --problem vehicle --samples 3 --seed 7 --horizons 1-3 --workers 1 --out {out}"
)
COMMANDS = {
    "recommended": "harness train --arch small --objective balanced --lr 1e-2 --batch 128 "
    "--lr-schedule cosine --warmup 100 --iterations 3000",
    "baseline": "harness train --arch small --objective balanced --lr 1e-3 --threads 1",
}
BUDGET_S, BASELINE_BUDGET_S, DISABLED_BUDGET_S = 360.0, 180.0, 1.0
EVAL_EVERY_S, DISABLED_EVAL_EVERY_S = 5.0, 0.3
THRESHOLDS = {"time_to_1pct_s": 1.0, "time_to_half_pct_s": 0.5}
LEVER_ROUNDS, LEVER_STEPS = 3, 3


def run_cli(command: str) -> None:
    """Run a ``harness ...`` command line in-process; its failure fails the benchmark."""
    result = CliRunner().invoke(main, ["-q", *shlex.split(command)[1:]])
    assert result.exit_code == 0, result.output


def trainer_of(command: str, eval_dataset: Path) -> tuple[Trainer, dict]:
    """A fresh trainer with the settings ``harness train`` derives from ``command``, and its options."""
    args = [*shlex.split(command)[2:], "--eval-dataset", str(eval_dataset)]
    opts = train_command.make_context("train", args).params
    return Trainer(settings_from_options(opts, opts["seed"])), opts


def train_for(trainer: Trainer, evaluator: Evaluator, iterations: int, budget_s: float, every_s: float):
    """Train until ``budget_s`` training seconds or ``iterations``; ``max e_N`` every ``every_s``."""
    curve, train_s, eval_s, next_eval = [], 0.0, 0.0, every_s

    def evaluate() -> None:
        nonlocal eval_s
        start = time.perf_counter()
        curve.append([train_s, 100 * max(evaluator(trainer.policy()).values())])
        eval_s += time.perf_counter() - start

    while train_s < budget_s and trainer.iteration < iterations:
        start = time.perf_counter()
        trainer.step()
        train_s += time.perf_counter() - start
        if train_s >= next_eval:
            evaluate()
            next_eval += every_s
    if not curve or curve[-1][0] != train_s:
        evaluate()
    return curve, train_s, eval_s, "iterations" if trainer.iteration >= iterations else "budget"


def step_ms(variants: dict[str, tuple[Trainer, int, object]], steps: int, rounds: int, monkeypatch) -> dict:
    """Median ms per ``Trainer.step`` of each ``(trainer, threads, rollout_terms)``, interleaved
    round by round (the order alternating), so a change in the machine's load hits them all."""
    times: dict[str, list[float]] = {name: [] for name in variants}
    before = torch.get_num_threads()
    with monkeypatch.context() as patch:
        for r in range(rounds):
            for name in list(variants)[:: 1 if r % 2 else -1]:
                trainer, threads, rollout = variants[name]
                torch.set_num_threads(threads)
                patch.setattr(training, "rollout_terms", rollout)
                start = time.perf_counter()
                for _ in range(steps):
                    trainer.step()
                times[name].append((time.perf_counter() - start) / steps * 1e3)
    torch.set_num_threads(before)
    return {name: statistics.median(t) for name, t in times.items()}


def measure_levers(
    command: str, eval_dataset: Path, steps: int, rounds: int, monkeypatch, two_threads: bool = True
) -> dict[str, str]:
    """The per-step levers measured here, each against the recommended settings; the rest quoted.
    ``two_threads=False`` leaves out the 2-thread case (one step of it took 20-35 s at load 6)."""
    prefix, masked = training.rollout_terms, training.masked_rollout_terms
    fresh = lambda cmd=command: trainer_of(cmd, eval_dataset)[0]  # noqa: E731
    variants = {
        "recommended": (fresh(), 1, prefix),
        "masked": (fresh(), 1, masked),
        "batch_256": (fresh(command.replace("--batch 128", "--batch 256")), 1, prefix),
    }
    if two_threads:
        variants["two_threads"] = (fresh(), 2, prefix)
    load = load_average()[0]
    ms = step_ms(variants, steps, rounds, monkeypatch)
    rec = ms["recommended"]
    return {
        "prefix_rows": f"{rec:.0f} ms/step skipping unstarted rows vs {ms['masked']:.0f} masked "
        f"(load {load:.1f})",
        "threads": f"1 thread {rec:.0f} ms/step vs 2 threads {ms['two_threads']:.0f} (load {load:.1f})"
        if two_threads
        else "not measured",
        "batch": f"batch 128 {rec:.0f} ms/step vs 256 {ms['batch_256']:.0f} (load {load:.1f}); offline, "
        "e_N per iteration was about the same for 64, 128 and 256, so 128 wins on time",
        "lr_schedule": "offline, iterations to 1% / 0.5% (seed 0): lr 1e-2 cosine over 3000, 100 warm-up, "
        "batch 128: 600 / 1500, ending at 0.32% (seeds 1, 2: 600 / 1350, 750 / 1500); 5e-3 the same: "
        "750 / 1950; constant 1e-3 at batch 256: 1.05% at 1500; constant 1e-2 reached them as early "
        "but swung between 0.25% and 1.24% to the end (3 runs)",
        "torch_compile": "not used: 1.8x fewer CPU ms/step, but 205 s CPU for the first compile (see doc)",
        "fused_recurrence": "nn.GRU already runs all cycles in one call; a manual fused GRU was 0-20% slower",
        "float32": "already float32 everywhere (inputs, weights, dynamics)",
    }


def benchmarks_disabled(config: pytest.Config) -> bool:
    """pytest-benchmark's own rule: ``--benchmark-disable`` (in the project's addopts) unless
    ``--benchmark-enable`` is given too."""
    return bool(config.getoption("benchmark_disable") and not config.getoption("benchmark_enable"))


@pytest.fixture(scope="module")
def heldout(request, tmp_path_factory) -> Path:
    """The held-out dataset (built resumably when missing; a tiny one under --benchmark-disable)."""
    if benchmarks_disabled(request.config):
        out = tmp_path_factory.mktemp("heldout") / "tiny"
        run_cli(DISABLED_BUILD.format(out=out))
        return out
    run_cli(BUILD.format(out=HELDOUT))  # a complete dataset is only checked, a partial one resumed
    return HELDOUT


@pytest.mark.parametrize("variant", ["recommended", "baseline"])
def test_time_to_accuracy(benchmark, heldout, monkeypatch, variant):
    disabled = benchmark.disabled
    command = COMMANDS[variant]
    budget = DISABLED_BUDGET_S if disabled else BUDGET_S if variant == "recommended" else BASELINE_BUDGET_S
    every = DISABLED_EVAL_EVERY_S if disabled else EVAL_EVERY_S
    trainer, opts = trainer_of(command, heldout)
    evaluator = Evaluator.from_dataset(heldout, trainer.problem)
    assert disabled or (len(evaluator.x0), sorted(evaluator.u0)) == (400, list(range(1, 16))), heldout
    if variant == "baseline":
        monkeypatch.setattr(training, "rollout_terms", training.masked_rollout_terms)
    before = torch.get_num_threads()
    torch.set_num_threads(opts["threads"])
    load = load_average()
    result = {}

    def run():
        result["out"] = train_for(trainer, evaluator, opts["iterations"], budget, every)

    try:
        benchmark.pedantic(run, rounds=1, iterations=1, warmup_rounds=0)
    finally:
        torch.set_num_threads(before)
    curve, train_s, eval_s, stopped = result["out"]
    assert trainer.iteration >= 1 and train_s > 0 and curve
    assert all(a[0] < b[0] for a, b in zip(curve, curve[1:], strict=False))
    assert all(e > 0 and e == e for _, e in curve)  # finite, positive errors
    info = {
        "kind": "time_to_accuracy",
        "variant": variant,
        "command": f"{command} --eval-dataset {SHOWN}",
        **{key: next((t for t, e in curve if e <= limit), None) for key, limit in THRESHOLDS.items()},
        "budget_s": budget,
        "curve": curve,
        "final_max_eN_percent": curve[-1][1],
        "iterations": trainer.iteration,
        "it_per_s": trainer.iteration / train_s,
        "threads": opts["threads"],
        "batch": trainer.settings.batch,
        "load_average": load,
        "load_average_end": load_average(),
        "eval_every_s": every,
        "eval_total_s": eval_s,
        "stopped": stopped,
    }
    if variant == "recommended":
        steps, rounds = (1, 1) if disabled else (LEVER_STEPS, LEVER_ROUNDS)
        info["levers"] = measure_levers(command, heldout, steps, rounds, monkeypatch, not disabled)
    benchmark.group = "time to accuracy"
    benchmark.extra_info.update(info)
