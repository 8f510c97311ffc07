"""Several seeded training runs, in parallel processes.

Run ``r`` trains its own :class:`~harness.policies.training.Trainer` to its own checkpoint and
appends its records, tagged with its run number and seed, to one shared JSON Lines log
(one short line per write, so concurrent appends do not interleave). With ``workers > 1``
the runs are rebuilt from their settings in "spawn" processes, each with ``threads``
torch threads. A run whose training fails (it diverged) is reported in its
:class:`RunOutcome`; the other runs still finish.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from harness.policies.base import PolicyError
from harness.policies.checkpoint import CheckpointError, load_checkpoint
from harness.policies.training import Evaluator, RunResult, Trainer, TrainSettings

from harness.io import InputError, OutputError, loads, read_text, strict_json, writable_file


@dataclass
class RunOutcome:
    """How one run ended: its :class:`RunResult`, or the error that stopped it."""

    run: int
    seed: int
    #: where the run's weights are (for a failed run: its last good ones)
    checkpoint: Path
    result: RunResult | None = None
    error: str | None = None
    #: the trainer's iteration count after the run, earlier sessions included
    total_iterations: int = 0
    #: torch threads the run trained with
    threads: int = 0

    @property
    def failed(self) -> bool:
        return self.error is not None

    @property
    def note(self) -> str:
        """The closing note of a finished run, or the message of a failed one."""
        if self.result is None:
            return f"run {self.run}: {self.error}; the last good weights are in {self.checkpoint}"
        r = self.result
        note = (
            f"run {self.run} (seed {self.seed}): {r.iterations} iterations this session, "
            f"{self.total_iterations} in total, {r.it_per_s:.2f} it/s ({self.threads} threads), "
            f"stopped: {r.stopped}; checkpoint {self.checkpoint}"
        )
        if r.last_eval:
            note += "\n  " + "  ".join(f"e_{n}={e:.2%}" for n, e in sorted(r.last_eval.items()))
        if r.health_note:
            note += f"\n  {r.health_note}"
        return note

    @property
    def stalled(self) -> bool:
        """Finished, but stopped learning (:mod:`harness.policies.health`)."""
        return self.result is not None and self.result.health == "stalled"


@dataclass(frozen=True)
class _Session:
    """What every run of one :func:`train_runs` call shares (plain values: sent to workers)."""

    n_runs: int
    iterations: int
    time_limit: float | None
    evaluator_path: Path | None
    eval_every: int
    log_path: Path
    checkpoint_every: int | None
    threads: int | None
    quiet: bool


def run_paths(out: Path, runs: int) -> list[Path]:
    """Checkpoint paths: ``out`` for one run, ``STEM-runR.SUFFIX`` for several."""
    return [out] if runs == 1 else [out.with_name(f"{out.stem}-run{r}{out.suffix}") for r in range(runs)]


def _is_checkpoint(path: Path) -> bool:
    try:
        load_checkpoint(path)
    except CheckpointError:
        return False
    return True


def _is_log(path: Path) -> bool:
    """Empty, or a training log (JSON Lines whose first record has an iteration)."""
    try:
        first = next((line for line in read_text(path).splitlines() if line.strip()), None)
        return first is None or "iteration" in loads(first)
    except (InputError, ValueError, TypeError, RecursionError):
        return False


def check_outputs(outs: Sequence[Path], log_path: Path) -> None:
    """Every checkpoint path and the log path are writable and distinct (:class:`~harness.io.OutputError`)."""
    for out in outs:
        writable_file(out, "checkpoint path", ours=_is_checkpoint)
    writable_file(log_path, "log path", ours=_is_log)
    seen: dict[Path, str] = {}
    for path, what in [*((Path(o), "checkpoint path") for o in outs), (Path(log_path), "log path")]:
        key = path.resolve()
        if key in seen:
            raise OutputError(f"{what} {path} is also the {seen[key]}; give them different names")
        seen[key] = what


def train_runs(
    trainers: Sequence[Trainer],
    outs: Sequence[Path],
    *,
    iterations: int,
    log_path: Path,
    append_log: bool = False,
    time_limit: float | None = None,
    evaluator_path: Path | None = None,
    eval_every: int = 250,
    checkpoint_every: int | None = 500,
    threads: int | None = None,
    workers: int = 1,
    quiet: bool = False,
) -> list[RunOutcome]:
    """Train ``trainers[r]`` to ``outs[r]`` (``iterations`` in total each); one outcome per run, in order.

    Every checkpoint path and the log path are checked first (:func:`check_outputs`), so a
    path that cannot be written fails before any training. ``evaluator_path`` is a dataset
    whose ``e_N`` is logged every ``eval_every`` iterations; it is loaded (and so checked)
    before anything is written. The log is emptied first unless ``append_log`` (a resumed
    run). ``threads`` sets torch's thread count in this process and in every worker
    (``None``: leave it). With ``workers > 1`` and several runs, ``workers`` processes train
    them at once from the trainers' settings, so the trainers must be fresh (not resumed)
    ones. A run that fails with a :class:`PolicyError` gives an
    outcome with ``error`` set; other errors propagate.
    """
    if len(trainers) != len(outs):
        raise ValueError(f"{len(trainers)} trainers but {len(outs)} checkpoint paths")
    check_outputs(outs, log_path)
    if threads is not None:
        torch.set_num_threads(threads)
    evaluator = Evaluator.from_dataset(evaluator_path, trainers[0].problem) if evaluator_path else None
    log_path.parent.mkdir(parents=True, exist_ok=True)
    if not append_log:
        log_path.write_text("")
    session = _Session(
        len(trainers),
        iterations,
        time_limit,
        evaluator_path,
        eval_every,
        log_path,
        checkpoint_every,
        threads,
        quiet,
    )
    if workers > 1 and len(trainers) > 1:
        pairs = enumerate(zip(trainers, outs, strict=True))
        jobs = [(t.settings, Path(out), run, session) for run, (t, out) in pairs]
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            return list(pool.map(train_in_process, *zip(*jobs, strict=True)))
    return [
        run_one(t, Path(out), run, session, evaluator)
        for run, (t, out) in enumerate(zip(trainers, outs, strict=True))
    ]


def run_one(
    trainer: Trainer, out: Path, run: int, session: _Session, evaluator: Evaluator | None
) -> RunOutcome:
    """Train one run, appending its records to the shared log."""
    seed = trainer.settings.seed
    meta = {"run": run, "seed": seed, "objective": trainer.settings.objective}
    with open(session.log_path, "a") as log_file:

        def log(rec: dict[str, Any]) -> None:
            # one short line (an atomic append) of standard JSON: a diverged loss is null, not NaN
            log_file.write(strict_json({**meta, **rec}) + "\n")
            log_file.flush()

        try:
            result = trainer.run(
                session.iterations,
                time_limit=session.time_limit,
                evaluator=evaluator,
                eval_every=session.eval_every,
                log=log,
                checkpoint_path=out,
                checkpoint_every=session.checkpoint_every,
                quiet=session.quiet,
                label=f"run {run}" if session.n_runs > 1 else "train",
            )
        except PolicyError as err:
            return RunOutcome(run, seed, out, error=str(err), total_iterations=trainer.iteration)
    return RunOutcome(
        run, seed, out, result, total_iterations=trainer.iteration, threads=torch.get_num_threads()
    )


def train_in_process(settings: TrainSettings, out: Path, run: int, session: _Session) -> RunOutcome:
    """:func:`run_one` in a worker process: rebuilds the seeded trainer (and evaluator) there."""
    if session.threads is not None:
        torch.set_num_threads(session.threads)
    trainer = Trainer(settings)
    evaluator = (
        Evaluator.from_dataset(session.evaluator_path, trainer.problem) if session.evaluator_path else None
    )
    return run_one(trainer, out, run, session, evaluator)
