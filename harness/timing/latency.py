"""Per-problem batch-1 latency: what a run is asked to time, and the reader of its rows.

``harness/timing/benchmarks/test_problem_latency.py`` times, for every problem asked for, at
N = c = the problem's ``N_max`` and from the same closed-loop step: the exact solvers' core calls
(:data:`EXACT`, warm-started), one acados SQP-RTI step (:data:`RTI`) and every policy asked for at
batch 1 (torch, and the native kernel where there is one). ``harness bench --problem/--policy``
passes the request in the environment (:data:`ENV_PROBLEMS`, :data:`ENV_POLICIES`), checked here
before pytest starts and again by the module.

:func:`problem_latency` reads one pytest-benchmark JSON into a table per problem; its speed ratios
are against references measured in the same run (same process, same points):

- ``ratio_vs_fastest_exact`` = the fastest exact solver's median / the row's median, where only an
  exact solver whose every timed problem was certified optimal can be the reference;
- ``ratio_vs_rti`` = the RTI step's median / the row's median.

Above 1 the row is faster than the reference. What could not be timed (a solver or kernel that
cannot be built here) is listed under ``unavailable`` with its reason.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from harness.errors import HarnessError
from harness.io import loads
from harness.problems import Problem, get_problem
from harness.timing.runs import BenchReportError, Timing, load_run

#: ``;``-separated problem specs (a spec holds ``:`` and ``,``, never ``;``); default :data:`DEFAULT_PROBLEMS`
ENV_PROBLEMS = "HARNESS_BENCH_PROBLEMS"
#: JSON ``{problem spec: [policy spec, ...]}``; unset: the shipped ``rmpc:pretrained/NAME`` of a problem NAME
ENV_POLICIES = "HARNESS_BENCH_POLICIES"
DEFAULT_PROBLEMS = ("vehicle",)
#: ``extra_info["kind"]`` of every latency benchmark; ``extra_info["role"]`` is one of :data:`ROLES`
KIND = "problem_latency"
ROLES = ("solver", "rti", "policy")
#: exact solvers timed (converged, warm-started) and the real-time iteration
EXACT = ("ipopt", "fatrop", "acados")
RTI = "acados-rti"
#: policy backends timed at batch 1
BACKENDS = ("torch", "native")
#: ``extra_info`` keys the reader needs
REQUIRED = ("problem", "role", "label", "backend", "n_x", "n_u", "N")


class LatencyError(HarnessError):
    """A latency request (problems, policies) or a latency row that cannot be used."""


# -- the request ----------------------------------------------------------------------------------
def parse_problems(text: str | None) -> list[str]:
    """``"chain:masses=3;cartpole"`` -> the specs; unset or blank: :data:`DEFAULT_PROBLEMS`."""
    specs = [s.strip() for s in (text or "").split(";") if s.strip()]
    specs = specs or list(DEFAULT_PROBLEMS)
    twice = sorted({s for s in specs if specs.count(s) > 1})
    if twice:
        raise LatencyError(f"problem {twice[0]!r} is asked for twice")
    return specs


def default_policies(problems: Sequence[str]) -> dict[str, list[str]]:
    """The shipped RMPC policy of every problem that has one (``rmpc:pretrained/NAME``)."""
    from harness.policies.loaders import shipped

    ours = set(shipped("rmpc"))
    return {p: [f"rmpc:pretrained/{p}"] for p in problems if f"pretrained/{p}" in ours}


def parse_policies(text: str | None, problems: Sequence[str]) -> dict[str, list[str]]:
    """``{problem: [policy spec, ...]}`` from :data:`ENV_POLICIES` (unset: :func:`default_policies`)."""
    if text is None:
        return default_policies(problems)
    try:
        value = loads(text)
    except ValueError as err:
        raise LatencyError(f"{ENV_POLICIES} is not JSON ({err})") from None
    shape = "a JSON object {problem spec: [policy spec, ...]}"
    if not isinstance(value, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) and s for s in v) for v in value.values()
    ):
        raise LatencyError(f"{ENV_POLICIES} must be {shape}")
    for problem, specs in value.items():
        if problem not in problems:
            asked = ", ".join(problems)
            raise LatencyError(f"policies for problem {problem!r}, which is not asked for ({asked})")
        twice = sorted({s for s in specs if specs.count(s) > 1})
        if twice:
            raise LatencyError(f"policy {twice[0]!r} is asked for twice on {problem!r}")
    return {problem: list(specs) for problem, specs in value.items() if specs}


def policy_option(value: str, problems: Sequence[str]) -> tuple[str, str]:
    """``PROBLEM=SPEC`` -> ``(PROBLEM, SPEC)``, PROBLEM one of ``problems``.

    A problem spec may hold ``=`` itself (``chain:masses=3=rmpc:p.pt``), so PROBLEM is the asked-for
    spec that ``value`` starts with followed by ``=`` (only one can: every item of a spec is key=value).
    """
    found = [p for p in problems if value.startswith(f"{p}=") and len(value) > len(p) + 1]
    if not found:
        raise LatencyError(
            f"--policy {value!r}: expected PROBLEM=SPEC with PROBLEM one of the problems asked for "
            f"({', '.join(problems)})"
        )
    problem = max(found, key=len)
    return problem, value[len(problem) + 1 :]


def load_latency_policy(problem: Problem, spec: str) -> Any:
    """The policy ``spec`` for ``problem``; it must answer at c = ``problem.N_max`` (the timed step)."""
    from harness.policies import load_policy

    try:
        policy = load_policy(spec, problem)
    except HarnessError as err:
        raise LatencyError(f"policy {spec!r} for {problem.name}: {err}") from None
    if policy.max_cycles < problem.N_max:
        raise LatencyError(
            f"policy {spec!r} answers for 1..{policy.max_cycles} cycles; latency is timed at "
            f"c = N_max = {problem.N_max} of {problem.name}"
        )
    horizons = getattr(policy, "horizons", None)  # an MLP bank answers at its own horizons only
    if horizons is not None and problem.N_max not in horizons:
        raise LatencyError(
            f"policy {spec!r} has no network for N = N_max = {problem.N_max} of {problem.name} "
            f"(horizons {', '.join(map(str, horizons))})"
        )
    return policy


def check_request(problems: Sequence[str], policies: Mapping[str, Sequence[str]]) -> None:
    """Every problem builds and every policy loads for its problem (raises :class:`LatencyError`)."""
    for spec in problems:
        problem = get_problem(spec)
        for policy in policies.get(spec, ()):
            load_latency_policy(problem, policy)


def request_environment(
    problems: Sequence[str], policies: Sequence[str], environ: Mapping[str, str]
) -> dict[str, str]:
    """``environ`` with ``--problem`` and ``--policy PROBLEM=SPEC`` set as :data:`ENV_PROBLEMS` and
    :data:`ENV_POLICIES`, after checking the whole request (options or inherited variables)."""
    env = dict(environ)
    if problems:
        env[ENV_PROBLEMS] = ";".join(problems)
    specs = parse_problems(env.get(ENV_PROBLEMS))
    if policies:
        chosen: dict[str, list[str]] = {}
        for value in policies:
            problem, spec = policy_option(value, specs)
            chosen.setdefault(problem, []).append(spec)
        env[ENV_POLICIES] = json.dumps(chosen)
    check_request(specs, parse_policies(env.get(ENV_POLICIES), specs))
    return env


# -- the reader ----------------------------------------------------------------------------------
def _checked(t: Timing) -> dict[str, Any]:
    missing = [k for k in REQUIRED if k not in t.info]
    if missing:
        raise BenchReportError(f"{t.name} (kind {KIND}) lacks {', '.join(missing)}")
    if t.info["role"] not in ROLES:
        raise BenchReportError(f"{t.name}: role {t.info['role']!r} is not one of {', '.join(ROLES)}")
    return t.info


def _entry(info: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "n_x": int(info["n_x"]),
        "n_u": int(info["n_u"]),
        "N": int(info["N"]),
        "rows": [],
        "unavailable": [],
    }


def _ratio(reference: Timing | None, t: Timing) -> float | None:
    return None if reference is None else reference.median / t.median


def _row(t: Timing, fastest: Timing | None, rti: Timing | None) -> dict[str, Any]:
    i = t.info
    certified = i.get("certified_rate")
    row = {
        "label": str(i["label"]),
        "kind": str(i["role"]),
        "backend": str(i["backend"]),
        "median_s": t.median,
        "p99_s": t.p99,
        "certified": None if certified is None else float(certified),
        "ratio_vs_fastest_exact": _ratio(fastest, t),
        "ratio_vs_rti": _ratio(rti, t),
    }
    extra = ("policy", "reached_rate", "qp_success_rate", "max_du_from_optimum")
    return {**row, **{k: i[k] for k in extra if k in i}, "rounds": t.rounds}


def problem_latency(json_path: str | Path) -> dict[str, dict[str, Any]]:
    """``{problem spec: {"n_x", "n_u", "N", "rows", "fastest_exact", "rti", "unavailable"}}`` from one
    pytest-benchmark JSON: rows fastest first, ``fastest_exact`` and ``rti`` the reference labels
    (None when the run has none), ``unavailable`` ``[{"label", "kind", "reason"}]``."""
    meta, timings = load_run(Path(json_path))
    out: dict[str, dict[str, Any]] = {}
    by_problem: dict[str, list[Timing]] = {}
    for t in timings:
        if t.kind == KIND:
            info = _checked(t)
            out.setdefault(str(info["problem"]), _entry(info))
            by_problem.setdefault(str(info["problem"]), []).append(t)
    for record in meta["unavailable"]:
        if not isinstance(record, dict) or any(k not in record for k in (*REQUIRED, "reason")):
            keys = ", ".join((*REQUIRED, "reason"))
            raise BenchReportError(f"{json_path}: an 'unavailable' entry lacks one of {keys}")
        entry = out.setdefault(str(record["problem"]), _entry(record))
        entry["unavailable"].append(
            {"label": str(record["label"]), "kind": str(record["role"]), "reason": str(record["reason"])}
        )
    for problem, entry in out.items():
        rows = sorted(by_problem.get(problem, []), key=lambda t: t.median)
        exact = [t for t in rows if t.info["role"] == "solver" and t.info.get("certified_rate") == 1]
        rti = next((t for t in rows if t.info["role"] == "rti"), None)
        fastest = exact[0] if exact else None
        entry["rows"] = [_row(t, fastest, rti) for t in rows]
        entry["fastest_exact"] = None if fastest is None else str(fastest.info["label"])
        entry["rti"] = None if rti is None else str(rti.info["label"])
    return out
