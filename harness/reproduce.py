"""``harness reproduce``: the paper's experiment end to end, and the claims table.

The stages are ordinary ``harness`` commands (see :mod:`harness.pipeline`): build the
dataset, train RMPC with the paper's objective and the balanced one, verify a policy,
benchmark, then this module reads their outputs and writes one ``report.md`` that
opens with the paper's claims, the numbers this run measured, and held / not held, then every
check of the verify stage with its verdict, failures first. ``harness reproduce --report-only``
rewrites the report (and the README's results section) from a finished run's files alone.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.checks.closed_loop import MAX_COST_RATIO, within_gate
from harness.checks.policy_error import ERROR_FROM, MAX_ERROR
from harness.io import InputError, make_folder, read_json, read_jsonl, strict_json, write_text_atomic
from harness.pipeline import RunError, Stage, read_record
from harness.problems import get_problem
from harness.report import check_verdicts, format_table, pyplot, save_figure, verify_status
from harness.sampling import SAMPLERS
from harness.stats import bootstrap_ci
from policies.loaders import PRETRAINED as SHIPPED_POLICIES

PRETRAINED = SHIPPED_POLICIES / "vehicle-rmpc.pt"


@dataclass(frozen=True)
class Profile:
    name: str
    samples: int
    solvers: tuple[str, ...]
    runs: int
    iterations: int
    time_limit: str | None  # per training run
    arch: str
    eval_every: int
    initial_states: int
    steps: int
    bench: tuple[str, ...]
    #: verify the shipped pretrained policy (quick: training is too short to be judged)
    verify_pretrained: bool
    expected: str


PROFILES = {
    "quick": Profile(
        name="quick",
        samples=150,
        solvers=("ipopt",),
        runs=2,
        iterations=10_000,
        time_limit="35s",
        arch="small",
        eval_every=50,
        initial_states=8,
        steps=200,
        bench=("--quick",),
        verify_pretrained=True,
        expected="about 8 minutes on 2 cores",
    ),
    "tiny": Profile(
        name="tiny",
        samples=6,
        solvers=("ipopt",),
        runs=2,
        iterations=20,
        time_limit=None,
        arch="small",
        eval_every=5,
        initial_states=2,
        steps=20,
        bench=("--quick", "-k", "c15 or N15"),
        verify_pretrained=True,
        expected="about a minute (the test suite's smoke run: every stage at toy sizes)",
    ),
    "paper": Profile(
        name="paper",
        samples=1000,
        solvers=("ipopt", "bonmin"),
        runs=10,
        iterations=10_000,
        time_limit=None,
        arch="paper",
        eval_every=250,
        initial_states=50,
        steps=200,
        bench=(),
        verify_pretrained=False,
        expected="about 3 minutes of solves, 2 x 10 training runs of 1e4 iterations of the paper's network "
        "(about 1.5-3 it/s each, two at a time on 2 cores: 10-20 hours), 15-30 minutes of closed loops "
        "and 10 minutes of benchmarks",
    ),
}


def stages(p: Profile, out: Path, workers: int | None) -> list[Stage]:
    """The commands of a profile, in order."""
    data = out / "dataset"
    wk = ["--workers", str(workers)] if workers else []
    build = ["build-dataset", "--problem", "vehicle", "--samples", str(p.samples), "--horizons", "1-15"]
    for s in p.solvers:
        build += ["--solver", s]
    build += ["--seed", "1000", "--out", str(data), *wk]
    declared = get_problem("vehicle").sampler_file  # None: the sampler is code (in every stage's key)
    sampler = [SAMPLERS / declared] if declared else []
    result = [Stage("dataset", build, [data / "dataset.json"], (0, 1), inputs=sampler, owned=[data])]
    for objective in ("paper", "balanced"):
        ckpt = out / "train" / f"rmpc-{objective}.pt"
        # one thread per run and the runs side by side: both cores, without thread contention
        args = ["train", "--objective", objective, "--arch", p.arch, "--runs", str(p.runs)]
        args += ["--threads", "1", "--workers", str(min(p.runs, os.cpu_count() or 1))]
        args += [
            "--iterations",
            str(p.iterations),
            "--eval-dataset",
            str(data),
            "--eval-every",
            str(p.eval_every),
        ]
        args += ["--seed", "0", "--out", str(ckpt), "--log", str(ckpt.with_suffix(".jsonl"))]
        if objective == "balanced":
            args += ["--lr", "1e-3"]
        if p.time_limit:
            args += ["--time-limit", p.time_limit]
        owned = [ckpt.with_suffix(".jsonl"), *(_run_path(ckpt, p.runs, r) for r in range(p.runs))]
        result.append(
            Stage(f"train-{objective}", args, [ckpt.with_suffix(".jsonl")], inputs=[data], owned=owned)
        )
    policy = (
        _short(PRETRAINED) if p.verify_pretrained else _run_path(out / "train" / "rmpc-paper.pt", p.runs, 0)
    )
    verify = ["verify", "--policy", f"rmpc:{policy}", "--dataset", str(data), "--checks", "all,anytime"]
    verify += ["--initial-states", str(p.initial_states), "--steps", str(p.steps), "--budget-ms", "0.3"]
    verify += ["--plant", "vehicle:mass=1650,mu=0.8", "--plant", "rk4:substeps=10"]
    verify += ["--budget-profile", "constant", "--budget-profile", "random:low=0.05,high=0.5,seed=0"]
    verify += ["--out", str(out / "verify"), *wk]
    result.append(
        Stage(
            "verify",
            verify,
            [out / "verify" / "report.json"],
            (0, 1),
            inputs=[policy, data],
            owned=[out / "verify"],
        )
    )
    bench = ["bench", "--report", "--name", "reproduce", "--out", str(out / "bench"), *p.bench]
    result.append(Stage("bench", bench, [out / "bench" / "timing.md"], owned=[out / "bench"]))
    return result


def _short(path: Path) -> Path:
    """Relative to the working directory when below it: commands in run.json read better."""
    try:
        return path.relative_to(Path.cwd())
    except ValueError:
        return path


def _run_path(base: Path, runs: int, r: int) -> Path:
    """Checkpoint of run ``r`` as `harness train --runs` names it."""
    return base if runs == 1 else base.with_name(f"{base.stem}-run{r}{base.suffix}")


# -- reading the stages' outputs -----------------------------------------------------------
def read_training_log(path: Path) -> list[dict[str, Any]]:
    """A training log's records ([] when there is none); :class:`RunError` naming a damaged line."""
    if not path.exists():
        return []
    try:
        records = list(read_jsonl(path))
    except InputError as err:
        raise RunError(str(err)) from None
    bad = next(((n, why) for n, _, why in records if why), None)
    if bad:
        raise RunError(f"{path}:{bad[0]}: {bad[1]}; the training log is damaged")
    return [rec for _, rec, _ in records]


