"""One builder per kind of stage (dataset, training, verify, benchmark), shared by every experiment.

A builder turns options into the stage's ``harness`` command (:func:`command`: keywords become
flags, in the order given) and declares what the stage reads, writes and leaves behind, so
``reproduce`` and ``suite`` describe their stages the same way and differ only in what they ask.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from harness.experiments.layout import run_path
from harness.experiments.pipeline import Stage

#: verify exits 1 when a check fails: a result, not a crash; build-dataset exits 1 when a point failed
RESULT_CODES = (0, 1)


def command(subcommand: str, /, *flags: str, **options: Any) -> list[str]:
    """``[subcommand, *flags, --key, value, ...]``: ``_`` in a key becomes ``-``, a list or tuple repeats its
    flag once per value, True is a bare flag, None and False leave the option out."""
    args = [*subcommand.split(), *flags]
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            args.append(flag)
        elif isinstance(value, (list, tuple)):
            for v in value:
                args += [flag, str(v)]
        else:
            args += [flag, str(value)]
    return args


def parallel(workers: int | None = None, scheduler: str | None = None) -> dict[str, Any]:
    """The options that hand a stage's solves to a Dask scheduler or to local worker processes."""
    return {"scheduler": scheduler} if scheduler else {"workers": workers}


def dataset_stage(name: str, /, out: Path, inputs: Sequence[Path] = (), **options: Any) -> Stage:
    """``harness build-dataset ... --out OUT``: done when its manifest is there."""
    args = command("build-dataset", **options, out=out)
    return Stage(name, args, [out / "dataset.json"], RESULT_CODES, inputs=list(inputs), owned=[out])


def train_stage(
    name: str, /, checkpoint: Path, inputs: Sequence[Path] = (), runs: int = 1, **options: Any
) -> Stage:
    """``harness train ... --out CHECKPOINT --log LOG``: the log beside the checkpoint, and with
    ``runs`` > 1 one checkpoint per run (as ``harness train --runs`` names them). A run that
    stalled (exit 1) is a result: its policy is verified and shown failing, with the log's reason."""
    log = checkpoint.with_suffix(".jsonl")
    args = command("train", **options, runs=runs if runs > 1 else None, out=checkpoint, log=log)
    made = [run_path(checkpoint, runs, r) for r in range(runs)]
    return Stage(name, args, [*made, log], RESULT_CODES, inputs=list(inputs), owned=[*made, log])


def verify_stage(name: str, /, out: Path, inputs: Sequence[Path] = (), **options: Any) -> Stage:
    """``harness verify ... --out OUT``: done when its report.json is there (whatever the verdict)."""
    args = command("verify", **options, out=out)
    return Stage(name, args, [out / "report.json"], RESULT_CODES, inputs=list(inputs), owned=[out])


def bench_stage(
    name: str,
    /,
    out: Path,
    done: Path,
    flags: Sequence[str] = (),
    inputs: Sequence[Path] = (),
    owned: Path | None = None,
    **options: Any,
) -> Stage:
    """``harness bench FLAGS ... --out OUT``: done when ``done`` (its report or JSON) is there."""
    args = command("bench", *flags, **options, out=out)
    return Stage(name, args, [done], inputs=list(inputs), owned=[owned or out])
