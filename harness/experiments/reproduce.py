"""``harness reproduce``: the paper's experiment end to end, and the claims table.

The stages are ordinary ``harness`` commands (see :mod:`harness.experiments.pipeline`): build the
dataset, train RMPC with the paper's objective and the balanced one, verify a policy,
benchmark, then this module reads their outputs and writes one ``report.md`` that
opens with the paper's claims, the numbers this run measured, and held / not held, then every
check of the verify stage with its verdict, failures first. ``harness reproduce --report-only``
rewrites the report (and the README's results section) from a finished run's files alone.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.checks import resolve_checks
from harness.checks.policy_error import ERROR_FROM, MAX_ERROR
from harness.experiments import claims, markers, records
from harness.experiments.layout import ReproduceLayout, run_path
from harness.experiments.pipeline import RunError, Stage, read_record
from harness.experiments.profiles import resolve
from harness.experiments.stages import bench_stage, dataset_stage, parallel, train_stage, verify_stage
from harness.io import InputError, make_folder, read_json, strict_json, write_text_atomic
from harness.policies.loaders import PRETRAINED as SHIPPED_POLICIES
from harness.problems import get_problem
from harness.report import check_verdicts, format_table, pyplot, save_figure, verify_status
from harness.sampling import SAMPLERS
from harness.stats import bootstrap_ci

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
        expected="the vehicle, 150 samples, the shipped policy verified: about 8 minutes on 2 cores",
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
        expected="the vehicle, about 4 minutes (231 s measured at load 3-4 on 2 cores)",
    ),
    "full": Profile(
        name="full",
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
        expected="the paper's sizes: about 3 minutes of solves, 2 x 10 training runs of 1e4 iterations of "
        "the paper's network "
        "(about 1.5-3 it/s each, two at a time on 2 cores: 10-20 hours), 15-30 minutes of closed loops "
        "and 10 minutes of benchmarks",
    ),
}


#: the checks of the verify stage: a report without one of them is incomplete
VERIFY_CHECKS = "all,anytime"


def planned_checks() -> list[str]:
    """What ``--checks`` :data:`VERIFY_CHECKS` runs with this code."""
    return [check.name for check in resolve_checks(VERIFY_CHECKS)]


def stages(p: Profile, out: Path, workers: int | None) -> list[Stage]:
    """The commands of a profile, in order."""
    at = ReproduceLayout(out)
    declared = get_problem("vehicle").sampler_file  # None: the sampler is code (in every stage's key)
    result = [
        dataset_stage(
            at.DATASET_STAGE,
            at.dataset,
            inputs=[SAMPLERS / declared] if declared else [],
            problem="vehicle",
            samples=p.samples,
            horizons="1-15",
            solver=list(p.solvers),
            seed=1000,
            **parallel(workers),
        )
    ]
    for objective in ("paper", "balanced"):
        # one thread per run and the runs side by side: both cores, without thread contention
        result.append(
            train_stage(
                at.train_stage(objective),
                at.checkpoint(objective),
                inputs=[at.dataset],
                runs=p.runs,
                objective=objective,
                arch=p.arch,
                threads=1,
                workers=min(p.runs, os.cpu_count() or 1),
                iterations=p.iterations,
                eval_dataset=at.dataset,
                eval_every=p.eval_every,
                seed=0,
                lr="1e-3" if objective == "balanced" else None,
                time_limit=p.time_limit,
            )
        )
    policy = _short(PRETRAINED) if p.verify_pretrained else run_path(at.checkpoint("paper"), p.runs, 0)
    result.append(
        verify_stage(
            at.VERIFY_STAGE,
            at.verify,
            inputs=[policy, at.dataset],
            policy=f"rmpc:{policy}",
            dataset=at.dataset,
            checks=VERIFY_CHECKS,
            initial_states=p.initial_states,
            steps=p.steps,
            budget_ms=0.3,
            plant=["vehicle:mass=1650,mu=0.8", "rk4:substeps=10"],
            budget_profile=["constant", "random:low=0.05,high=0.5,seed=0"],
            **parallel(workers),
        )
    )
    report = at.bench / "timing.md"
    bench = bench_stage(at.BENCH_STAGE, at.bench, report, ["--report", *p.bench], name=at.BENCH_NAME)
    return [*result, bench]


def _short(path: Path) -> Path:
    """Relative to the working directory when below it: commands in run.json read better."""
    try:
        return path.relative_to(Path.cwd())
    except ValueError:
        return path


# -- reading the stages' outputs -----------------------------------------------------------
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
def claim_rows(
    paper_curves: dict[str, Any],
    verify: dict[str, Any],
    bench: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """One row per claim of the paper (:mod:`harness.experiments.claims`): what it says, what this
    run measured, held or not. ``bench`` is :func:`bench_numbers` of the bench run: each RMPC
    backend's speed-up on ipopt at N = c = 15, the fastest exact solver and the RTI claim. Every
    claim has its row: one whose numbers are missing says "not measured" and why."""
    max_error, n_from, max_ratio = claims.limits(verify)
    found = [claims.training_error(paper_curves, max_error, n_from)]
    checks = verify.get("checks", {})
    pe = checks.get("policy_error")
    if pe:
        per_n = {h["N"]: h["e"] for h in pe["horizons"]}
        found.append(claims.policy_error(per_n, max_error, n_from, "verified policy"))
    else:
        name = f"{claims.error_claim_text(max_error, n_from)} (verified policy)"
        found.append(claims.Claim(name, None, "no policy_error section in the verify report"))
    cl = checks.get("closed_loop")
    if cl:
        cyc = cl["cycles"]
        # the check's ratio of the means (null where L_mpc is 0), as the leaderboard reads it
        deviations = {c["c"]: None if c["ratio"] is None else c["ratio"] - 1 for c in cyc}
        found.append(claims.as_well_as_mpc(deviations, max_ratio))
        found.append(claims.more_cycles_lower_cost({c["c"]: c["L_policy_mean"] for c in cyc}))
    else:
        why = "no closed_loop section in the verify report"
        found += [claims.Claim(claims.AS_WELL_AS_MPC, None, why), claims.Claim(claims.MORE_CYCLES, None, why)]
    if bench is None or bench.get("error"):
        why = f"the bench JSON cannot be used: {bench['error']}" if bench else "no bench JSON in this run"
        found += [claims.Claim(f"{claims.SPEED} = 15", None, why), claims.Claim(claims.RTI, None, why)]
    else:
        fastest = bench.get("fastest_exact")
        extra = (
            f" (against the fastest exact solver at N = 15, {fastest['solver']} "
            f"{fastest['median_s'] * 1e6:,.1f} us: "
            + "; ".join(f"{k}: {v:.1f}x" for k, v in fastest["ratios"].items())
            + ")"
            if fastest
            else ""
        )
        found.append(claims.speed(bench.get("vs_ipopt") or {}, "15", extra))
        found.append(claims.rti(bench.get("rti")))
    return [c.row() for c in found]


def bench_numbers(bench_json: Path) -> dict[str, Any]:
    """From one bench JSON, at N = c = 15: ``vs_ipopt`` (each policy backend's speed-up on ipopt's
    best median, or None without ipopt), ``fastest_exact`` (the fastest exact solver, its median
    and each backend's speed-up on it, or None) and ``rti`` (the RTI claim, or None); a JSON that
    cannot be read gives all three None and ``error``, its reason."""
    from harness.timing.report import fastest_exact, per_horizon, reference_times
    from harness.timing.report import rti_claim as rti_numbers
    from harness.timing.runs import BenchReportError, load_run

    try:
        _, timings = load_run(bench_json)
    except (BenchReportError, InputError) as err:  # the speed and RTI rows say why they are not measured
        return {"vs_ipopt": None, "fastest_exact": None, "rti": None, "error": str(err)}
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
    status = verify_status(verify, planned_checks())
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


#: the block of report.md the README's results section repeats (claims and checks), and that section
SUMMARY, RESULTS = "summary", "results"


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
    at = ReproduceLayout(out)
    paper = training_curves(records.read_training_log(at.training_log("paper")))
    balanced = training_curves(records.read_training_log(at.training_log("balanced")))
    verify_path = at.verify_report
    try:
        verify = read_json(verify_path) if verify_path.exists() else {}
    except InputError as err:
        raise RunError(str(err)) from None
    if verify and verify_status(verify, planned_checks()).startswith("damaged"):
        raise RunError(f"{verify_path}: {verify_status(verify, planned_checks())}; rerun the verify stage")
    if verify and (why := records.verify_problem(verify)):
        raise RunError(f"{verify_path}: damaged verify report ({why}); rerun the verify stage")
    bench = bench_numbers(at.bench_json) if at.bench_json.exists() else None
    rows = claim_rows(paper, verify, bench)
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
    at = ReproduceLayout(out)
    figures = make_folder(out, at.figures, "figures folder")
    files = read_run(out)
    paper, balanced, verify, rows = files.paper, files.balanced, files.verify, files.claims
    policy = verify.get("header", {}).get("policy", "?")

    made: list[tuple[str, str]] = []
    for title, make in _figure_plan(paper, balanced, figures):
        fig = make()
        if fig:
            made.append((title, f"figures/{fig}"))
    made += [(title, src.relative_to(out).as_posix()) for src, title in _stage_figures(out, verify)]

    lines = [
        f"# Reproducing *Recurrent Model Predictive Control* ({p.name} profile)",
        "",
        *markers.wrap(SUMMARY, summary_lines(files, record)),
        "",
        f"Verified policy: `{policy}`"
        + (
            f" (the shipped pretrained policy: the {p.name} profile's training is too short to judge)"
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
        records.made_with(record),
        "Detailed reports: [verification](verify/report.md), [timing](bench/timing.md).",
        "",
        "## Figures",
        "",
    ]
    for title, rel in made:
        lines += [f"### {title}", "", f"![{title}]({rel})", ""]
    report = at.report
    write_text_atomic(report, "\n".join(lines))
    write_text_atomic(at.claims, strict_json(rows, indent=2))
    return report


def report_only(out: Path, profile: str | None = None) -> Path:
    """Rewrite ``out/report.md`` from a finished run's files (``run.json``, the training logs, the
    verify report, the bench JSON) without running or recording anything; :class:`RunError` when
    ``out`` holds no run or ``profile`` is not the run's."""
    path = ReproduceLayout(out).record
    record = read_record(path)  # RunError when it is not a run record
    if not record:
        raise RunError(f"{path} not found: --report-only needs a finished run's directory")
    recorded = resolve(str(record.get("profile")))
    if recorded not in PROFILES:
        raise RunError(f"{path} is a run of an unknown profile {record.get('profile')!r}")
    if foreign := sorted(set(record["stages"]) - {s.name for s in stages(PROFILES[recorded], out, None)}):
        raise RunError(f"{path} is not a reproduce run: it records the stages {', '.join(foreign[:3])}")
    if profile is not None and resolve(profile) != recorded:
        raise RunError(f"{path} is a {record['profile']!r} run, not {profile!r}")
    outcome = {name: "not run (--report-only)" for name in record["stages"]}
    return write_report(PROFILES[recorded], out, record, outcome)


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
            src = ReproduceLayout(out).verify / fig
            if src.exists():
                found.append((src, f"{name}: {Path(fig).stem}"))
    for png in sorted(ReproduceLayout(out).bench.glob("*.png")):
        found.append((png, "Computation time against N" if png.stem == "timing" else f"bench: {png.stem}"))
    return found


