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
import re
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from harness.dataset.schema import DatasetError, schema
from harness.io import InputError, read_json, write_atomic
from harness.machine import versions
from harness.problems import ProblemError, parse_stored_spec, problem_from_stored
from harness.solvers.starts import LEVELS, MAX_RANDOM_STARTS
from harness.solvers.stored_options import stored_options_problem

log = logging.getLogger(__name__)

MANIFEST = "dataset.json"
#: /2: every row carries its optimality certificate (verdict and residuals); /3: and how its
#: starts found it (``spec.starts``, the ``starts``, ``start`` and ``start_gap`` columns)
FORMAT = "rmpc-harness-dataset/3"
#: parts live in their own folder so that ``pandas.read_parquet(DIR / "parts")`` and friends read it
PARTS = "parts"


#: the part files' schema metadata key holding the starts their rows were found from
STARTS_KEY = b"rmpc-harness.starts"


def starts_text(starts: dict[str, Any]) -> bytes:
    """``spec.starts`` as a part's metadata stores it."""
    return json.dumps(starts, sort_keys=True).encode()


def starts_problem(starts: Any) -> str | None:
    """Why a stored ``spec.starts`` is not the :meth:`~harness.solvers.Starts.spec` of a build (None if it
    is)."""
    if not isinstance(starts, dict) or set(starts) != {"exhaustive", "random", "seed", "levels"}:
        return "must be {exhaustive, random, seed, levels}"
    if not isinstance(starts["exhaustive"], bool):
        return "exhaustive must be true or false"
    if not _is_int(starts["random"], 0) or starts["random"] > MAX_RANDOM_STARTS:
        return f"random must be an integer in 0..{MAX_RANDOM_STARTS}"
    if not _is_int(starts["seed"], -(2**63)):
        return "seed must be an integer"
    if starts["levels"] != list(LEVELS):
        return f"levels {starts['levels']!r} are not this harness's {list(LEVELS)}"
    return None


def part_name(k: int) -> str:
    """Part ``k``'s path relative to the dataset directory (the manifest's key)."""
    return f"{PARTS}/part-{k:05d}.parquet"


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


_PART = re.compile(r"parts/part-(\d{5,})\.parquet")
_SHA256 = re.compile(r"[0-9a-f]{64}")


def read_manifest(path: str | Path) -> dict[str, Any]:
    """``dataset.json`` of the dataset at ``path``, checked by :func:`validate_manifest`."""
    file = Path(path) / MANIFEST
    if not file.exists():
        raise DatasetError(f"{path} is not a dataset (no {MANIFEST})")
    try:
        manifest = read_json(file)
    except InputError as err:
        raise DatasetError(str(err)) from None
    return validate_manifest(manifest, file)


def validate_manifest(manifest: Any, file: str | Path) -> dict[str, Any]:
    """``manifest`` if it has the shape this module writes, else :class:`DatasetError` naming
    ``file`` and the first thing wrong. Every reader goes through here, so no later code meets a
    missing key, a wrong type or a part name outside ``parts/`` (a foreign or edited file)."""
    problem = _manifest_problem(manifest)
    if problem:
        raise DatasetError(f"{file} is not a valid dataset manifest: {problem}")
    return manifest


def _is_int(value: Any, low: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}.get(
        type(value), "null" if value is None else "a number" if isinstance(value, (int, float)) else "?"
    )


