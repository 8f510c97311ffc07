"""The suite's leaderboard, written from a run's files alone (``run.json``, training logs, verify
reports, latency benchmarks): one table per problem, one claims table, figures, a JSON twin.

Nothing here runs a solver or a policy: every number is read from a file the run wrote, and a
stage that failed or did not run is a row that says so, not a missing row. The files are data:
``run.json`` is type-checked and names registered problems only, a verify report counts as
passed only when it is complete and says so in full (a check reported, not gated, is shown apart:
neither a pass nor a failure), and figures are written as verify writes its own (never through a
link).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from harness.checks.closed_loop import MAX_COST_RATIO
from harness.checks.policy_error import ERROR_FROM, MAX_ERROR
from harness.errors import HarnessError
from harness.experiments import claims, markers, records
from harness.experiments.layout import SuiteLayout
from harness.experiments.pipeline import RunError, read_record
from harness.experiments.suite import (
    CHECKS,
    KIND,
    POLICIES,
    PROFILES,
    SAFE_ROWS,
    base_family,
    methods,
    record_problems,
)
from harness.io import InputError, make_folder, read_json, strict_json, write_text_atomic
from harness.problems import Problem
from harness.report import SCHEMA, format_table, pyplot, reported_checks, save_figure, verify_status


def _stage_state(record: dict[str, Any], name: str, failed: dict[str, str]) -> str | None:
    """None when the stage finished, else what happened to it (for the row's status)."""
    rec = record.get("stages", {}).get(name)
    if name in failed:
        return failed[name]
    if rec is None:
        return "not run"
    if not rec.get("finished"):
        code = rec.get("returncode")
        return "did not finish" if code is None else f"failed (exit {code})"
    return None


def policy_row(out: Path, spec: str, policy: str, record: dict[str, Any], failed: dict[str, str]) -> dict:
    """One learned policy on one problem: its verify numbers, training time and status."""
    at = SuiteLayout(out)
    base = base_family(policy)
    row: dict[str, Any] = {"method": policy, "kind": KIND.get(base, base)}
    if policy != base:
        row["safety_layer"] = True
    row.update(records.training_summary(at.training_log(spec, base)))
    state = _stage_state(record, at.train_stage(spec, base), failed) or _stage_state(
        record, at.verify_stage(spec, policy), failed
    )
    path = at.verify_report(spec, policy)
    if state is not None:
        row["status"] = state
        return row
    if not path.exists():
        row["status"] = "no verify report"
        return row
    try:
        verify = read_json(path)
    except InputError as err:
        row["status"] = f"damaged verify report ({err})"
        return row
    status = verify_status(verify, CHECKS.split(","))
    if not status.startswith("damaged") and (why := records.verify_problem(verify)):
        status = f"damaged verify report ({why})"
    if not status.startswith("damaged"):
        try:
            row.update(verify_numbers(verify, verify["checks"]))
        except (KeyError, TypeError, AttributeError, ValueError) as err:
            status = f"damaged verify report ({type(err).__name__}: {err})"
    if not status.startswith("damaged") and (reported := reported_checks(verify["checks"])):
        row["reported"] = reported
    row["status"] = status
    return row


def outcome(row: dict[str, Any]) -> str:
    """A policy row's verify status as the summary counts it: ``passed`` (every gated check passed,
    whatever was reported beside), ``reported`` (nothing failed, but no check was gated: neither a
    pass nor a failure) or ``failing`` (anything else: a failure, a damaged or missing report...)."""
    status = row.get("status") or ""
    if status == "passed" or status.startswith("passed; "):
        return "passed"
    return "reported" if status.startswith("reported, not gated") else "failing"


def verify_numbers(verify: dict[str, Any], checks: dict[str, Any]) -> dict[str, Any]:
    """The leaderboard's columns from one verify report (its status is :func:`verify_status`'s)."""
    row: dict[str, Any] = {"limits": list(claims.limits(verify))}
    n_from = row["limits"][1]
    per_n = {h["N"]: h["e"] for h in checks.get("policy_error", {}).get("horizons", [])}
    row["e_N"] = {str(n): e for n, e in sorted(per_n.items())}
    row["max_e_gated"] = max((e for n, e in per_n.items() if n >= n_from), default=math.nan)
    row["max_e_all"] = max(per_n.values(), default=math.nan)
    gaps = [h["cost_gap_mean"] for h in checks.get("bellman", {}).get("horizons", [])]
    row["bellman_gap_worst_N"] = max(gaps, default=math.nan)
    cycles = checks.get("closed_loop", {}).get("cycles", [])
    row["L_ratio_by_c"] = {str(c["c"]): c["ratio"] for c in cycles}
    row["L_policy_by_c"] = {str(c["c"]): c["L_policy_mean"] for c in cycles}
    if cycles:
        last = max(cycles, key=lambda c: c["c"])
        ci = last.get("ratio_ci") or {}
        row["c_max"], row["L_ratio"] = last["c"], last["ratio"]
        row["L_ratio_ci"] = [ci.get("low"), ci.get("high")]
    cons = checks.get("constraints", {})
    if cons.get("skipped"):
        row["constraints"] = "none declared"
    elif cons.get("closed_loop"):
        closed, opened = cons["closed_loop"]["policy"], cons["open_loop"]["policy"]
        step = "step_share" if verify.get("schema") == SCHEMA else "share"  # an older report: steps only
        row["violation_share"], row["open_loop_violation_share"] = closed[step], opened[step]
        if step == "step_share":
            row["violation_state_share"] = closed["trajectory_share"]
            row["violation_state_ub95"] = closed["trajectory_ucb95"]
    return row


def latency_rows(out: Path, spec: str, policies: list[str]) -> dict[str, Any]:
    """The timing stage's medians: per learned policy its fastest backend, and every solver."""
    data = read_latency(SuiteLayout(out).latency(spec))
    return data.get(spec) or data.get("*", {})


def read_latency(path: Path) -> dict[str, Any]:
    """:func:`harness.timing.latency.problem_latency` of a timing stage's JSON ({} when there is none); a
    file that is not a latency benchmark gives one entry per problem saying so, not a traceback."""
    from harness.timing.latency import problem_latency

    if not path.exists():
        return {}
    try:
        return problem_latency(path)
    except (HarnessError, KeyError, TypeError, ValueError) as err:
        return {"*": {"unavailable": [{"label": "every row", "reason": str(err).partition("\n")[0]}]}}


def problem_table(
    out: Path,
    spec: str,
    policies: list[str],
    record: dict[str, Any],
    failed: dict[str, str],
    problem: Problem,
) -> dict[str, Any]:
    """Everything the leaderboard shows for one problem, ``spec`` (also its JSON)."""
    at = SuiteLayout(out)
    planned = {*record.get("planned", []), *record.get("stages", {})}
    # a safety row is shown where the run planned it (a run made before them has none), run or not
    shown = [m for m in methods(problem, policies) if m in policies or at.verify_stage(spec, m) in planned]
    rows = [policy_row(out, spec, p, record, failed) for p in shown]
    latency = latency_rows(out, spec, policies)
    timed = latency.get("rows", [])
    exact = [r for r in timed if r.get("kind") != "policy"]
    ipopt = next((r["median_s"] for r in exact if r["label"].startswith("ipopt")), None)
    for row in rows:
        mine = [
            r
            for r in timed
            if r.get("kind") == "policy" and checkpoint_name(r.get("policy", "")) == row["method"]
        ]
        if mine:
            fastest = min(mine, key=lambda r: r["median_s"])
            row["latency_s"], row["latency_backend"] = fastest["median_s"], fastest["backend"]
            row["x_fastest_exact"] = fastest.get("ratio_vs_fastest_exact")
            row["x_rti"] = fastest.get("ratio_vs_rti")
            row["x_ipopt"] = ipopt / fastest["median_s"] if ipopt else None
    solvers = [
        {
            "method": r["label"],
            "kind": r["kind"],
            "latency_s": r["median_s"],
            "certified": r.get("certified"),
            "status": "real-time iteration (one SQP step, not solved to optimality)"
            if r["kind"] == "rti"
            else ("fastest certified exact" if r["label"] == latency.get("fastest_exact") else "exact"),
        }
        for r in exact
    ]
    return {
        "problem": spec,
        "n_x": latency.get("n_x") or problem.n_x,
        "policies": rows,
        "solvers": solvers,
        "unavailable": latency.get("unavailable", []),
        "fastest_exact": latency.get("fastest_exact"),
    }


def checkpoint_name(spec: str) -> str:
    """``rmpc:OUT/P/train/rmpc-balanced.pt`` -> ``rmpc-balanced``: which suite row a timed spec is
    (``filter:rmpc:...`` or ``safe:rmpc:...`` -> the safety row of that family)."""
    from harness.policies.safety import LAYERS

    if spec.partition(":")[0] in LAYERS:
        base = checkpoint_name(spec.partition(":")[2])
        return next((row for row, family in SAFE_ROWS.items() if family == base), f"{base}-safe")
    return Path(spec.partition(":")[2]).stem


def _pct(v: Any) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2%}"


