"""``harness suite publish``: a suite run's balanced RMPC policies shipped as pretrained policies.

The run directory is data: only its own regular files are shipped (never a link or a file with other
hard links), and a destination is replaced only when an earlier publish wrote it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from harness.experiments.layout import SuiteLayout, slug
from harness.experiments.pipeline import RunError, read_record
from harness.experiments.suite import record_problems
from harness.io import InputError, read_json, strict_json, writable_file, write_atomic, write_text_atomic

#: what ``publish`` ships per problem: the balanced RMPC run (the project's recommended objective)
SHIPPED_POLICY = "rmpc-balanced"


def _run_file(out: Path, path: Path, what: str) -> bytes:
    """The bytes of one file of the run at ``out``: a regular file inside it, not a link (to
    /etc/passwd, say) nor reached through one out of the run; :class:`RunError` otherwise."""
    if path.is_symlink():
        raise RunError(f"{what} {path} is a symbolic link; publish ships only the run's own files")
    if path.is_file() and path.stat().st_nlink > 1:
        raise RunError(f"{what} {path} has other hard links; publish ships only the run's own files")
    if not path.resolve().is_relative_to(out.resolve()):
        raise RunError(f"{what} {path} is outside the run directory {out}")
    if not path.is_file():
        raise RunError(f"{what} {path} is missing or not a file, though its stage finished; rerun the suite")
    try:
        return path.read_bytes()
    except OSError as err:
        raise RunError(f"cannot read {what} {path}: {err.strerror or err}") from None


def _published(path: Path) -> dict[str, Any] | None:
    """The manifest an earlier publish wrote at ``path``, or None when the file is not one: an object
    of at least one entry, each with every field :func:`publish` writes (``{}`` is anyone's)."""
    try:
        manifest = read_json(path)
    except InputError:
        return None
    entries = (
        isinstance(manifest, dict)
        and bool(manifest)
        and all(
            isinstance(e, dict)
            and set(e) == set(MANIFEST_FIELDS)
            and all(isinstance(e[k], str) for k in MANIFEST_FIELDS if k != "seconds")
            for e in manifest.values()
        )
    )
    return manifest if entries else None


#: the fields of each entry of ``suite-policies.json``
MANIFEST_FIELDS = ("problem", "command", "finished", "seconds", "source")


def _same_bytes(path: Path, data: bytes) -> bool:
    try:
        return path.read_bytes() == data
    except OSError:
        return False


def publish(out: Path, dest: Path, skip: tuple[str, ...] = ("vehicle",)) -> list[Path]:
    """Copy each problem's finished ``rmpc-balanced`` run of the suite at ``out`` (exit 0: not one
    that stalled) to ``dest/PROBLEM-rmpc.pt`` with its log, and record where it came from and the
    command that trained it in ``dest/suite-policies.json`` (problems in ``skip`` keep their own policy).

    Everything is checked before anything is written: the record's types and problems (registered
    ones only), each shipped file (a regular file of the run, not a link, not missing), and each
    destination, which may replace only what an earlier publish wrote (listed in its manifest and
    still a checkpoint or a training log, or byte for byte the file being shipped); a file of the
    run with other hard links (possibly to a file outside it) is not shipped. Each file is written
    atomically (a link at the destination is replaced, never written through), the manifest last.
    """
    from harness.policies.runs import _is_checkpoint, _is_log  # torch: only when publishing

    at = SuiteLayout(out)
    path = at.record
    record = read_record(path)
    if not record:
        raise RunError(f"{path} not found: publish needs a finished suite run")
    problems = record_problems(record, path)
    manifest_path = at.manifest(dest)
    writable_file(manifest_path, "publish manifest", ours=lambda p: _published(p) is not None)
    manifest = (_published(manifest_path) if manifest_path.exists() else None) or {}
    earlier = set(manifest)  # the problems an earlier publish shipped here
    files: list[tuple[Path, bytes]] = []
    for spec in problems:
        name = slug(spec)
        rec = record["stages"].get(at.train_stage(spec, SHIPPED_POLICY), {})
        if spec in skip or not rec.get("finished") or rec.get("returncode") != 0:
            continue  # unfinished, or stalled (exit 1): verified and shown, never shipped
        ckpt = at.checkpoint(spec, SHIPPED_POLICY)
        target = at.published(dest, spec)
        pair = [
            (target, _run_file(out, ckpt, "checkpoint")),
            (target.with_suffix(".jsonl"), _run_file(out, ckpt.with_suffix(".jsonl"), "training log")),
        ]
        for (file, data), kind in zip(pair, (_is_checkpoint, _is_log), strict=True):
            # listed by an earlier publish and still a file of its kind, or the very bytes shipped
            listed = name in earlier
            writable_file(
                file,
                "published file",
                ours=lambda p, d=data, listed=listed, kind=kind: (
                    listed and (p.is_symlink() or kind(p))  # a link is replaced, never written through
                )
                or _same_bytes(p, d),
            )
        files += pair
        manifest[name] = {
            "problem": spec,
            "command": f"harness {rec['command']}",
            "finished": rec["finished"],
            "seconds": rec.get("seconds"),
            "source": json.dumps({"suite": str(out), "profile": record.get("profile")}),
        }
    dest.mkdir(parents=True, exist_ok=True)
    for file, data in files:
        write_atomic(file, data)
    write_text_atomic(manifest_path, strict_json(manifest, indent=2))
    return [file for file, _ in files[::2]]