def training_curves(records: list[dict[str, Any]]) -> dict[str, Any]:
    """e_N over iterations per run -> per N: iterations, mean and 95% band over runs.

    The band is :func:`harness.stats.bootstrap_ci`'s (Cox's lognormal interval for a few runs): e_N is
    positive and skewed, and a Student-t band over a few runs went below zero. A run without an e_N
    (a diverged run's null) leaves that iteration without a mean and a band, never a mean of the rest.
    """
    by_run: dict[int, list[dict[str, Any]]] = {}
    for rec in records:
        if "e_N" in rec:
            by_run.setdefault(int(rec.get("run", 0)), []).append(rec)
    if not by_run:
        return {}
    length = min(len(v) for v in by_run.values())
    runs = [v[:length] for v in by_run.values()]
    iterations = [rec["iteration"] for rec in runs[0]]
    wall = [float(np.mean([run[k]["wall_s"] for run in runs])) for k in range(length)]
    horizons = sorted(int(n) for n in runs[0][0]["e_N"])
    curves = {}
    for n in horizons:
        # a null e_N (a diverged run's log) is NaN here, not an object array
        at = [np.array([run[k]["e_N"][str(n)] for run in runs], dtype=float) for k in range(length)]
        bands = [bootstrap_ci(e) if np.all(np.isfinite(e)) else None for e in at]
        curves[n] = {
            "mean": [float(np.mean(e)) for e in at],
            "lo": [math.nan if b is None or b["low"] is None else b["low"] for b in bands],
            "hi": [math.nan if b is None or b["high"] is None else b["high"] for b in bands],
        }
    return {"iterations": iterations, "wall_s": wall, "runs": len(runs), "curves": curves}