def _num(v: Any, fmt: str = ".3g") -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def table_lines(t: dict[str, Any]) -> list[str]:
    """One problem's table in Markdown, failing policies first."""
    rows = []
    order = sorted(t["policies"], key=lambda r: outcome(r) == "passed")
    for r in order:
        ci = r.get("L_ratio_ci") or [None, None]
        rows.append(
            {
                "method": r["method"],
                "status": r.get("status"),
                "max e_N (N>=5)": _pct(r.get("max_e_gated")),
                "max e_N (all N)": _pct(r.get("max_e_all")),
                "Bellman gap V/V*-1 (worst N)": _pct(r.get("bellman_gap_worst_N")),
                "L ratio at c_max [95% CI]": f"{_num(r.get('L_ratio'), '.4f')} [{_num(ci[0], '.4f')}, "
                f"{_num(ci[1], '.4f')}] (c={r.get('c_max', '—')})",
                "violations: closed-loop states (95% ub); steps closed, open": (
                    f"{_pct(r.get('violation_state_share'))} ({_pct(r.get('violation_state_ub95'))}); "
                    f"{_pct(r.get('violation_share'))}, {_pct(r.get('open_loop_violation_share'))}"
                )
                if "violation_share" in r
                else r.get("constraints", "—"),
                "train s (it)": r.get("train_note")
                or f"{_num(r.get('train_s'), '.0f')} ({r.get('iterations', '—')})"
                + (f" {r['train_status']}" if r.get("train_status") else ""),
                "latency us": f"{_num(1e6 * r['latency_s'] if 'latency_s' in r else None, '.1f')}"
                + (f" ({r['latency_backend']})" if "latency_backend" in r else ""),
                "x fastest exact": _num(r.get("x_fastest_exact"), ".1f"),
                "x RTI": _num(r.get("x_rti"), ".1f"),
            }
        )
    for s in t["solvers"]:
        rows.append(
            {
                "method": s["method"],
                "status": s["status"],
                "latency us": _num(1e6 * s["latency_s"], ".1f"),
                "certified": _pct(s.get("certified")),
            }
        )
    lines = [f"### `{t['problem']}` (n_x = {t.get('n_x', '?')})", "", format_table(rows, markdown=True)]
    if t["unavailable"]:
        lines += [
            "",
            "Not timed: " + "; ".join(f"{u.get('label')}: {u.get('reason')}" for u in t["unavailable"]),
        ]
    return lines


