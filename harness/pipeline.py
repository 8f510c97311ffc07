"""Resumable multi-stage runs: each stage is one ``harness`` command, recorded in ``run.json``.

Running stages as commands (not function calls) means ``run.json`` holds the exact
commands a user can rerun by hand, and a stage that crashes cannot corrupt the others.

A finished stage is reused only when nothing it depends on changed: its record holds a key
hashing its command, the content of its inputs (datasets, checkpoints, sampler files, earlier
stages' outputs), the package versions and the harness's own source, and the key must match.
It must also have been made here: each output directory has an untracked ``.run-origin`` id,
so a ``run.json`` committed from another machine (or another checkout) is shown as a
committed reference run and rerun, unless the caller asks to reuse it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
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
    #: files and directories whose content the result depends on (part of the stage's key)
    inputs: list[Path] = field(default_factory=list)
    #: files and directories the stage writes and nothing else does: removed before it reruns, so a
    #: resumable command (build-dataset) computes afresh instead of resuming a stale result
    owned: list[Path] = field(default_factory=list)

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-m", "harness", *self.args]


#: files that change on every write without changing a result (temporary names, origins)
_SKIPPED = (".tmp", ".run-origin")


def content_digest(path: Path) -> str:
    """sha256 of a file's bytes, or of a directory's files (relative names and contents, sorted);
    ``missing`` when there is nothing at ``path``."""
    path = Path(path)
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    if not path.is_dir():
        return "missing"
    h = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file() and not p.name.endswith(_SKIPPED)):
        h.update(f"{file.relative_to(path)}\0{hashlib.sha256(file.read_bytes()).hexdigest()}\n".encode())
    return h.hexdigest()


@lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 of the harness's own Python source (harness, policies, solvers): a result made by
    other code is another result, whatever the version number says."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for package in ("harness", "policies", "solvers"):
        for file in sorted((root / package).rglob("*.py")):
            h.update(f"{file.relative_to(root)}\0".encode() + file.read_bytes())
    return h.hexdigest()


def stage_key(stage: Stage, inputs: dict[str, str]) -> str:
    """What a stage's result depends on, hashed: command, input contents, versions, code."""
    parts = {
        "command": shlex.join(stage.args),
        "inputs": inputs,
        "versions": versions(),
        "code": code_digest(),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def origin_id(out: Path) -> str:
    """This output directory's own id (``OUT/.run-origin``, untracked): records carrying another
    id were made elsewhere."""
    file = out / ".run-origin"
    try:
        text = file.read_text().strip()
        if text:
            return text
    except OSError:
        pass
    text = uuid.uuid4().hex
    write_text_atomic(file, text + "\n")
    return text


#: how a stage's command is run: ``subprocess.call`` here, or a task on a Dask cluster
Call = Callable[[Sequence[str]], int]


class Run:
    """A directory with ``run.json``; stages run in order, finished ones are reused.

    Stages may run from several threads at once (the suite runs independent chains side by
    side): the record is changed and saved under one lock.

    Raises :class:`RunError` when ``out`` cannot be written or its ``run.json`` is not a run record.
    """

    def __init__(
        self, out: Path, meta: dict[str, Any], reuse_committed: bool = False, carry: tuple[str, ...] = ()
    ) -> None:
        """``carry``: keys of the previous record (of the same profile) kept besides its stages."""
        self.out = out
        self.lock = threading.RLock()
        self.reuse_committed = reuse_committed
        self.path = out / "run.json"
        writable_dir(out)
        if self.path.is_dir():
            raise RunError(f"{self.path} is a directory")
        previous = _previous_record(self.path)
        out.mkdir(parents=True, exist_ok=True)
        self.origin = origin_id(out)
        #: per stage of this invocation: "ran", or "reused" (the record says when it finished)
        self.outcome: dict[str, str] = {}
        self.record: dict[str, Any] = {
            **meta,
            "versions": versions(),
            "machine": {"cpu": cpu_name(), "cores": os.cpu_count()},
            "stages": previous.get("stages", {}),
        }
        if previous and previous.get("profile") != meta.get("profile"):
            self.record["stages"] = {}  # another profile's results are not reusable
        else:
            self.record.update({k: previous[k] for k in carry if k in previous})
        self.save()

    def save(self) -> None:
        with self.lock:
            write_text_atomic(self.path, strict_json(self.record, indent=2))

    def inputs(self, stage: Stage) -> dict[str, str]:
        return {str(p): content_digest(p) for p in stage.inputs}

    def why_rerun(self, stage: Stage, inputs: dict[str, str]) -> str | None:
        """None when the recorded result can be reused, else why the stage runs (for the log);
        ``inputs`` are the stage's input digests, hashed once by the caller."""
        rec = self.record["stages"].get(stage.name)
        if not rec or not rec.get("finished"):
            return "not run yet" if not rec else "did not finish"
        if rec.get("command") != shlex.join(stage.args):
            return "its command changed"
        if "key" not in rec:
            return "recorded without an input key (by an older harness)"
        if rec.get("key") != stage_key(stage, inputs):
            old = rec.get("inputs") or {}
            changed = [p for p, d in inputs.items() if old.get(p) != d]
            what = f"inputs changed: {', '.join(changed)}" if changed else "code or package versions changed"
            return f"{what} since {rec['finished']}"
        missing = [str(p) for p in stage.outputs if not p.exists()]
        if missing:
            return f"output missing: {', '.join(missing)}"
        if rec.get("origin") != self.origin and not self.reuse_committed:
            return (
                f"the recorded result ({rec['finished']}) is a committed reference run made elsewhere; "
                "rerunning it here (--reuse-committed keeps it)"
            )
        return None

    def done(self, stage: Stage) -> bool:
        return self.why_rerun(stage, self.inputs(stage)) is None

    def run(
        self, stage: Stage, echo: Callable[[str], None] = print, call: Call = subprocess.call
    ) -> dict[str, Any]:
        """Run ``stage`` (or reuse its finished result) and return its record; ``call`` runs the
        command and returns its exit code. :class:`StageFailed` when the code is not an ok one."""
        inputs = self.inputs(stage)
        key = stage_key(stage, inputs)
        with self.lock:
            why = self.why_rerun(stage, inputs)
            if why is None:
                rec = self.record["stages"][stage.name]
                here = rec.get("origin") == self.origin
                where = "here" if here else "elsewhere: a committed reference run"
                echo(f"[{stage.name}] reused: inputs unchanged (finished {rec['finished']}, {where})")
                self.outcome[stage.name] = "reused" if here else "reused committed"
                return rec
            self.outcome[stage.name] = "ran"
            if stage.name in self.record["stages"]:
                echo(f"[{stage.name}] rerun: {why}")
            for path in stage.owned:
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path)
                elif path.exists() or path.is_symlink():
                    path.unlink()
            echo(f"[{stage.name}] harness {shlex.join(stage.args)}")
            started = datetime.now(timezone.utc).isoformat(timespec="seconds")
            rec = {
                "command": shlex.join(stage.args),
                "started": started,
                "inputs": inputs,
                "key": key,
                "origin": self.origin,
            }
            self.record["stages"][stage.name] = rec
            self.save()
        start = time.monotonic()
        code = call(stage.command)
        with self.lock:
            rec.update(seconds=round(time.monotonic() - start, 1), returncode=code)
            if code not in stage.ok_codes:
                self.save()
                raise StageFailed(
                    f"stage {stage.name} failed with exit code {code}: harness {shlex.join(stage.args)}"
                )
            rec["finished"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
            self.save()
        return rec
