"""Exact-MPC closed loops stored once, content-addressed, and reused by every later verify.

The exact-MPC closed loop a policy is compared with does not depend on the policy, and it is
most of a verify run's time. :class:`ClosedLoopCache` keeps each one on disk under a key that
hashes everything it depends on: the problem spec and the problem's content (:func:`problem_digest`:
its CasADi functions, what the solvers read from it, its source), the plant, the initial states'
bytes, the reference, the steps, the solver with its options and starts, the source of the code that
makes a closed loop (:func:`code_digest`: the simulator, the plants, the solver wrappers, this
module) and the package versions. Editing a problem's dynamics or cost, the simulator or a solver
wrapper thus gives another key: a miss, solved again, never a stale closed loop (an entry
written before content keys is never asked for again; ``harness dataset cache clear`` removes
it). An entry is a directory ``ROOT/KEY/`` with ``closed-loops.json`` and one Parquet part per
cycle count ``c`` (``parts/c-00007.parquet``), one row per initial state:

=============  ==========================  =============================================
column         type                        meaning
=============  ==========================  =============================================
state          int64                       row of the initial states
x              list<double> (steps+1)*n_x  the closed-loop states x_0..x_steps
u              list<double> steps*n_u      the applied controls u_0..u_{steps-1}
cost           double                      L on the nominal model (as the checks compute it)
failures       int64                       steps whose solve was not certified optimal
verdicts       list<string> (steps)        each step's certificate verdict
=============  ==========================  =============================================

Parts are written atomically and listed in the manifest only once in place (under a lock, so
two verifies may share a cache); only finite closed loops are stored. A part is used only if
its hash, columns and shapes match, its values are finite, its first states are the entry's
initial states, its states are what the entry's plant makes of its controls (re-simulated: a
hash can be recomputed, a closed loop cannot be faked without solving it) and its costs are
those states' L; otherwise it is solved again (with a warning), so a damaged or edited cache
costs time, never a wrong result. The reference window each part used is hashed into its
manifest entry and compared on load. ``harness dataset info|check`` read an entry (check runs
the validation a load does); ``harness dataset cache`` lists and clears, and touches only
folders laid out exactly as this module writes them (never through a symbolic link).
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import importlib.util
import json
import logging
import os
import re
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from harness.dataset.schema import DatasetError
from harness.dataset.store import read_parquet, read_part
from harness.errors import HarnessError
from harness.io import InputError, read_json, user_cache_root, write_atomic
from harness.machine import package_versions
from harness.parallel import cached_problem
from harness.plants import Plant, parse_plant
from harness.problems import Problem, ProblemError, parse_stored_spec, problem_from_stored
from harness.sampling import parse_reference
from harness.simulation import closed_loop_cost, reference_values, simulate
from harness.solvers import Starts

log = logging.getLogger(__name__)

MANIFEST = "closed-loops.json"
FORMAT = "rmpc-harness-closed-loops/1"
#: the modules whose source makes an exact-MPC closed loop, hashed into the key (:func:`code_digest`):
#: the simulator and its task, the plants, the ops, the solver wrappers (factory, certificate,
#: starts, options) and this module; the problem's own modules are in :func:`problem_digest`
CLOSED_LOOP_CODE = (
    "harness.mpc_cache",
    "harness.ops",
    "harness.parallel",
    "harness.plants",
    "harness.simulation",
    "harness.solvers",
    "harness.solvers.base",
    "harness.solvers.buffered",
    "harness.solvers.casadi_nlp",
    "harness.solvers.certificate",
    "harness.solvers.options",
    "harness.solvers.starts",
)
#: and, for the acados solvers, their wrapper
ACADOS_CODE = ("harness.solvers.acados",)
#: the problem's CasADi functions (:class:`~harness.problems.base.Problem`), serialised into its digest
CASADI_FUNCTIONS = ("casadi_step", "casadi_utility", "casadi_terminal", "casadi_constraints")
#: packages whose version can change an exact-MPC result
SOLVER_PACKAGES = ("rmpc-harness", "numpy", "scipy", "casadi")
#: the cache's location unless ``--mpc-cache`` names one
ENV = "RMPC_HARNESS_CACHE"
_PART = re.compile(r"parts/c-(\d{5})\.parquet")
_KEY = re.compile(r"[0-9a-f]{64}")
#: what ``harness dataset cache clear`` takes: the start of a key, as ``cache list`` prints it
_KEY_PREFIX = re.compile(r"[0-9a-f]{1,64}")
#: the files of an entry: the manifest, parts, and :func:`~harness.io.write_atomic`'s temporary files
_ENTRY_FILE = re.compile(rf"{re.escape(MANIFEST)}|\.{re.escape(MANIFEST)}\.[^/]+\.tmp")
_PART_FILE = re.compile(r"c-\d{5}\.parquet|\.c-\d{5}\.parquet\.[^/]+\.tmp")
#: the content digests in an entry's spec (:func:`closed_loop_spec`)
CONTENT_DIGESTS = ("problem_sha256", "code_sha256")
#: a stored closed loop is re-simulated on load and must agree to this relative tolerance
REPLAY_RTOL = 1e-9

SCHEMA = pa.schema(
    [
        ("state", pa.int64()),
        ("x", pa.list_(pa.float64())),
        ("u", pa.list_(pa.float64())),
        ("cost", pa.float64()),
        ("failures", pa.int64()),
        ("verdicts", pa.list_(pa.string())),
    ]
)


def default_root() -> Path:
    """``$RMPC_HARNESS_CACHE``, else :func:`harness.io.user_cache_root` (the platform's user cache
    directory, where acados' generated code and the native kernels go too)."""
    env = os.environ.get(ENV)
    return Path(env).expanduser() if env else user_cache_root()


def closed_loops_dir(root: Path) -> Path:
    return Path(root) / "closed-loops"


def array_sha256(a: np.ndarray) -> str:
    """The hash of an array's float64 bytes and shape (C order)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return hashlib.sha256(json.dumps(a.shape).encode() + a.tobytes()).hexdigest()


@dataclasses.dataclass
class Runs:
    """One cycle count's closed loops from every initial state."""

    x: np.ndarray  # (K, steps+1, n_x)
    u: np.ndarray  # (K, steps, n_u)
    cost: np.ndarray  # (K,)
    failures: np.ndarray  # (K,)
    verdicts: list[list[str]]  # K lists of steps verdicts
    #: time inside the closed loops, summed over the states
    seconds: float = 0.0
    #: "solved" in this run, or "cache PATH"
    source: str = "solved"


def closed_loop_spec(
    problem_spec: dict[str, Any],
    plant: str,
    x0: np.ndarray,
    reference: str,
    steps: int,
    solver: str,
    options: dict[str, Any],
) -> dict[str, Any]:
    """Everything an exact-MPC closed loop depends on but the cycle count (the entry's identity): the
    problem by name and parameters and by content, the code that makes the loop, the versions."""
    problem = cached_problem(problem_spec)
    return {
        "problem": problem_spec,
        "problem_sha256": problem_digest(problem),
        "plant": plant,
        "x0_sha256": array_sha256(x0),
        "initial_states": int(x0.shape[0]),
        "reference": reference,
        "steps": int(steps),
        "solver": solver,
        "options": options,
        "code_sha256": code_digest(solver),
        "starts": Starts.default(problem).spec(),
        "versions": solver_versions(solver),
    }


def problem_digest(problem: Problem) -> str:
    """The sha256 of what the problem puts into an exact-MPC closed loop, beyond its name.

    The serialised CasADi functions of its dynamics, stage cost, terminal cost and path
    constraints (every expression at its parameters, module constants and helpers included; the
    same bytes in every process), what the solvers read from it besides (sizes, ``dt``, ``N_max``,
    control bounds, x0 box, constraint names and scales, terminal cost or not, convexity, model
    kind, solver options), and the source files of the modules its classes come from (what runs
    in numpy: the plant's step, the costs a multistart compares, code for other parameters).
    """
    declared = {
        "spec": problem.spec,
        "sizes": [problem.n_x, problem.n_u, problem.n_r, problem.n_h],
        "dt": float(problem.dt),
        "N_max": problem.N_max,
        "u_min": _floats(problem.u_min),
        "u_max": _floats(problem.u_max),
        "x0_box": [_floats(problem.x0_low), _floats(problem.x0_high)],
        "constraints": list(problem.constraint_names),
        "constraint_scale": _floats(problem.constraint_scale),
        "terminal_cost": problem.has_terminal_cost,
        "convex": bool(problem.convex),
        "model": problem.model_kind,
        "solver_options": problem.solver_options,
    }
    modules = {cls.__module__ for cls in type(problem).__mro__ if not _is_stdlib(cls.__module__)}
    content = {
        "declared": declared,
        "casadi": {name: _text_sha256(getattr(problem, name).serialize()) for name in CASADI_FUNCTIONS},
        "source": {name: _module_sha256(sys.modules.get(name)) for name in sorted(modules)},
    }
    return hashlib.sha256(json.dumps(content, sort_keys=True, default=repr).encode()).hexdigest()


def code_digest(solver: str) -> str:
    """The sha256 of the source of the code that makes a closed loop with ``solver``
    (:data:`CLOSED_LOOP_CODE`, and :data:`ACADOS_CODE` for the acados solvers): the files' bytes,
    by module name, so the same code is the same key in any checkout."""
    names = CLOSED_LOOP_CODE + (ACADOS_CODE if solver.startswith("acados") else ())
    return sources_digest({name: module_file(name) for name in names})


def module_file(name: str) -> Path | None:
    """The source file of module ``name`` (not imported if it was not), None if it has none."""
    spec = importlib.util.find_spec(name)
    return Path(spec.origin) if spec is not None and spec.has_location and spec.origin else None


def sources_digest(files: dict[str, Path | None]) -> str:
    """The sha256 of each named file's bytes, sorted by name (a missing file hashes as missing)."""
    return hashlib.sha256(
        json.dumps({name: _file_sha256(path) for name, path in sorted(files.items())}).encode()
    ).hexdigest()


def _text_sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _file_sha256(path: Path | None) -> str | None:
    try:
        return None if path is None else hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _module_sha256(module: Any) -> str | None:
    file = getattr(module, "__file__", None)
    return _file_sha256(Path(file)) if file else None


def _is_stdlib(module: str) -> bool:
    """``object``, ``abc.ABC``, ``typing.Generic``...: bases that are not the problem's own code."""
    return module.partition(".")[0] in sys.stdlib_module_names


def _floats(values: Iterable[float] | float) -> list[float]:
    return np.asarray(values, dtype=float).reshape(-1).tolist()


def solver_versions(solver: str) -> dict[str, str]:
    """The package versions an exact-MPC result depends on (acados' runtime for its solvers)."""
    found = package_versions(SOLVER_PACKAGES)
    if solver.startswith("acados"):
        from harness.solvers.acados import runtime_version

        found["acados"] = runtime_version()
    return found


def spec_key(spec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def part_name(c: int) -> str:
    return f"parts/c-{c:05d}.parquet"


def validate_manifest(m: Any, file: Path) -> dict[str, Any]:
    """``m`` if it has the shape this module writes, else :class:`DatasetError` naming ``file``."""
    why = _manifest_problem(m)
    if why:
        raise DatasetError(f"{file} is not a valid closed-loop manifest: {why}")
    return m


def _manifest_problem(m: Any) -> str | None:
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        return f"format must be {json.dumps(FORMAT)}"
    spec = m.get("spec")
    if not isinstance(spec, dict) or not isinstance(m.get("key"), str) or not _KEY.fullmatch(m["key"]):
        return "spec (an object) and key (a sha256) are required"
    if spec_key(spec) != m["key"]:
        return "key is not the hash of spec"
    try:
        parse_stored_spec(spec.get("problem"), "spec.problem")
    except ProblemError as err:
        return str(err)
    for name in ("plant", "reference", "solver", "x0_sha256"):
        if not isinstance(spec.get(name), str):
            return f"spec.{name} must be a string"
    for name in CONTENT_DIGESTS:  # absent from entries written before content keys
        if name in spec and not (isinstance(spec[name], str) and _KEY.fullmatch(spec[name])):
            return f"spec.{name} must be a sha256"
    if not isinstance(spec.get("options"), dict):
        return "spec.options must be an object"
    for name in ("initial_states", "steps"):
        if not isinstance(spec.get(name), int) or isinstance(spec.get(name), bool) or spec[name] < 1:
            return f"spec.{name} must be an integer >= 1"
    parts = m.get("parts")
    if not isinstance(parts, dict):
        return "parts must be an object"
    for name, info in parts.items():
        match = _PART.fullmatch(name)
        if not match or not isinstance(info, dict) or info.get("cycles") != int(match[1]):
            return f"parts lists {json.dumps(name)}, not parts/c-NNNNN.parquet with its cycles"
        if not isinstance(info.get("sha256"), str) or not _KEY.fullmatch(info["sha256"]):
            return f"parts[{json.dumps(name)}].sha256 must be a sha256"
        if not isinstance(info.get("reference_sha256"), str):
            return f"parts[{json.dumps(name)}].reference_sha256 is required"
        why = _part_info_problem(info, spec)
        if why:
            return f"parts[{json.dumps(name)}].{why}"
    return None


def _part_info_problem(info: dict[str, Any], spec: dict[str, Any]) -> str | None:
    """What is wrong with a part's counts (``dataset info`` prints them, load reads ``seconds``)."""
    if _int(info.get("rows")) != spec["initial_states"]:
        return f"rows must be the entry's {spec['initial_states']} initial states"
    failures = _int(info.get("failures"))
    if failures is None or not 0 <= failures <= spec["initial_states"] * spec["steps"]:
        return "failures must be an integer from 0 to initial_states x steps"
    if not _finite(info.get("mean_cost")):
        return "mean_cost must be a finite number"
    if not _finite(info.get("seconds")) or info["seconds"] < 0:
        return "seconds must be a finite number >= 0"
    return None


def _int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)


def read_manifest(path: Path) -> dict[str, Any]:
    """An entry's validated ``closed-loops.json``; :class:`DatasetError` when missing or malformed."""
    file = Path(path) / MANIFEST
    if not file.exists():
        raise DatasetError(f"{path} is not a closed-loop cache entry (no {MANIFEST})")
    try:
        return validate_manifest(read_json(file), file)
    except InputError as err:
        raise DatasetError(str(err)) from None


def is_entry(path: Path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def _layout_problem(entry: Path) -> str | None:
    """Why ``entry`` is not a folder laid out as this module writes it (None: it is): a folder named
    by a key holding the manifest, ``parts/`` and their temporary files only, none of them a link."""
    entry = Path(entry)
    if entry.is_symlink():
        return f"a symbolic link (to {os.readlink(entry)}), never followed"
    if not entry.is_dir():
        return "not a directory"
    if not _KEY.fullmatch(entry.name):
        return "not named by a cache key (64 hex digits)"
    for child in os.scandir(entry):
        if child.name == "parts" and child.is_dir(follow_symlinks=False):
            foreign = [f.name for f in os.scandir(child) if not _is_file(f, _PART_FILE)]
            if foreign:
                return f"parts/ holds {foreign[0]!r}, which the harness does not write"
        elif not _is_file(child, _ENTRY_FILE):
            return f"holds {child.name!r}, which the harness does not write"
    return None


def _is_file(child: os.DirEntry, names: re.Pattern) -> bool:
    return bool(names.fullmatch(child.name)) and child.is_file(follow_symlinks=False)


def _entry_problem(entry: Path) -> str | None:
    """Why ``entry`` is not a cache entry of ours (layout, manifest, a name that is its key), or None."""
    why = _layout_problem(entry)
    if why is None:
        try:
            if read_manifest(entry)["key"] != Path(entry).name:
                why = "its manifest's key is not its folder's name"
        except DatasetError as err:
            why = str(err)
    return why


@contextmanager
def _locked(entry: Path) -> Iterator[None]:
    """Serialise manifest updates of one entry between processes (the kernel drops it on death)."""
    fd = os.open(entry, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _decode(data: bytes, k_states: int, steps: int, n_x: int, n_u: int) -> Runs | str:
    """A part's runs, or why they cannot be used (columns, rows, lengths)."""
    try:
        table = read_parquet(data)
    except (OSError, pa.ArrowException) as err:
        return f"not a readable Parquet file ({str(err).splitlines()[0]})"
    if not table.schema.remove_metadata().equals(SCHEMA) or table.num_rows != k_states:
        return "columns or row count do not match"
    if table["state"].to_pylist() != list(range(k_states)):
        return "states are not 0..K-1 in order"
    try:
        x = np.asarray(table["x"].to_pylist(), dtype=float).reshape(k_states, steps + 1, n_x)
        u = np.asarray(table["u"].to_pylist(), dtype=float).reshape(k_states, steps, n_u)
    except ValueError:
        return "x or u does not have the entry's shape"
    verdicts = table["verdicts"].to_pylist()
    failures = table["failures"].to_numpy()
    if any(v is None or len(v) != steps for v in verdicts) or np.any((failures < 0) | (failures > steps)):
        return "verdicts or failures do not fit the steps"
    return Runs(x, u, table["cost"].to_numpy(), failures, verdicts)


class _Replay:
    """The stored controls, step by step: re-simulating them gives the states they must have made."""

    def __init__(self, u: np.ndarray) -> None:
        self.u = u

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return self.u[:, k]


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all(np.abs(a - b) <= REPLAY_RTOL * (1.0 + np.abs(b))))


def _replay_problem(
    runs: Runs, spec: dict[str, Any], info: dict[str, Any], problem: Problem, plant: Plant, r: np.ndarray
) -> str | None:
    """Why stored runs are not the closed loops they claim to be (None: they are): values not
    finite, first states not the entry's, states that the plant does not make of the controls,
    costs that are not the states' L on ``problem``, or manifest counts that do not match."""
    if not _finite_runs(runs):
        return "states, controls or costs are not finite"
    if array_sha256(runs.x[:, 0]) != spec["x0_sha256"]:
        return "its first states are not the entry's initial states"
    replayed = simulate(_Replay(runs.u), plant.step, runs.x[:, 0], r, spec["steps"], 1).x
    if not _close(runs.x, replayed):
        off = float(np.max(np.abs(runs.x - replayed)))
        return f"its states do not follow from the controls through plant {plant.spec} (off by {off:.3g})"
    if not _close(runs.cost, closed_loop_cost(problem, runs.x, runs.u, r)):
        return "its cost column is not the L of its states and controls"
    if int(np.sum(runs.failures)) != info["failures"] or not _close(np.mean(runs.cost), info["mean_cost"]):
        return "the manifest's failures or mean_cost do not match the part"
    return None


def _usable_part(
    entry: Path, manifest: dict[str, Any], c: int, problem: Problem, plant: Plant, r: np.ndarray
) -> Runs | str:
    """Part ``c``'s runs if every check passes (hash, columns, shapes, the replay), else why not:
    the one validation a load and ``harness dataset check`` share."""
    spec, info = manifest["spec"], manifest["parts"][part_name(c)]
    data, why = read_part(entry, part_name(c), info)
    runs = why or _decode(data, spec["initial_states"], spec["steps"], problem.n_x, problem.n_u)
    if isinstance(runs, str):
        return runs
    return _replay_problem(runs, spec, info, problem, plant, r) or runs


def _finite_runs(runs: Runs) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in (runs.x, runs.u, runs.cost))


class ClosedLoopCache:
    """Closed loops under ``root`` (see the module docstring); ``root=None`` stores nothing."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = None if root is None else closed_loops_dir(Path(root))
        self._warned = False

    def entry(self, spec: dict[str, Any]) -> Path | None:
        return None if self.root is None else self.root / spec_key(spec)

    def load(self, spec: dict[str, Any], c: int, r: np.ndarray, n_x: int, n_u: int) -> Runs | None:
        """The stored runs at ``c`` if present, intact and re-simulated to the same states for this
        reference window (see the module docstring), else None."""
        entry = self.entry(spec)
        if entry is None or not (entry.is_symlink() or is_entry(entry)):
            return None
        why = _layout_problem(entry)
        try:
            manifest = None if why else read_manifest(entry)
        except DatasetError as err:
            why = str(err)
        if why:
            log.warning("ignoring the cached closed loops in %s: %s", entry, why)
            return None
        if manifest["spec"] != spec or part_name(c) not in manifest["parts"]:
            return None
        info = manifest["parts"][part_name(c)]
        if info["reference_sha256"] != array_sha256(r):
            return None
        try:  # the caller's own problem and plant (the manifest's spec is the caller's)
            problem = cached_problem(spec["problem"])
            runs = _usable_part(entry, manifest, c, problem, parse_plant(spec["plant"], problem), r)
        except HarnessError as err:
            runs = str(err)
        if isinstance(runs, str) or (runs.x.shape[2], runs.u.shape[2]) != (n_x, n_u):
            why = runs if isinstance(runs, str) else "x or u does not have the problem's shape"
            log.warning("%s: %s; solving those closed loops again", entry / part_name(c), why)
            return None
        return dataclasses.replace(runs, seconds=float(info["seconds"]))

    def save(self, spec: dict[str, Any], c: int, r: np.ndarray, runs: Runs) -> None:
        """Store one cycle count's runs; a cache that cannot be written warns once and is skipped."""
        entry = self.entry(spec)
        if entry is None:
            return
        if not _finite_runs(runs):  # a load would refuse them: solved again next time
            log.info("not caching the closed loops at c = %d: they hold non-finite values", c)
            return
        why = _layout_problem(entry) if entry.is_symlink() or entry.exists() else None
        if why:
            log.warning("not writing to the closed-loop cache entry %s: %s", entry, why)
            return
        k_states = runs.x.shape[0]
        table = pa.table(
            {
                "state": np.arange(k_states, dtype=np.int64),
                "x": [row.ravel().tolist() for row in runs.x],
                "u": [row.ravel().tolist() for row in runs.u],
                "cost": np.asarray(runs.cost, dtype=float),
                "failures": np.asarray(runs.failures, dtype=np.int64),
                "verdicts": runs.verdicts,
            },
            schema=SCHEMA,
        )
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        data = sink.getvalue().to_pybytes()
        try:
            (entry / "parts").mkdir(parents=True, exist_ok=True)
            with _locked(entry):
                write_atomic(entry / part_name(c), data)
                manifest = self._manifest(entry, spec)
                manifest["parts"][part_name(c)] = {
                    "cycles": c,
                    "sha256": hashlib.sha256(data).hexdigest(),
                    "reference_sha256": array_sha256(r),
                    "rows": k_states,
                    "failures": int(np.sum(runs.failures)),
                    "mean_cost": float(np.mean(runs.cost)),
                    "seconds": runs.seconds,
                }
                manifest["updated"] = _now()
                text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
                write_atomic(entry / MANIFEST, text.encode())
        except OSError as err:
            if not self._warned:
                log.warning("cannot write the closed-loop cache %s (%s); going on without it", entry, err)
                self._warned = True

    @staticmethod
    def _manifest(entry: Path, spec: dict[str, Any]) -> dict[str, Any]:
        """The entry's manifest to extend (a fresh one when missing or unusable)."""
        if is_entry(entry):
            try:
                manifest = read_manifest(entry)
                if manifest["spec"] == spec:
                    return manifest
            except DatasetError as err:
                log.warning("replacing the unusable manifest of %s: %s", entry, err)
        return {"format": FORMAT, "key": spec_key(spec), "spec": spec, "created": _now(), "parts": {}}


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def describe_entry(path: str | Path) -> dict[str, Any]:
    """JSON-able summary of one entry: its spec and per c the states, failures, mean L, seconds;
    every part re-hashed (``damaged_parts`` names the ones that would be solved again)."""
    path = Path(path)
    manifest = read_manifest(path)
    damaged = {}
    for name, info in manifest["parts"].items():
        _, why = read_part(path, name, info)
        if why is not None:
            damaged[name] = why
    parts = sorted(manifest["parts"].values(), key=lambda p: p["cycles"])
    return {
        "path": str(path),
        "kind": "closed-loops",
        "key": manifest["key"],
        "spec": manifest["spec"],
        "created": manifest.get("created"),
        "updated": manifest.get("updated"),
        "cycles": [
            {k: p.get(k) for k in ("cycles", "rows", "failures", "mean_cost", "seconds")} for p in parts
        ],
        "damaged_parts": damaged,
        "bytes": sum(f.lstat().st_size for f in path.rglob("*") if not f.is_symlink() and f.is_file()),
    }


def format_entry(summary: dict[str, Any]) -> str:
    """The text ``harness dataset info`` prints for a closed-loop entry."""
    spec = summary["spec"]
    lines = [
        f"closed loops {summary['key'][:16]}  ({summary['path']}, {summary['bytes'] / 1e6:.2f} MB)",
        f"  problem {json.dumps(spec['problem'])}",
        f"  plant {spec['plant']}  solver {spec['solver']} {json.dumps(spec['options'])}",
        f"  {spec['initial_states']} initial states (sha256 {spec['x0_sha256'][:12]}...), "
        f"{spec['steps']} steps, reference {spec['reference']}",
        f"  content: {_content_text(spec)}",
        "  c   states  failed solves  mean L          solve s",
    ]
    for p in summary["cycles"]:
        row = f"  {p['cycles']:<3} {p['rows']:<7} {p['failures']:<14} {p['mean_cost']:<15.6g}"
        lines.append(f"{row} {p['seconds']:.1f}")
    for name, why in summary["damaged_parts"].items():
        lines.append(f"  DAMAGED {name}: {why} (it will be solved again)")
    return "\n".join(lines)


def _content_text(spec: dict[str, Any]) -> str:
    """The entry's content digests, or that it predates them (its key is then never asked for)."""
    if not all(name in spec for name in CONTENT_DIGESTS):
        return "not recorded (written before closed loops were keyed on content: never reused)"
    return f"problem sha256 {spec['problem_sha256'][:12]}..., code sha256 {spec['code_sha256'][:12]}..."


def check_entry(path: str | Path, problem: Any = None) -> list[str]:
    """One message per part a load would not use (the same validation: hash, columns, the replay
    through the entry's plant, the costs on its reference) and for a problem, plant or reference
    that cannot be built (empty: intact and usable); :class:`DatasetError` if ``path`` is not an
    entry."""
    path = Path(path)
    manifest = read_manifest(path)
    spec = manifest["spec"]
    problems = [f"layout: {why}" for why in [_layout_problem(path)] if why]
    try:
        pb = problem_from_stored(spec["problem"], problem, source=str(path))
        plant = parse_plant(spec["plant"], pb)
        reference, _ = parse_reference(spec["reference"], pb.n_r)
    except HarnessError as err:  # without them the parts can only be re-hashed
        hashes = {name: read_part(path, name, info)[1] for name, info in manifest["parts"].items()}
        return [*problems, f"problem: {err}", *(f"{name}: {why}" for name, why in hashes.items() if why)]
    for name, info in manifest["parts"].items():
        r = reference_values(reference, pb.dt, spec["steps"] + info["cycles"])
        if info["reference_sha256"] != array_sha256(r):
            problems.append(f"{name}: its reference window is not spec.reference's")
            continue
        runs = _usable_part(path, manifest, info["cycles"], pb, plant, r)
        if isinstance(runs, str):
            problems.append(f"{name}: {runs}")
    return problems


def _cache_folder(root: str | Path) -> Path:
    """``ROOT/closed-loops``; :class:`DatasetError` when it or the root is a link or not a folder
    (the cache commands never delete or list through a link)."""
    root = Path(root)
    for path in (root, closed_loops_dir(root)):
        if path.is_symlink():
            raise DatasetError(f"cache {path} is a symbolic link; name the folder it points to with --dir")
        if path.exists() and not path.is_dir():
            raise DatasetError(f"cache {path} is not a directory")
    return closed_loops_dir(root)


def scan(root: str | Path) -> tuple[list[Path], list[tuple[Path, str]]]:
    """The entries under a cache root (oldest first) and everything else in its ``closed-loops/``
    folder with why it is not an entry of ours (a link, a foreign file, a malformed manifest...)."""
    base = _cache_folder(root)
    good, bad = [], []
    for path in sorted(base.iterdir()) if base.is_dir() else []:
        why = _entry_problem(path)
        if why:
            bad.append((path, why))
        else:
            good.append(path)
    return sorted(good, key=lambda p: p.stat().st_mtime), bad


def entries(root: str | Path) -> list[Path]:
    """The entries under a cache root, oldest first (see :func:`scan`)."""
    return scan(root)[0]


def clear(root: str | Path, keys: list[str] | None = None) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Delete every entry (or those whose key starts with one of ``keys``); returns what went, and
    what was left with why: folders that are not entries of ours (links included) are never
    touched, and an entry's files are removed through folder descriptors opened without following
    links, so nothing outside the cache folder is reached even if the folder changes meanwhile."""
    for key in keys or []:
        if not _KEY_PREFIX.fullmatch(key):
            raise DatasetError(
                f"a cache key to clear must be the start of a key (hex digits, as `harness dataset cache "
                f"list` prints it), got {key!r}"
            )
    good, bad = scan(root)

    def chosen(path: Path) -> bool:
        return keys is None or any(path.name.startswith(k) for k in keys)

    gone, kept = [], [(path, why) for path, why in bad if chosen(path)]
    base = closed_loops_dir(Path(root))
    for entry in filter(chosen, good):
        try:
            _remove_entry(base, entry.name)
            gone.append(entry)
        except OSError as err:
            kept.append((entry, f"not deleted: {err.strerror or err}"))
    return gone, kept


def _remove_entry(base: Path, name: str) -> None:
    """Unlink the manifest, parts and temporary files of entry ``name`` and remove its folders
    (anything else left in them makes the removal fail, so it stays)."""
    flags = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW
    base_fd = os.open(base, flags)
    try:
        entry_fd = os.open(name, flags, dir_fd=base_fd)
        try:
            if "parts" in os.listdir(entry_fd):
                parts_fd = os.open("parts", flags, dir_fd=entry_fd)
                try:
                    for file in filter(_PART_FILE.fullmatch, os.listdir(parts_fd)):
                        os.unlink(file, dir_fd=parts_fd)
                finally:
                    os.close(parts_fd)
                os.rmdir("parts", dir_fd=entry_fd)
            for file in filter(_ENTRY_FILE.fullmatch, os.listdir(entry_fd)):
                os.unlink(file, dir_fd=entry_fd)
        finally:
            os.close(entry_fd)
        os.rmdir(name, dir_fd=base_fd)
    finally:
        os.close(base_fd)