def check_readme(readme: Path) -> str:
    """The README's text; :class:`~harness.experiments.markers.MarkerError` without the results
    markers (checked before a run, so it fails in seconds, not after the stages)."""
    return markers.read_marked(readme, RESULTS)


def results_block(report: Path, readme: Path) -> str:
    """The README's results section from ``report`` (its report.md): the claims and the checks of
    the verify stage, then its figures, links made relative to the README."""
    base = markers.relative_folder(report, readme)
    text = report.read_text(encoding="utf-8")
    try:
        summary = markers.block(text, SUMMARY, str(report))
    except markers.MarkerError as err:
        raise RunError(f"{err}: rerun with --report-only") from None
    figures = [line for line in text.splitlines() if line.startswith("![")]
    return "\n".join(
        [
            "## Results (the quick profile: `make run` regenerates this section and its figures; "
            f"`harness reproduce --report-only --out {base} --readme README.md` rewrites it from the "
            "run's files)",
            "",
            *markers.for_readme(summary.splitlines(), report, readme),
            "",
            f"Full report: [{base}/report.md]({base}/report.md).",
            "",
            *markers.for_readme(figures, report, readme),
        ]
    )


def readme_results(report: Path, readme: Path) -> None:
    """Put :func:`results_block` of ``report`` between the README's results markers."""
    markers.splice(readme, RESULTS, results_block(report, readme))
