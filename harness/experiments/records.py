"""The files a finished stage leaves, read as data: every value a report uses is type-checked first.

A run directory may be damaged, edited or another version's; :func:`verify_problem` and the
training-log readers say which value is wrong in one line, so a report shows "damaged" (the
leaderboard) or refuses with :class:`~harness.experiments.pipeline.RunError` (reproduce), never a
traceback or a number read from the wrong place.
"""

from __future__ import annotations

import math
from pathlib import Path, PurePosixPath
from typing import Any

from harness.checks.closed_loop import MAX_COST_RATIO
from harness.checks.policy_error import ERROR_FROM, MAX_ERROR
from harness.experiments.pipeline import RunError
from harness.io import InputError, read_jsonl
from harness.report import SCHEMA


def _number(v: Any) -> bool:
    """A finite number: the harness writes a missing value as null, so NaN or Infinity is damage."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


NUMBER, COUNT = (_number, "a finite number"), (_count, "an integer")
TEXT = (lambda v: isinstance(v, str), "a string")
#: every value the reports read from a verify report (its tables and figures), by where it is:
#: a key ending in ``!`` must be there, one ending in ``?`` may be null; ``[x]`` is a list of x
VERIFY_TYPES: dict[str, Any] = {
    "header": {},
    "thresholds": {ERROR_FROM.name: COUNT, MAX_ERROR.name: NUMBER, MAX_COST_RATIO.name: NUMBER},
    "checks": {
        "policy_error": {"horizons": [{"N!": COUNT, "e!": NUMBER}]},
        "bellman": {"horizons": [{"cost_gap_mean!": NUMBER}]},
        "closed_loop": {
            "cycles": [
                {
                    "c!": COUNT,
                    "ratio!?": NUMBER,
                    "L_policy_mean!": NUMBER,
                    "ratio_ci?": {"low?": NUMBER, "high?": NUMBER},
                }
            ]
        },
        "constraints": {
            "skipped?": TEXT,
            "closed_loop?": {
                "policy!": {
                    "step_share!?": NUMBER,
                    "trajectory_share!?": NUMBER,
                    "trajectory_ucb95!?": NUMBER,
                }
            },
            "open_loop?": {"policy!": {"step_share!?": NUMBER}},
        },
    },
}
#: likewise for a report of the schema before (``harness.verify/1``, the committed runs): its
#: constraint tallies are read per step only (its bound treated a trajectory's steps as independent
#: trials, which they are not: it is not shown)
VERIFY_TYPES_V1: dict[str, Any] = {
    **VERIFY_TYPES,
    "checks": {
        **VERIFY_TYPES["checks"],
        "constraints": {
            "skipped?": TEXT,
            "closed_loop?": {"policy!": {"share!?": NUMBER}},
            "open_loop?": {"policy!": {"share!?": NUMBER}},
        },
    },
}
#: likewise for the last record of a training log
LOG_TYPES: dict[str, Any] = {
    "wall_s?": NUMBER,
    "iteration?": COUNT,
    "status?": (lambda v: v in ("stalled", "saturated"), "stalled or saturated"),
}


def wrong_type(value: Any, types: Any, where: str = "") -> str | None:
    """Where ``value`` first differs from ``types`` (:data:`VERIFY_TYPES`'s form), or None."""
    if isinstance(types, dict):
        if not isinstance(value, dict):
            return f"{where or 'the file'} is not an object"
        for key, inner in types.items():
            name = key.rstrip("!?")
            if name not in value:
                if "!" in key:
                    return f"{where}.{name} is missing".lstrip(".")
                continue
            if value[name] is None and "?" in key:
                continue
            if why := wrong_type(value[name], inner, f"{where}.{name}".lstrip(".")):
                return why
        return None
    if isinstance(types, list):
        if not isinstance(value, list):
            return f"{where} is not a list"
        return next((w for i, v in enumerate(value) if (w := wrong_type(v, types[0], f"{where}[{i}]"))), None)
    test, what = types
    return None if test(value) else f"{where} is {str(value)[:30]!r}, expected {what}"


def verify_problem(verify: dict[str, Any]) -> str | None:
    """Where a verify report (an object with checks, as :func:`~harness.report.verify_status` sees it)
    first differs from what its schema promises, or None: the types, one row per N and per c, and
    figures that are files of the report's own folder."""
    why = wrong_type(verify, VERIFY_TYPES if verify.get("schema") == SCHEMA else VERIFY_TYPES_V1)
    if why:
        return why
    checks = verify["checks"]
    for name, rows, key in (("policy_error", "horizons", "N"), ("closed_loop", "cycles", "c")):
        seen = [row[key] for row in checks.get(name, {}).get(rows, [])]
        if len(seen) != len(set(seen)):
            return f"checks.{name}.{rows} lists a {key} twice"
    for name, section in checks.items():
        figures = section.get("figures", []) if isinstance(section, dict) else []
        if not isinstance(figures, list) or not all(_inside(f) for f in figures):
            return f"checks.{name}.figures is not a list of files inside the report's folder"
    return None


def _inside(name: Any) -> bool:
    """A relative path that stays inside its folder."""
    return isinstance(name, str) and bool(name) and not PurePosixPath(name).is_absolute() and (
        ".." not in PurePosixPath(name).parts
    )


#: an evaluation record of a training log: e_N by N (null: a diverged run), where and when
EVAL_TYPES: dict[str, Any] = {"iteration!": COUNT, "wall_s!": NUMBER, "run?": COUNT}


def _evaluation_problem(rec: Any, horizons: set[str] | None) -> str | None:
    """Why an evaluation record cannot be read (None: it can); ``horizons`` those of the first."""
    if why := wrong_type(rec, EVAL_TYPES):
        return why
    e = rec["e_N"]
    if not isinstance(e, dict) or not e or not all(k.isdigit() for k in e):
        return "e_N is not an object of e by N"
    if not all(v is None or _number(v) for v in e.values()):
        return "an e_N value is not a finite number or null"
    if horizons is not None and set(e) != horizons:
        return f"e_N has N = {', '.join(sorted(e, key=int))}, not the first evaluation's"
    return None


def read_training_log(path: Path) -> list[dict[str, Any]]:
    """A training log's records ([] when there is none); :class:`RunError` naming a damaged line: one
    that is not JSON, or an evaluation (a record with ``e_N``) of the wrong types or other N."""
    if not path.exists():
        return []
    try:
        lines = list(read_jsonl(path))
    except InputError as err:
        raise RunError(str(err)) from None
    bad = next(((n, why) for n, _, why in lines if why), None)
    horizons = None
    for n, rec, _ in lines:
        if bad:
            break
        if isinstance(rec, dict) and "e_N" in rec:
            if why := _evaluation_problem(rec, horizons):
                bad = (n, why)
            horizons = horizons or set(rec["e_N"])
    if bad:
        raise RunError(f"{path}:{bad[0]}: {bad[1]}; the training log is damaged")
    return [rec for _, rec, _ in lines]


def training_summary(path: Path) -> dict[str, Any]:
    """Wall time, iterations and a health warning (stalled, saturated: :mod:`harness.policies.health`)
    from a training log's last record; a log that cannot be read says so."""
    if not path.exists():
        return {}
    try:
        records = list(read_jsonl(path))
    except InputError as err:
        return {"train_note": f"damaged training log ({err})"}
    bad = next(((n, why) for n, _, why in records if why), None)
    if bad:
        return {"train_note": f"damaged training log (line {bad[0]}: {bad[1]})"}
    last = records[-1][1] if records else {}
    if why := wrong_type(last, LOG_TYPES):
        return {"train_note": f"damaged training log (line {records[-1][0]}: {why})"}
    if not last:
        return {}
    summary = {"train_s": last.get("wall_s"), "iterations": last.get("iteration")}
    return {**summary, "train_status": last["status"]} if last.get("status") else summary


def made_with(record: dict[str, Any]) -> str:
    """What a run record says it was made with: package versions, CPU and cores (one line)."""
    machine = record.get("machine", {})
    versions = ", ".join(f"{k} {v}" for k, v in record.get("versions", {}).items())
    return f"Versions: {versions}; CPU: {machine.get('cpu', '?')} x {machine.get('cores', '?')}."