def row_claims(r: dict[str, Any]) -> dict[str, claims.Claim]:
    """The paper's claims (:mod:`harness.experiments.claims`, judged as ``reproduce`` judges them, by
    the verify run's own gates) on one policy row, by its column heading."""
    max_error, n_from, max_ratio = r.get("limits") or claims.limits({})
    per_n = {int(n): e for n, e in (r.get("e_N") or {}).items()}
    ratios = {int(c): None if v is None else v - 1 for c, v in (r.get("L_ratio_by_c") or {}).items()}
    backend = r.get("latency_backend", "")
    return {
        f"e_N < {max_error:.0%} (N >= {n_from})": claims.policy_error(per_n, max_error, n_from, "verified"),
        f"L within {max_ratio:.0%} of MPC at every c": claims.as_well_as_mpc(ratios, max_ratio),
        f"> {claims.SPEED_CLAIM:g}x ipopt": claims.speed({backend: r.get("x_ipopt")}, "N_max"),
        "faster than RTI": claims.faster_than_rti(r.get("x_rti"), backend),
        "more cycles, lower L": claims.more_cycles_lower_cost(
            {int(c): v for c, v in (r.get("L_policy_by_c") or {}).items()}
        ),
    }


def claim_rows(tables: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per problem and RMPC objective, the paper's claims on this run's numbers (:func:`row_claims`):
    e_N under the gate for N >= its first gated N, L within the two-sided band at every c, over 5x
    faster than ipopt, faster than one RTI step (with the backend timed: native where its kernel
    passed its check, else torch), and more cycles lowering L."""
    return [
        {"problem": t["problem"], "policy": r["method"]} | {h: c.cell() for h, c in row_claims(r).items()}
        for t in tables
        for r in t["policies"]
        if r["kind"] == "rmpc" and not r.get("safety_layer")  # the paper's claims are the network's
    ]


# -- figures -------------------------------------------------------------------------------
def _grid(n: int) -> tuple[Any, list[Any]]:
    plt = pyplot()
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _save(fig: Any, legend_ax: Any, path: Path) -> str:
    """Legend, layout, the PNG at ``path`` (:func:`~harness.report.save_figure`: one atomic write);
    its name (what the Markdown links)."""
    legend_ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, 100)


def plot_errors(tables: list[dict[str, Any]], path: Path) -> str | None:
    """e_N against N per problem, one line per learned policy, the gate dashed."""
    shown = [t for t in tables if any(r.get("e_N") for r in t["policies"])]
    if not shown:
        return None
    fig, axes = _grid(len(shown))
    for ax, t in zip(axes, shown, strict=True):
        for r in t["policies"]:
            if r.get("e_N"):
                ns = [int(n) for n in r["e_N"]]
                ax.plot(ns, [max(v, 1e-5) for v in r["e_N"].values()], marker="o", ms=2, label=r["method"])
        ax.axhline(MAX_ERROR.default, color="k", ls="--", lw=1)
        ax.set(yscale="log", xlabel="horizon N", ylabel="e_N", title=t["problem"])
        ax.grid(alpha=0.3)
    return _save(fig, axes[0], path)


def plot_ratios(tables: list[dict[str, Any]], path: Path) -> str | None:
    """Closed-loop L_policy / L_mpc against c per problem, the two-sided band shaded."""
    shown = [t for t in tables if any(r.get("L_ratio_by_c") for r in t["policies"])]
    if not shown:
        return None
    fig, axes = _grid(len(shown))
    m = MAX_COST_RATIO.default
    for ax, t in zip(axes, shown, strict=True):
        for r in t["policies"]:
            if r.get("L_ratio_by_c"):
                cs = [int(c) for c in r["L_ratio_by_c"]]
                ax.plot(cs, list(r["L_ratio_by_c"].values()), marker="o", ms=3, label=r["method"])
        ax.axhspan(1 - m, 1 + m, color="g", alpha=0.12, lw=0)
        ax.set(
            yscale="log", xlabel="cycles c (MPC horizon N = c)", ylabel="L_policy / L_mpc", title=t["problem"]
        )
        ax.grid(alpha=0.3)
    return _save(fig, axes[0], path)


def plot_scaling(scaling: dict[str, Any], path: Path) -> str | None:
    """Batch-1 latency against n_x over the chain sizes: one line per method."""
    if not scaling:
        return None
    lines: dict[str, list[tuple[int, float]]] = {}
    for info in scaling.values():
        for r in info.get("rows", []):
            label = (
                r["label"]
                if r.get("kind") != "policy"
                else f"{checkpoint_name(r['policy'])} ({r['backend']})"
            )
            lines.setdefault(label, []).append((info["n_x"], r["median_s"]))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for label, pts in sorted(lines.items()):
        pts.sort()
        ax.plot([p[0] for p in pts], [1e6 * p[1] for p in pts], marker="o", ms=3, label=label)
    ax.set(xscale="log", yscale="log", xlabel="state dimension n_x (chain of masses)", ylabel="latency [us]")
    ax.set_title("Batch-1 latency at c = N = N_max against the state dimension")
    ax.grid(alpha=0.3, which="both")
    return _save(fig, ax, path)


# -- the files -----------------------------------------------------------------------------
def read_board(out: Path) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    """``run.json``, the per-problem tables and the chain-scaling latencies of a run directory."""
    at = SuiteLayout(out)
    record = read_record(at.record)
    if not record:
        raise RunError(f"{at.record} not found: the leaderboard needs a suite run's directory")
    if record.get("profile") not in PROFILES or not record.get("problems"):
        raise RunError(
            f"{at.record} is not a suite run (profile {record.get('profile')!r}, problems "
            f"{record.get('problems')!r}): the leaderboard needs one"
        )
    problems = record_problems(record, at.record)
    failed = record.get("failed", {})
    policies = [p for p in record.get("policies", POLICIES) if p in POLICIES]
    tables = [problem_table(out, spec, policies, record, failed, pb) for spec, pb in problems.items()]
    scaling = read_latency(at.scaling_latency)
    return record, tables, scaling


#: the leaderboard's block the README repeats, and the README's section of it
SUITE = "suite"


def stage_rows(record: dict[str, Any]) -> list[dict[str, Any]]:
    failed = record.get("failed", {})
    return [
        {
            "stage": name,
            "budget": rec.get("budget", ""),
            "seconds": rec.get("seconds"),
            "exit": rec.get("returncode"),
            "result": failed.get(name, "finished" if rec.get("finished") else "did not finish"),
        }
        for name, rec in record.get("stages", {}).items()
    ] + [{"stage": n, "result": why} for n, why in failed.items() if n not in record.get("stages", {})]


def write_leaderboard(out: Path) -> Path:
    """``out/leaderboard.md``, ``leaderboard.json`` and ``figures/`` from the run's files alone."""
    record, tables, scaling = read_board(out)
    at = SuiteLayout(out)
    figures = make_folder(out, at.figures, "figures folder")
    made = [
        ("e_N against N", plot_errors(tables, figures / "errors.png")),
        ("Closed-loop L ratio against c", plot_ratios(tables, figures / "cost_ratio.png")),
        ("Latency against n_x (chain of masses)", plot_scaling(scaling, figures / "chain_latency.png")),
    ]
    rows = claim_rows(tables)
    failing = [
        f"`{t['problem']}` {r['method']}: {r['status']}"
        for t in tables
        for r in t["policies"]
        if outcome(r) == "failing"
    ]
    reported = [
        f"`{t['problem']}` {r['method']}: {', '.join(r['reported'])}"
        for t in tables
        for r in t["policies"]
        if r.get("reported")
    ]
    lines = [
        f"# Suite leaderboard ({record.get('profile', '?')} profile)",
        "",
        *markers.wrap(SUITE, summary_lines(tables, rows, failing, reported)),
        "",
        "## Per problem",
        "",
        "Learned policies against exact MPC (ipopt) on each problem's held-out dataset and in closed "
        "loop; latency at batch 1, c = N = N_max; `x fastest exact` and `x RTI` are how many times "
        "faster than the fastest certified exact solver and acados SQP-RTI in the same benchmark run. "
        "`certified`: the share of the timed points whose solution passes the KKT certificate "
        "(solvers/certificate.py); only a solver certified on every point can be the fastest exact one. "
        "RTI is one SQP iteration per step, not a solve. The violation column is the policy's: the share "
        "of closed-loop initial states whose trajectory (at some c) crosses a path constraint, with its "
        "one-sided 95% Clopper-Pearson upper bound (the initial states are the i.i.d. trials; the steps "
        "of one trajectory are not independent), then the shares of closed-loop and open-loop rollout "
        "steps that cross one (descriptive, no bound). A report made before the bound was per initial "
        "state shows — for it.",
        "",
    ]
    for t in tables:
        lines += [*table_lines(t), ""]
    lines += ["## Stages and their budgets", "", format_table(stage_rows(record), markdown=True), ""]
    lines += [
        records.made_with(record),
        "",
        "## Figures",
        "",
    ]
    lines += [f"### {title}\n\n![{title}](figures/{name})\n" for title, name in made if name]
    board = at.leaderboard
    write_text_atomic(board, "\n".join(lines))
    write_text_atomic(
        at.leaderboard_json,
        strict_json(
            {"profile": record.get("profile"), "problems": tables, "claims": rows, "scaling": scaling},
            indent=1,
        ),
    )
    return board


def method_summary(tables: list[dict[str, Any]]) -> list[str]:
    """One sentence per learned policy: on which problems it met each gate, and its speed range."""
    max_error, max_ratio = MAX_ERROR.default, MAX_COST_RATIO.default
    lines = []
    methods = list(dict.fromkeys(r["method"] for t in tables for r in t["policies"]))
    for m in methods:
        rows = [(t["problem"], r) for t in tables for r in t["policies"] if r["method"] == m]
        judged = [(p, list(row_claims(r).values())) for p, r in rows]
        err = [p for p, cs in judged if cs[0].held]
        band = [p for p, cs in judged if cs[1].held]
        every = [p for p, r in rows if outcome(r) == "passed"]
        fast = [r["x_fastest_exact"] for _, r in rows if r.get("x_fastest_exact")]
        speed = (
            f"batch-1 latency {min(fast):.1f}x to {max(fast):.1f}x faster than the fastest certified exact "
            "solver (below 1x: slower)"
            if fast
            else "not timed"
        )
        lines.append(
            f"- **{m}** ({len(rows)} problems): e_N < {max_error:.0%} (N >= {ERROR_FROM.default}) on "
            f"{_listed(err)}; closed-loop L within {max_ratio:.0%} of exact MPC at every c on "
            f"{_listed(band)}; "
            f"every verify gate on {_listed(every)}; {speed}."
        )
    return lines


def _listed(problems: list[str]) -> str:
    return f"{len(problems)} ({', '.join(problems)})" if problems else "none"


def summary_lines(
    tables: list[dict[str, Any]], rows: list[dict[str, Any]], failing: list[str], reported: list[str]
) -> list[str]:
    """What the README repeats: per policy where it met the gates, what failed, what was reported but
    not gated (neither a pass nor a failure), the claims table."""
    return [
        "## Summary",
        "",
        *(method_summary(tables) or ["No policy was verified in this run."]),
        "",
        *(["Failing: " + "; ".join(failing) + ".", ""] if failing else []),
        *([f"Reported, not gated (not a pass, not a failure): {'; '.join(reported)}.", ""] * bool(reported)),
        "## The paper's claims per problem",
        "",
        format_table(rows, markdown=True) if rows else "No RMPC policy was verified in this run.",
    ]


def check_readme(readme: Path) -> str:
    """The README's text; :class:`~harness.experiments.markers.MarkerError` without the suite markers."""
    return markers.read_marked(readme, SUITE)


def readme_summary(board: Path, readme: Path) -> None:
    """Put the leaderboard's summary (its suite block) into the README's, links made relative."""
    base = markers.relative_folder(board, readme)
    part = markers.block(markers.read_marked(board, SUITE), SUITE, str(board))
    intro = (
        f"Generated from [{base}/leaderboard.md]({base}/leaderboard.md) by "
        f"`harness suite report --out {base} --readme README.md`."
    )
    lines = markers.for_readme(part.splitlines(), board, readme)
    markers.splice(readme, SUITE, "\n".join([intro, "", *lines]))
