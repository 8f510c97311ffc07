"""Resumable multi-stage runs: each stage is one ``harness`` command, recorded in ``run.json``.

Running stages as commands (not function calls) means ``run.json`` holds the exact
commands a user can rerun by hand, a stage that crashes cannot corrupt the others,
and a finished stage whose outputs still exist is skipped when the run is restarted.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from harness.errors import HarnessError
from harness.io import InputError, read_json, strict_json, versions, writable_dir, write_text_atomic
from harness.report import cpu_name


class RunError(HarnessError):
    """An output directory that cannot be used, or a ``run.json`` that is not one."""


class StageFailed(RuntimeError):
    """A stage's command exited with an unexpected code."""


def _previous_record(path: Path) -> dict[str, Any]:
    """The ``run.json`` of an earlier run ({} if there is none); :class:`RunError` if it is not one."""
    if not path.exists():
        return {}
    try:
        previous = read_json(path)
    except InputError as err:
        raise RunError(f"{path} is not a run record ({err}); move it away to start afresh") from None
    stages = previous.get("stages", {}) if isinstance(previous, dict) else None
    if not isinstance(stages, dict) or not all(
        isinstance(rec, dict)
        and isinstance(rec.get("command"), str)
        and all(isinstance(rec.get(k), str) for k in ("started", "finished") if k in rec)
        for rec in stages.values()
    ):
        raise RunError(
            f"{path} is not a run record (expected an object with a 'stages' object of stage records); "
            "move it away to start afresh"
        )
    return previous


@dataclass
class Stage:
    name: str
    args: list[str]
    #: files whose presence means the stage is done (checked on resume)
    outputs: list[Path]
    #: exit codes that still count as done (verify exits 1 when a check fails: a result, not a crash)
    ok_codes: tuple[int, ...] = (0,)

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-m", "harness", *self.args]


class Run:
    """A directory with ``run.json``; stages run in order, finished ones are reused.

    Raises :class:`RunError` when ``out`` cannot be written or its ``run.json`` is not a run record.
    """

    def __init__(self, out: Path, meta: dict[str, Any]) -> None:
        self.out = out
        self.path = out / "run.json"
        writable_dir(out)
        if self.path.is_dir():
            raise RunError(f"{self.path} is a directory")
        previous = _previous_record(self.path)
        out.mkdir(parents=True, exist_ok=True)
        self.record: dict[str, Any] = {
            **meta,
            "versions": versions(),
            "machine": {"cpu": cpu_name(), "cores": os.cpu_count()},
            "stages": previous.get("stages", {}),
        }
        if previous and previous.get("profile") != meta.get("profile"):
            self.record["stages"] = {}  # another profile's results are not reusable
        self.save()

    def save(self) -> None:
        write_text_atomic(self.path, strict_json(self.record, indent=2))

    def done(self, stage: Stage) -> bool:
        rec = self.record["stages"].get(stage.name)
        return bool(
            rec
            and rec.get("finished")
            and rec.get("command") == shlex.join(stage.args)
            and all(p.exists() for p in stage.outputs)
        )

    def run(self, stage: Stage, echo=print) -> dict[str, Any]:
        if self.done(stage):
            echo(f"[{stage.name}] reused (finished {self.record['stages'][stage.name]['finished']})")
            return self.record["stages"][stage.name]
        echo(f"[{stage.name}] harness {shlex.join(stage.args)}")
        start = time.monotonic()
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.record["stages"][stage.name] = {
            "command": shlex.join(stage.args),
            "started": started,
        }
        self.save()
        code = subprocess.call(stage.command)
        rec = self.record["stages"][stage.name]
        rec.update(seconds=round(time.monotonic() - start, 1), returncode=code)
        if code not in stage.ok_codes:
            self.save()
            raise StageFailed(
                f"stage {stage.name} failed with exit code {code}: harness {shlex.join(stage.args)}"
            )
        rec["finished"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.save()
        return rec