def _manifest_problem(m: Any) -> str | None:
    """The first way ``m`` differs from a manifest's shape (None: it has the shape)."""
    if not isinstance(m, dict):
        return f"expected a JSON object, got {_kind(m)}"
    if m.get("format") != FORMAT:
        return f"format is {json.dumps(m.get('format'))}, expected {json.dumps(FORMAT)}"
    spec = m.get("spec")
    if not isinstance(spec, dict):
        return f"spec must be an object, got {_kind(spec)}"
    for key in ("problem", "solvers", "horizons", "part_size", "starts"):
        if key not in spec:
            return f"spec.{key} is missing"
    why = starts_problem(spec["starts"])
    if why:
        return f"spec.starts: {why}"
    try:
        parse_stored_spec(spec["problem"], "spec.problem")
    except ProblemError as err:
        return str(err)
    solvers = spec["solvers"]
    if not isinstance(solvers, list) or not solvers:
        return "spec.solvers must be a non-empty list"
    for i, s in enumerate(solvers):
        if (
            not isinstance(s, dict)
            or not isinstance(s.get("name"), str)
            or not isinstance(s.get("options"), dict)
        ):
            return f'spec.solvers[{i}] must be {{"name": str, "options": {{...}}, ...}}'
        if why := stored_options_problem(s["name"], s["options"]):  # re-solves obey them: data only
            return f"spec.solvers[{i}].options: {why}"
    if len({s["name"] for s in solvers}) != len(solvers):
        return "spec.solvers names a solver twice"
    horizons = spec["horizons"]
    if not isinstance(horizons, list) or not horizons or not all(_is_int(n, 1) for n in horizons):
        return "spec.horizons must be a non-empty list of integers >= 1"
    if horizons != sorted(set(horizons)):
        return "spec.horizons must be increasing"
    if not _is_int(spec["part_size"], 1):
        return "spec.part_size must be an integer >= 1"
    if "points" in spec:
        points = spec["points"]
        if not isinstance(points, dict) or not _is_int(points.get("count")):
            return 'spec.points must be {"sha256": str, "count": int}'
        count = points["count"]
    else:
        if not _is_int(spec.get("samples"), 1) or not _is_int(spec.get("seed"), -(2**63)):
            return "spec needs samples (an integer >= 1) and seed (an integer), or points"
        if not isinstance(spec.get("sampler"), dict):
            return "spec.sampler must be an object"
        count = spec["samples"]
    n_parts = m.get("n_parts")
    want = -(-count // spec["part_size"])
    if not _is_int(n_parts) or n_parts != want:
        return f"n_parts must be {want} ({count} samples in parts of {spec['part_size']})"
    parts = m.get("parts")
    if not isinstance(parts, dict):
        return f"parts must be an object, got {_kind(parts)}"
    for name, info in parts.items():
        match = _PART.fullmatch(name)
        if not match or int(match[1]) >= n_parts or name != part_name(int(match[1])):
            return f"parts lists {json.dumps(name)}, not a part name parts/part-NNNNN.parquet below n_parts"
        if not (
            isinstance(info, dict)
            and isinstance(info.get("sha256"), str)
            and _SHA256.fullmatch(info["sha256"])
            and _is_int(info.get("rows"))
            and _is_int(info.get("failures"))
            and isinstance(info.get("samples"), list)
            and len(info["samples"]) == 2
            and all(_is_int(v) for v in info["samples"])
        ):
            shape = '{"sha256": hex, "rows": int, "samples": [int, int], "failures": int}'
            return f"parts[{json.dumps(name)}] must be {shape}"
        k = int(match[1])
        first, last = k * spec["part_size"], min((k + 1) * spec["part_size"], count) - 1
        if info["samples"] != [first, last]:
            return f"parts[{json.dumps(name)}].samples must be [{first}, {last}] (of {count} samples)"
        if info["failures"] > info["rows"]:
            return f"parts[{json.dumps(name)}].failures is more than its rows"
    if not isinstance(m.get("complete"), bool) or not _is_int(m.get("rows")):
        return "complete (a boolean) and rows (an integer) are required"
    if m["complete"] != (len(parts) == n_parts):
        return f"complete must say whether every part is listed ({len(parts)} of {n_parts} are)"
    if m["rows"] != sum(info["rows"] for info in parts.values()):
        return "rows must be the sum of the parts' rows"
    if not isinstance(m.get("points_path"), (str, type(None))):
        return "points_path must be a string or null"
    return None


def problem_status(manifest: dict[str, Any], problem: Any = None, source: str = "") -> str | None:
    """Why the manifest's problem cannot be loaded (None: it can), with ``problem`` the user named."""
    try:
        problem_from_stored(manifest["spec"]["problem"], problem, source=source or "the dataset")
    except ProblemError as err:
        return str(err)
    return None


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
        try:  # a removed parts/ folder is rebuilt: reconcile redoes every part it listed
            (out / PARTS).mkdir(exist_ok=True)
        except OSError as err:
            raise DatasetError(f"cannot use {out / PARTS}: {err.strerror or err}") from None
        if not (out / PARTS).is_dir():
            raise DatasetError(f"{out / PARTS} is not a directory; move it away to resume the build")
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
        "failures": int(
            table.num_rows - pc.sum(pc.equal(table["verdict"], "optimal").cast(pa.int64())).as_py()
        ),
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
    part_schema = schema(with_point_id="points" in manifest["spec"])
    for k, (first, last, rows) in expected.items():
        name, file = part_name(k), out / part_name(k)
        if name in parts:
            if file.exists() and sha256_file(file) == parts[name]["sha256"]:
                continue
            log.warning("%s is missing or does not match its hash; solving it again", file)
            del parts[name]
        elif file.exists():
            try:
                table = read_parquet(file.read_bytes())
                ids = table["sample_id"].to_numpy()
                fits = (
                    table.schema.remove_metadata().equals(part_schema)
                    and table.num_rows == rows
                    and (ids.min(), ids.max()) == (first, last)
                )
            except (OSError, pa.ArrowException, KeyError, ValueError):
                fits = False
            if fits:
                parts[name] = part_summary(table, (first, last), sha256_file(file))
                log.info("adopted %s (written before the manifest was updated)", file)
    write_manifest(out, manifest)


def content_hash(manifest: dict[str, Any]) -> str:
    """One hash over every part's hash: it names the dataset's content and changes with any part."""
    digests = "".join(f"{name}:{p['sha256']}\n" for name, p in sorted(manifest["parts"].items()))
    return hashlib.sha256(digests.encode()).hexdigest()


def read_part(path: Path, name: str, info: dict[str, Any]) -> tuple[bytes | None, str | None]:
    """A listed part's bytes, read once and checked against its hash; or why it cannot be used
    (``"missing"``, unreadable, a hash that does not match), so the bytes hashed are the bytes used."""
    try:
        data = (path / name).read_bytes()
    except FileNotFoundError:
        return None, "missing"
    except OSError as err:
        return None, f"unreadable ({err.strerror or err})"
    digest = hashlib.sha256(data).hexdigest()
    if digest != info["sha256"]:
        return None, f"sha256 {digest[:12]}... does not match the manifest's {info['sha256'][:12]}..."
    return data, None


def read_parquet(data: bytes, columns: list[str] | None = None) -> pa.Table:
    """A Parquet file's bytes decoded on the calling thread: the one way parts are read.

    ``pq.read_table`` scans on Arrow's thread pool, which can drop its last reference to the bytes
    after the call returned; that needs the GIL, and at interpreter exit it aborts the process
    ("terminate called without an active exception"). Parts are small; one thread reads them fast.
    """
    with pq.ParquetFile(pa.BufferReader(data)) as file:
        return file.read(columns=columns, use_threads=False)


def incomplete(manifest: dict[str, Any]) -> list[str]:
    """The message for a build that has not written every part (empty when it has)."""
    if manifest["complete"]:
        return []
    return [
        f"incomplete: {len(manifest['parts'])} of {manifest['n_parts']} parts; "
        "resume the build with the same command"
    ]
