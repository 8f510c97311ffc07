"""Resumable multi-stage runs: each stage is one ``harness`` command, recorded in ``run.json``.

Running stages as commands (not function calls) means ``run.json`` holds the exact
commands a user can rerun by hand, and a stage that crashes cannot corrupt the others.

A finished stage is reused only when nothing it depends on changed: its record holds a key
hashing its command, the content of its inputs (datasets, checkpoints, sampler files, earlier
stages' outputs), the package versions and the harness's own source, and the key must match.
It must also have been made here: each output directory has an untracked ``.run-origin`` id,
so a ``run.json`` committed from another machine (or another checkout) is shown as a
committed reference run and rerun, unless the caller asks to reuse it.

``run.json`` is data: :func:`read_record` checks the type of every field it knows before anything
uses one, and a rerun removes only the files the stage's record lists as its own, each only while
it is still the file the stage made (its size, mtime and SHA-256, :func:`fingerprint`; see
:meth:`Run.run`), never a file a user put there, and no stage writes through a linked folder.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any

from harness.errors import HarnessError
from harness.experiments.layout import Layout
from harness.io import (
    InputError,
    OutputError,
    linked_part,
    read_json,
    strict_json,
    writable_dir,
    write_text_atomic,
)
from harness.machine import cores, cpu_name, versions


class RunError(HarnessError):
    """An output directory that cannot be used, or a ``run.json`` that is not one."""


class StageFailed(RuntimeError):
    """A stage's command exited with an unexpected code."""


def _text(v: Any) -> bool:
    return isinstance(v, str)


def _integer(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _seconds(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0


def _texts(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _text_map(v: Any) -> bool:
    return isinstance(v, dict) and all(isinstance(x, str) for x in v.values())


def _fingerprints(v: Any) -> bool:
    """A stage's outputs: path -> :func:`fingerprint`, or (an older harness's) a plain list of paths."""
    if isinstance(v, list):
        return _texts(v)
    return isinstance(v, dict) and all(
        isinstance(f, dict)
        and set(f) == {"size", "mtime_ns", "sha256"}
        and _integer(f["size"])
        and _integer(f["mtime_ns"])
        and _text(f["sha256"])
        for f in v.values()
    )


def _machine(v: Any) -> bool:
    return (
        isinstance(v, dict) and _text(v.get("cpu", "")) and (v.get("cores") is None or _integer(v["cores"]))
    )


#: every field of ``run.json`` that is read, with its test and what it must be
RECORD_FIELDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "profile": (_text, "a string"),
    "workers": (lambda v: v is None or _integer(v), "an integer or null"),
    "versions": (_text_map, "an object of strings"),
    "machine": (_machine, 'an object {"cpu": string, "cores": integer or null}'),
    "problems": (_texts, "a list of strings"),
    "policies": (_texts, "a list of strings"),
    "planned": (_texts, "a list of strings"),
    "failed": (_text_map, "an object of strings"),
    "total_seconds": (_seconds, "a number of seconds"),
}
#: every field of a stage record, likewise (``command`` is required)
STAGE_FIELDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "command": (_text, "a string"),
    "started": (_text, "a string"),
    "finished": (_text, "a string"),
    "key": (_text, "a string"),
    "origin": (_text, "a string"),
    "budget": (_text, "a string"),
    "inputs": (_text_map, "an object of strings"),
    "seconds": (_seconds, "a number of seconds"),
    "returncode": (_integer, "an integer"),
    "outputs": (_fingerprints, 'an object of {"size", "mtime_ns", "sha256"} by path'),
}


def _wrong_field(fields: dict[str, tuple[Callable[[Any], bool], str]], obj: dict[str, Any]) -> str | None:
    """What is wrong with the first field of ``obj`` that fails its test, or None."""
    for key, (ok, what) in fields.items():
        if key in obj and not ok(obj[key]):
            return f"{key!r} is {json.dumps(obj[key])[:40]}, expected {what}"
    return None


def read_record(path: Path) -> dict[str, Any]:
    """The ``run.json`` of an earlier run ({} if there is none), every known field type-checked;
    :class:`RunError` (one line) if it is not a run record."""
    if not path.exists():
        return {}
    try:
        previous = read_json(path)
    except InputError as err:
        raise RunError(f"{path} is not a run record ({err}); move it away to start afresh") from None
    stages = previous.get("stages") if isinstance(previous, dict) else None
    if not isinstance(stages, dict):
        why = "expected an object with a 'stages' object of stage records"
    else:
        why = _wrong_field(RECORD_FIELDS, previous)
        for name, rec in stages.items():
            if why:
                break
            if not isinstance(rec, dict) or "command" not in rec:
                why = f"stage {name!r} is not an object with a 'command'"
            elif wrong := _wrong_field(STAGE_FIELDS, rec):
                why = f"stage {name!r}: {wrong}"
    if why:
        raise RunError(f"{path} is not a run record ({why}); move it away to start afresh")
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
    #: files and directories (inside the run directory) the stage writes: before it reruns, the files
    #: its record lists as its outputs are removed, so a resumable command (build-dataset) computes
    #: afresh instead of resuming a stale result; nothing else in them is touched (see :meth:`Run.run`)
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


#: a file's identity (device, inode, size, mtime, ctime): a file the command wrote or replaced has another
Identity = tuple[int, int, int, int, int]


def _identity(path: Path) -> Identity | None:
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def owned_files(out: Path, owned: Path) -> dict[str, Identity]:
    """Every file and link at or under ``owned`` (links are never followed: a linked folder is one
    entry), by its path relative to ``out`` in POSIX form."""
    try:
        if not stat.S_ISDIR(owned.lstat().st_mode):
            found = {owned}
        else:
            found = set()
            for root, dirs, files in os.walk(owned):  # does not descend into linked folders
                found.update(Path(root, n) for n in files)
                found.update(Path(root, n) for n in dirs if Path(root, n).is_symlink())
    except FileNotFoundError:
        return {}
    ids = {Path(os.path.relpath(p, out)).as_posix(): _identity(p) for p in found}
    return {name: i for name, i in ids.items() if i is not None}


def _real_folders(out: Path, rel: PurePosixPath) -> bool:
    """Every folder between ``out`` and ``out/rel`` exists and is a folder, not a link to one."""
    for i in range(1, len(rel.parts)):
        try:
            if not stat.S_ISDIR(out.joinpath(*rel.parts[:i]).lstat().st_mode):
                return False
        except FileNotFoundError:
            return False
    return True


def fingerprint(path: Path) -> dict[str, Any] | None:
    """What a stage's output was when the stage finished: size, mtime (ns) and SHA-256 of its bytes
    (of its target's name, for a link); None when nothing is there. Size and mtime alone could be
    copied from a user's file into a record; its SHA-256 needs its content, and the outputs are
    read anyway to key the stages that use them."""
    try:
        st = path.lstat()
        data = os.readlink(path).encode() if stat.S_ISLNK(st.st_mode) else path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):
        return None
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": hashlib.sha256(data).hexdigest()}