def plot_training(curves: dict[str, Any], path: Path, title: str) -> str | None:
    """e_N against iterations, one line per N (a subset), the 95% band over runs shaded.

    Log axis; a band's lower edge below 1e-4 (Cox's interval over two or three runs can reach
    orders of magnitude below the curves) is drawn at 1e-4, so the curves keep the axis.
    """
    if not curves:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for n, c in curves["curves"].items():
        if n not in (1, 3, 5, 7, 9, 11, 13, 15):
            continue
        (line,) = ax.plot(curves["iterations"], c["mean"], lw=1.3, label=f"N={n}")
        lo = np.maximum(np.asarray(c["lo"], dtype=float), 1e-4)
        ax.fill_between(curves["iterations"], lo, c["hi"], color=line.get_color(), alpha=0.15, lw=0)
    ax.axhline(MAX_ERROR.default, color="k", ls="--", lw=1, label=f"{MAX_ERROR.default:.0%}")
    ax.set_yscale("log")
    ax.set(xlabel="iteration", ylabel="policy error e_N", title=f"{title}, {curves['runs']} runs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, path, 110)


def plot_objectives(paper: dict[str, Any], balanced: dict[str, Any], path: Path) -> str | None:
    """Worst e_N over the gated N and e_3 against wall time: the paper objective vs the balanced one."""
    if not paper or not balanced:
        return None
    series = []
    for name, cur in (("paper", paper), ("balanced", balanced)):
        worst = np.max([cur["curves"][n]["mean"] for n in cur["curves"] if n >= ERROR_FROM.default], axis=0)
        series.append({"label": f"{name}: max e_N, N>={ERROR_FROM.default}", "x": cur["wall_s"], "y": worst})
        if 3 in cur["curves"]:
            series.append({"label": f"{name}: e_3", "x": cur["wall_s"], "y": cur["curves"][3]["mean"]})
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for s in series:
        ax.plot(s["x"], s["y"], marker="o", ms=2, label=s["label"])
    ax.axhline(MAX_ERROR.default, color="k", ls="--", lw=1, label=f"{MAX_ERROR.default:.0%}")
    ax.set_yscale("log")
    ax.set(xlabel="training wall time [s]", ylabel="policy error", title="Paper objective vs balanced")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, 110)


# -- the claims ----------------------------------------------------------------------------
def _verdict(ok: bool | None) -> str:
    return "not measured" if ok is None else ("held" if ok else "not held")


def _limits(verify: dict[str, Any]) -> tuple[float, int, float]:
    """The verify run's own e_N gate, its first gated N and the L-ratio gate (the checks' defaults
    when the report has none): the claims are judged by the thresholds the checks declare."""
    given = verify.get("thresholds", {})
    return tuple(given.get(t.name, t.default) for t in (MAX_ERROR, ERROR_FROM, MAX_COST_RATIO))


