"""A dataset directory on disk: the manifest, part names and hashes, one build at a time, and
recovery after a crash.

Every file is written with :func:`harness.io.write_atomic` and the manifest lists a part only
after the part is in place, so whatever moment a build is killed at, :func:`reconcile` can
make the manifest list exactly the good parts on disk and the build resumes from there.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from harness.dataset.schema import DatasetError
from harness.io import versions, write_atomic

log = logging.getLogger(__name__)

MANIFEST = "dataset.json"
FORMAT = "rmpc-harness-dataset/1"
#: parts live in their own folder so that ``pandas.read_parquet(DIR / "parts")`` and friends read it
PARTS = "parts"


def part_name(k: int) -> str:
    """Part ``k``'s path relative to the dataset directory (the manifest's key)."""
    return f"{PARTS}/part-{k:05d}.parquet"


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_manifest(path: str | Path) -> dict[str, Any]:
    file = Path(path) / MANIFEST
    try:
        return json.loads(file.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path} is not a dataset (no {MANIFEST})") from None
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read {file}: {err}") from None


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Update the totals and the time stamp, then replace ``dataset.json`` atomically."""
    parts = manifest["parts"]
    manifest["rows"] = sum(p["rows"] for p in parts.values())
    manifest["complete"] = len(parts) == manifest["n_parts"]
    manifest["updated"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    write_atomic(path / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def spec_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [
        f"{k}: {json.dumps(old.get(k))} (on disk) vs {json.dumps(new.get(k))}"
        for k in keys
        if old.get(k) != new.get(k)
    ]


def open_dataset(out: Path, spec: dict[str, Any], n_parts: int, points_path: str | None) -> dict[str, Any]:
    """The existing manifest if its spec matches (else :class:`DatasetError`), or a new one."""
    if (out / MANIFEST).exists():
        manifest = read_manifest(out)
        diff = spec_differences(manifest["spec"], spec)
        if diff:
            raise DatasetError(
                f"{out} holds a dataset built with a different spec ({'; '.join(diff)}); "
                "rerun the original command to resume it, or choose another --out"
            )
        if manifest.get("versions") != versions():
            log.warning("resuming %s with other package versions than it was started with", out)
        return manifest
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} exists, is not empty and holds no {MANIFEST}; choose another --out")
    (out / PARTS).mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": FORMAT,
        "spec": spec,
        "points_path": points_path,
        "versions": versions(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "n_parts": n_parts,
        "parts": {},
    }
    write_manifest(out, manifest)
    return manifest


@contextmanager
def build_lock(out: Path) -> Iterator[None]:
    """One build per directory at a time: a lock the kernel drops when the process dies."""
    fd = os.open(out / PARTS, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetError(f"another build is writing to {out}; wait for it or stop it") from None
        yield
    finally:
        os.close(fd)


def part_summary(table: pa.Table, lo_hi: tuple[int, int], digest: str) -> dict[str, Any]:
    """A part's manifest entry: hash, rows, first and last sample id, failed rows."""
    return {
        "sha256": digest,
        "rows": table.num_rows,
        "samples": list(lo_hi),
        "failures": int(table.num_rows - pc.sum(table["success"].cast(pa.int64())).as_py()),
    }


def reconcile(out: Path, manifest: dict[str, Any], expected: dict[int, tuple[int, int, int]]) -> None:
    """Make the manifest list exactly the good parts on disk after a crash (call under the lock).

    ``expected`` maps part ``k`` -> ``(first sample id, last sample id, rows)``. Stale
    temporary files go; a listed part whose hash does not match is redone; a complete
    part renamed into place just before a kill (not yet listed) is adopted.
    """
    for tmp in [*(out / PARTS).glob(".part-*.tmp"), *out.glob(f".{MANIFEST}.*.tmp")]:
        tmp.unlink()
    parts = manifest["parts"]
    for k, (first, last, rows) in expected.items():
        name, file = part_name(k), out / part_name(k)
        if name in parts:
            if file.exists() and sha256_file(file) == parts[name]["sha256"]:
                continue
            log.warning("%s is missing or does not match its hash; solving it again", file)
            del parts[name]
        elif file.exists():
            try:
                table = pq.read_table(file)
            except (OSError, pa.ArrowException):
                table = None
            ids = None if table is None else table["sample_id"].to_numpy()
            if table is not None and table.num_rows == rows and (ids.min(), ids.max()) == (first, last):
                parts[name] = part_summary(table, (first, last), sha256_file(file))
                log.info("adopted %s (written before the manifest was updated)", file)
    write_manifest(out, manifest)


def content_hash(manifest: dict[str, Any]) -> str:
    """One hash over every part's hash: it names the dataset's content and changes with any part."""
    digests = "".join(f"{name}:{p['sha256']}\n" for name, p in sorted(manifest["parts"].items()))
    return hashlib.sha256(digests.encode()).hexdigest()


def check_dataset(path: str | Path) -> list[str]:
    """Re-hash every part: one message per missing or corrupt part (empty = intact)."""
    path = Path(path)
    manifest = read_manifest(path)
    problems = []
    for name, info in manifest["parts"].items():
        file = path / name
        if not file.exists():
            problems.append(f"{name}: missing")
        elif (digest := sha256_file(file)) != info["sha256"]:
            problems.append(
                f"{name}: sha256 {digest[:12]}... does not match the manifest's {info['sha256'][:12]}..."
            )
    if not manifest["complete"]:
        problems.append(
            f"incomplete: {len(manifest['parts'])} of {manifest['n_parts']} parts; "
            "resume the build with the same command"
        )
    return problems