def remove_recorded(out: Path, owned: list[PurePosixPath], outputs: dict[str, Any] | list[str]) -> None:
    """Remove the files a stage's record lists (``outputs``: path relative to ``out`` ->
    :func:`fingerprint`) that are still what the stage made, and the folders that leaves empty. An
    entry outside ``owned``, reached through a link, or whose file changed since (a user's file, an
    edit), is not removed: a record is a data file, and may not choose what is deleted. A plain
    list (an older harness's record, no fingerprints) removes nothing."""
    if not isinstance(outputs, dict):
        return
    for entry, recorded in outputs.items():
        rel = PurePosixPath(entry)
        root = next((o for o in owned if rel == o or o in rel.parents), None)
        if rel.is_absolute() or ".." in rel.parts or root is None or not _real_folders(out, rel):
            continue
        path = out.joinpath(*rel.parts)
        try:
            if stat.S_ISDIR(path.lstat().st_mode) or fingerprint(path) != recorded:
                continue
            path.unlink()
        except FileNotFoundError:
            continue
        for parent in rel.parents:
            if len(parent.parts) < len(root.parts):
                break
            try:
                out.joinpath(*parent.parts).rmdir()
            except OSError:  # not empty (a user's file, another output): kept
                break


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
        self.path = Layout(out).record
        writable_dir(out)
        if self.path.is_dir():
            raise RunError(f"{self.path} is a directory")
        previous = read_record(self.path)
        out.mkdir(parents=True, exist_ok=True)
        self.origin = origin_id(out)
        #: per stage of this invocation: "ran", or "reused" (the record says when it finished)
        self.outcome: dict[str, str] = {}
        self.record: dict[str, Any] = {
            **meta,
            "versions": versions(),
            "machine": {"cpu": cpu_name(), "cores": cores()},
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

    def owned(self, stage: Stage) -> list[PurePosixPath]:
        """``stage.owned`` relative to the run directory; :class:`RunError` for one outside it."""
        rel = [PurePosixPath(Path(os.path.relpath(p, self.out)).as_posix()) for p in stage.owned]
        outside = [str(p) for p, r in zip(stage.owned, rel, strict=True) if r.parts[:1] in (("..",), ())]
        if outside:
            raise RunError(f"stage {stage.name} writes {outside[0]}, which is not inside {self.out}")
        for path in stage.owned:
            link = linked_part(self.out, path)
            if link is not None:
                raise OutputError(
                    f"stage {stage.name} writes under {link}, a symbolic link; the harness does not "
                    "write through one (remove it or choose another --out)"
                )
        return rel

    def files(self, stage: Stage) -> dict[str, Identity]:
        """Every file under the stage's owned paths now (:func:`owned_files`)."""
        return {k: v for p in stage.owned for k, v in owned_files(self.out, p).items()}

    def run(
        self, stage: Stage, echo: Callable[[str], None] = print, call: Call = subprocess.call
    ) -> dict[str, Any]:
        """Run ``stage`` (or reuse its finished result) and return its record; ``call`` runs the
        command and returns its exit code. :class:`StageFailed` when the code is not an ok one.

        Before the command runs, the files the stage's previous record lists as its ``outputs`` are
        removed; any other file under its owned paths (a user's, or one from a run recorded by an
        older harness, which kept no list) is left where it is and named in the log, and the
        command writes beside it. Afterwards (whatever its exit code), ``outputs`` lists every file
        under the owned paths that the command created or replaced, with its :func:`fingerprint`:
        what a rerun may remove, while it is unchanged. An owned path under a linked folder of the
        run is :class:`~harness.io.OutputError` before anything runs. A
        stage killed before that (SIGKILL, power cut) lists nothing, so its partial files stay.
        """
        owned = self.owned(stage)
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
            remove_recorded(self.out, owned, self.record["stages"].get(stage.name, {}).get("outputs", []))
            before = self.files(stage)
            if before:
                kept = sorted(before)
                echo(
                    f"[{stage.name}] kept {len(kept)} file(s) no run of the harness recorded: "
                    + ", ".join(kept[:3])
                    + (", ..." if len(kept) > 3 else "")
                )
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
        try:
            code = call(stage.command)
        finally:
            after = self.files(stage)
            with self.lock:
                made = sorted(p for p, i in after.items() if before.get(p) != i)
                rec["outputs"] = {p: f for p in made if (f := fingerprint(self.out / p)) is not None}
                self.save()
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