def claims(
    paper_curves: dict[str, Any],
    verify: dict[str, Any],
    timing: dict[str, float] | None,
    bench: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """One row per claim of the paper: what it says, what this run measured, held or not.

    ``timing`` is each RMPC backend's speed-up on ipopt at N = c = 15; ``bench`` the rest of the
    bench run (:func:`bench_numbers`): the fastest exact solver and the RTI claim, whose row is
    there whenever ``bench`` is (not measured without the closed-loop benchmark).
    """
    rows = []
    max_error, n_from, max_ratio = _limits(verify)
    if paper_curves:
        last = {n: c["mean"][-1] for n, c in paper_curves["curves"].items()}
        worst_n = max((n for n in last if n >= n_from), key=lambda n: last[n])
        its = paper_curves["iterations"][-1]
        reached = its >= 10_000
        rows.append(
            {
                "claim": f"e_N < {max_error:.0%} for all N >= {n_from} after 1e4 iterations "
                "(paper objective)",
                "measured": f"max e_N (N>={n_from}) = {last[worst_n]:.2%} at N={worst_n} after {its} "
                f"iterations (mean of {paper_curves['runs']} runs)",
                "verdict": _verdict(last[worst_n] < max_error)
                if reached
                else f"not reached ({its} < 1e4 iterations)",
            }
        )
    pe = verify.get("checks", {}).get("policy_error")
    if pe:
        per_n = {h["N"]: h["e"] for h in pe["horizons"]}
        worst_n = max((n for n in per_n if n >= n_from), key=lambda n: per_n[n])
        rows.append(
            {
                "claim": f"e_N < {max_error:.0%} for all N >= {n_from} (verified policy)",
                "measured": f"max e_N (N>={n_from}) = {per_n[worst_n]:.2%} at N={worst_n}; "
                f"e_1..e_{n_from - 1} = " + ", ".join(f"{per_n[n]:.2%}" for n in sorted(per_n) if n < n_from),
                "verdict": _verdict(per_n[worst_n] < max_error),
            }
        )
    cl = verify.get("checks", {}).get("closed_loop")
    if cl:
        cyc = cl["cycles"]
        rows.append(
            as_well_as_ipopt({c["c"]: c["L_policy_mean"] / c["L_mpc_mean"] - 1 for c in cyc}, max_ratio)
        )
        from scipy.stats import spearmanr

        cs = [c["c"] for c in cyc]
        ls = [c["L_policy_mean"] for c in cyc]
        rho = float(spearmanr(cs, ls).statistic) if len(cs) > 2 else math.nan
        rows.append(
            {
                "claim": "more recurrent cycles reduce the closed-loop cost L",
                "measured": f"L(c={cs[0]}) = {ls[0]:.4g}, L(c={cs[-1]}) = {ls[-1]:.4g}; Spearman rho(c, L) = "
                f"{rho:.2f}; L rises at {int(np.sum(np.diff(ls) > 0))} of {len(ls) - 1} steps",
                "verdict": _verdict(ls[-1] < ls[0] and rho < 0),
            }
        )
    if timing:
        measured = "; ".join(f"{k}: {v:.1f}x" for k, v in timing.items())
        fastest = (bench or {}).get("fastest_exact")
        if fastest:
            measured += (
                f" (against the fastest exact solver at N = 15, {fastest['solver']} "
                f"{fastest['median_s'] * 1e6:,.1f} us: "
                + "; ".join(f"{k}: {v:.1f}x" for k, v in fastest["ratios"].items())
                + ")"
            )
        rows.append(
            {
                "claim": "RMPC over 5x faster than ipopt at N = c = 15",
                "measured": measured,
                "verdict": _verdict(max(timing.values()) > 5),
            }
        )
    if bench is not None:
        rows.append(rti_row(bench.get("rti")))
    return rows


AS_WELL_AS_IPOPT = "the learned policy performs as well as ipopt for every horizon (closed-loop L)"


def as_well_as_ipopt(deviations: dict[int, float], max_ratio: float) -> dict[str, Any]:
    """The "as well as ipopt" claim from ``L_policy/L_mpc - 1`` per c, judged two-sided at every c:
    a policy far cheaper than exact c-step MPC does not approximate it either (whatever direction
    the verify run's ``cost_gate`` took)."""
    apart = max(deviations, key=lambda c: abs(deviations[c]))
    worse = max(deviations, key=lambda c: deviations[c])
    outside = [c for c, d in deviations.items() if not within_gate(d, max_ratio, "two-sided")]
    where = (
        "outside at " + ", ".join(f"c={c} ({deviations[c]:+.2%})" for c in outside)
        if outside
        else "inside at every c"
    )
    return {
        "claim": AS_WELL_AS_IPOPT,
        "measured": f"L_policy/L_ipopt - 1 (signed, c = {min(deviations)}..{max(deviations)}): largest "
        f"deviation {deviations[apart]:+.2%} at c={apart} (policy "
        f"{'cheaper' if deviations[apart] < 0 else 'costlier'}), largest excess {deviations[worse]:+.2%} at "
        f"c={worse}; two-sided band +-{max_ratio:.0%}: {where}",
        "verdict": _verdict(not outside),
    }


RTI_CLAIM = "RMPC (native) against acados SQP-RTI at c = N = 15"


def rti_row(rti: dict[str, Any] | None) -> dict[str, Any]:
    """The RTI claim from the bench run (:func:`harness.bench_report.rti_claim`: the fastest of its RTI
    timings, named): held when RMPC's step is faster and its L at most ``MAX_COST_RATIO.default``
    above RTI's."""
    from harness.bench_report import rti_claim_text

    if rti is None:
        return {
            "claim": RTI_CLAIM,
            "measured": "no closed-loop benchmark of both acados-rti and rmpc native in this run",
            "verdict": _verdict(None),
        }
    return {
        "claim": RTI_CLAIM,
        "measured": f"median time per step: {rti_claim_text(rti)}",
        "verdict": _verdict(rti["held"]),
    }


def speedups(bench_json: Path) -> dict[str, float] | None:
    """ipopt's best median at N = 15 over each policy backend's median at c = 15."""
    numbers = bench_numbers(bench_json)
    return None if numbers is None else numbers["vs_ipopt"]


def bench_numbers(bench_json: Path) -> dict[str, Any] | None:
    """From one bench JSON, at N = c = 15: ``vs_ipopt`` (each policy backend's speed-up on ipopt's
    best median, or None without ipopt), ``fastest_exact`` (the fastest exact solver, its median
    and each backend's speed-up on it, or None) and ``rti`` (the RTI claim, or None)."""
    from harness.bench_report import BenchReportError, fastest_exact, load_run, per_horizon, reference_times
    from harness.bench_report import rti_claim as rti_numbers

    try:
        _, timings = load_run(bench_json)
    except BenchReportError:
        return None
    rows = per_horizon(timings).get(15, [])
    policies = [t for t in rows if t.kind == "policy"]
    ipopt = reference_times(rows)["ipopt"]
    best = fastest_exact(rows)
    return {
        "vs_ipopt": None if ipopt is None else {f"rmpc {t.backend}": ipopt / t.median for t in policies},
        "fastest_exact": None
        if best is None
        else {
            "solver": best.label,
            "median_s": best.median,
            "ratios": {f"rmpc {t.backend}": best.median / t.median for t in policies},
        },
        "rti": rti_numbers(timings),
    }


WHY = """\
Why short horizons differ. `y_1 = y_0 + dt (v_x sin phi_0 + v_y,0)` does not depend on `u_0`: the
steering reaches the lateral position only through `v_y` and `omega`, one and two steps later. For
N = 1 the optimal control only trades `10 u_0^2` against `omega_1^2`, so 1- to 3-step MPC (exact or
learned) barely steers and cannot track the reference at all: the closed-loop cost at small c is
large for ipopt and RMPC alike, and the relative error e_N at small N is measured on controls that are
close to zero. The paper's claims start at N >= 5 for this reason."""


def verify_checks(verify: dict[str, Any], record: dict[str, Any]) -> list[str]:
    """Every check of the verify stage with its verdict, failures first, and the stage's exit code
    (verify exits 1 when a check fails): Markdown lines."""
    code = record.get("stages", {}).get("verify", {}).get("returncode")
    if not verify.get("checks"):
        return ["No verify report in this run."]
    status = verify_status(verify)
    exited = f"`harness verify` exited {code if code is not None else '?'}"
    if status.startswith("damaged"):
        return [f"{exited}: {status}."]
    failed = [row["check"] for row in check_verdicts(verify) if not row["verdict"]]
    n = len(verify["checks"])
    said = f"{len(failed)} of {n} checks failed ({', '.join(failed)})" if failed else f"all {n} checks passed"
    if status != "passed" and not (status.startswith("failed") and failed):
        # an incomplete report, or one not passed with no check failed: never "all passed"
        said = status + (f"; {said}" if failed else "")
    return [
        f"{exited}: {said}. Details and thresholds: [the verification report](verify/report.md).",
        "",
        format_table(check_verdicts(verify), markdown=True),
    ]


#: around the part of report.md the README's results section repeats (claims and checks)
SUMMARY_START, SUMMARY_END = "<!-- summary:start -->", "<!-- summary:end -->"


@dataclass(frozen=True)
class RunFiles:
    """What a run's report is made of, read from its directory: training curves of both objectives,
    the verify report, the bench numbers and the claims they give."""

    paper: dict[str, Any]
    balanced: dict[str, Any]
    verify: dict[str, Any]
    bench: dict[str, Any] | None
    claims: list[dict[str, Any]]


def read_run(out: Path) -> RunFiles:
    """The stages' outputs under ``out`` (a missing one is empty: its claims are not there)."""
    paper = training_curves(read_training_log(out / "train" / "rmpc-paper.jsonl"))
    balanced = training_curves(read_training_log(out / "train" / "rmpc-balanced.jsonl"))
    verify_path = out / "verify" / "report.json"
    try:
        verify = read_json(verify_path) if verify_path.exists() else {}
    except InputError as err:
        raise RunError(str(err)) from None
    if verify and verify_status(verify).startswith("damaged"):
        raise RunError(f"{verify_path}: {verify_status(verify)}; rerun the verify stage")
    bench_jsons = sorted((out / "bench" / "benchmarks").glob("*.json"))
    bench = bench_numbers(bench_jsons[-1]) if bench_jsons else None
    rows = claims(paper, verify, bench["vs_ipopt"] if bench else None, bench)
    return RunFiles(paper, balanced, verify, bench, rows)


def summary_lines(files: RunFiles, record: dict[str, Any]) -> list[str]:
    """The part of report.md the README repeats: the claims table, then every verify check."""
    return [
        "## The paper's claims against this run",
        "",
        format_table(files.claims, markdown=True),
        "",
        "## Every check of the verify stage (failures first)",
        "",
        *verify_checks(files.verify, record),
    ]


def write_report(p: Profile, out: Path, record: dict[str, Any], outcome: dict[str, str]) -> Path:
    """Gather the stages' outputs into ``out/report.md`` (claims first, then every verify check) and
    ``out/figures``, from files only: ``record`` is the run's ``run.json``, ``outcome`` what this
    invocation did per stage ("ran", "reused"; a stage not in it is shown as not run)."""
    figures = make_folder(out, out / "figures", "figures folder")
    files = read_run(out)
    paper, balanced, verify, rows = files.paper, files.balanced, files.verify, files.claims
    policy = verify.get("header", {}).get("policy", "?")

    made: list[tuple[str, str]] = []
    for title, make in _figure_plan(paper, balanced, figures):
        fig = make()
        if fig:
            made.append((title, f"figures/{fig}"))
    made += [(title, src.relative_to(out).as_posix()) for src, title in _stage_figures(out, verify)]

    machine = record.get("machine", {})
    lines = [
        f"# Reproducing *Recurrent Model Predictive Control* ({p.name} profile)",
        "",
        SUMMARY_START,
        *summary_lines(files, record),
        SUMMARY_END,
        "",
        f"Verified policy: `{policy}`"
        + (
            " (the shipped pretrained policy: the quick profile's training is too short to judge)"
            if p.verify_pretrained
            else ""
        ),
        "",
        WHY,
        "",
        "## Stages",
        "",
        format_table(
            [
                {
                    "stage": k,
                    "this run": outcome.get(k, "not run"),
                    "finished": v.get("finished"),
                    "seconds": v.get("seconds"),
                    "exit": v.get("returncode"),
                    "command": f"`harness {v['command']}`",
                }
                for k, v in record["stages"].items()
            ],
            markdown=True,
        ),
        "",
        f"Versions: {', '.join(f'{k} {v}' for k, v in record.get('versions', {}).items())}; "
        f"CPU: {machine.get('cpu', '?')} x {machine.get('cores', '?')}.",
        "Detailed reports: [verification](verify/report.md), [timing](bench/timing.md).",
        "",
        "## Figures",
        "",
    ]
    for title, rel in made:
        lines += [f"### {title}", "", f"![{title}]({rel})", ""]
    report = out / "report.md"
    write_text_atomic(report, "\n".join(lines))
    write_text_atomic(out / "claims.json", strict_json(rows, indent=2))
    return report


def report_only(out: Path, profile: str | None = None) -> Path:
    """Rewrite ``out/report.md`` from a finished run's files (``run.json``, the training logs, the
    verify report, the bench JSON) without running or recording anything; :class:`RunError` when
    ``out`` holds no run or ``profile`` is not the run's."""
    path = out / "run.json"
    record = read_record(path)  # RunError when it is not a run record
    if not record:
        raise RunError(f"{path} not found: --report-only needs a finished run's directory")
    if record.get("profile") not in PROFILES:
        raise RunError(f"{path} is a run of an unknown profile {record.get('profile')!r}")
    if profile is not None and profile != record["profile"]:
        raise RunError(f"{path} is a {record['profile']!r} run, not {profile!r}")
    outcome = {name: "not run (--report-only)" for name in record["stages"]}
    return write_report(PROFILES[record["profile"]], out, record, outcome)


def _figure_plan(
    paper: dict[str, Any], balanced: dict[str, Any], figures: Path
) -> list[tuple[str, Callable[[], str | None]]]:
    return [
        (
            "Policy error during training, paper objective (mean and 95% band over runs)",
            lambda: plot_training(
                paper, figures / "training-paper.png", "e_N during training (paper objective)"
            ),
        ),
        (
            "Policy error during training, balanced objective",
            lambda: plot_training(
                balanced, figures / "training-balanced.png", "e_N during training (balanced)"
            ),
        ),
        (
            "Paper objective vs balanced objective",
            lambda: plot_objectives(paper, balanced, figures / "objectives.png"),
        ),
    ]


def _stage_figures(out: Path, verify: dict[str, Any]) -> list[tuple[Path, str]]:
    """The verify and bench stages' figures (linked where they are), titled by their check."""
    found = []
    for name, section in verify.get("checks", {}).items():
        for fig in section.get("figures", []):
            src = out / "verify" / fig
            if src.exists():
                found.append((src, f"{name}: {Path(fig).stem}"))
    for png in sorted((out / "bench").glob("*.png")):
        found.append((png, "Computation time against N"))
    return found


RESULTS_START, RESULTS_END = "<!-- results:start -->", "<!-- results:end -->"


def check_readme(readme: Path, markers: tuple[str, str] = (RESULTS_START, RESULTS_END)) -> str:
    """The README's text; :class:`RunError` if it cannot be read or lacks the results markers.

    Called before a run too, so a README that cannot take the results fails in seconds, not
    after hours of stages.
    """
    try:
        text = readme.read_text(encoding="utf-8")
    except OSError as err:
        raise RunError(f"cannot read {readme}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise RunError(f"cannot read {readme}: not UTF-8 text") from None
    start, end = markers
    head, sep, rest = text.partition(start)
    if not sep or end not in rest:
        raise RunError(f"{readme} needs the markers {start} and {end}")
    return text


def results_block(report: Path, readme: Path) -> str:
    """The README's results section from ``report`` (its report.md): the claims and the checks of
    the verify stage, then its figures, links made relative to the README."""
    base = Path(os.path.relpath(report.parent, readme.parent)).as_posix()
    text = report.read_text(encoding="utf-8")
    head, sep, rest = text.partition(SUMMARY_START)
    summary, sep2, _ = rest.partition(SUMMARY_END)
    if not sep or not sep2:
        raise RunError(f"{report} has no {SUMMARY_START} ... {SUMMARY_END} part: rerun with --report-only")
    link = re.compile(r"\]\(([^)#:]+)\)")  # relative links only (none with a scheme or an anchor)
    summary_lines = [link.sub(rf"]({base}/\1)", line) for line in summary.strip().splitlines()]
    summary_lines = [
        line.replace("## ", "### ", 1) if line.startswith("## ") else line for line in summary_lines
    ]
    figures = [link.sub(rf"]({base}/\1)", line) for line in text.splitlines() if line.startswith("![")]
    return "\n".join(
        [
            "## Results (the quick profile: `make run` regenerates this section and its figures; "
            f"`harness reproduce --report-only --out {base} --readme README.md` rewrites it from the "
            "run's files)",
            "",
            *summary_lines,
            "",
            f"Full report: [{base}/report.md]({base}/report.md).",
            "",
            *figures,
        ]
    )


def readme_results(report: Path, readme: Path) -> None:
    """Put :func:`results_block` of ``report`` between the README's results markers."""
    text = check_readme(readme)
    head, _, rest = text.partition(RESULTS_START)
    _, _, tail = rest.partition(RESULTS_END)
    block = results_block(report, readme)
    write_text_atomic(readme, f"{head}{RESULTS_START}\n{block}\n{RESULTS_END}{tail}")
