"""Keep the READMEs' generated blocks equal to their source: the CLI reference (``harness --help``
of every subcommand), the problem suite table (``harness problems``), the shipped recipes, the
committed worst-case and full-size verify reports, and the scaling slopes of the newest committed
benchmark JSON in ``README.md``; the training tables of the committed logs in
``policies/pretrained/README.md``.

``python -m tools.readme [FILE...]`` rewrites the blocks between their markers (both files by
default); a test fails when a README is stale, so neither can drift from the code or the files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
from click.testing import CliRunner

from harness.experiments import markers
from harness.io import write_text_atomic


def _help(args: list[str]) -> str:
    from harness.cli import main

    result = CliRunner().invoke(main, [*args, "--help"], prog_name="harness", terminal_width=100)
    return result.output.rstrip()


def cli_reference() -> str:
    """Markdown: ``harness --help`` then each subcommand's (and sub-subcommand's) help."""
    from harness.cli import main

    ctx = click.Context(main)
    blocks = [("harness", _help([]))]
    for name in main.list_commands(ctx):
        cmd = main.get_command(ctx, name)
        blocks.append((f"harness {name}", _help([name])))
        if isinstance(cmd, click.Group):
            for sub in cmd.list_commands(ctx):
                blocks.append((f"harness {name} {sub}", _help([name, sub])))
    return "\n\n".join(f"### `{title}`\n\n```text\n{text}\n```" for title, text in blocks)


def problem_table() -> str:
    """``harness problems``' table of the built-in problems."""
    from harness.commands.problems import markdown_table, problem_rows
    from harness.problems import BUILTIN

    return markdown_table(problem_rows(list(BUILTIN)))


def recipes_table() -> str:
    """The shipped recipes (``policies/recipes``) and how each was found, from their ``[found]``
    tables: the search's best trial by its score (<= 1 passes the three gates), failures first."""
    from harness.policies.recipes import load_recipe, shipped

    recipes = [load_recipe(name) for name in shipped()]
    if not recipes:
        return "No recipe is shipped yet: every family trains with the suite's own options."

    def pct(found: dict, key: str) -> str:
        return f"{found[key]:.2%}" if key in found else "not scored"

    lines = [
        "Shipped recipes (`policies/recipes/PROBLEM-FAMILY.toml`), each the best trial of its study "
        "by the score (the worst of held-out max e_N over N >= 5 / 2%, Bellman gap / 5% and closed-loop "
        "|L/L*-1| / 5%; <= 1 passes all three), failures first:",
        "",
        "| problem | family | score | max e_N | Bellman gap | closed-loop L/L* - 1, abs. | trials (pruned) | "
        "trial time of the study | training of the best |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(recipes, key=lambda r: (r.found.get("score", 0) <= 1, r.problem, r.family)):
        f = r.found
        bold = "**" * (f["score"] > 1)
        lines.append(
            f"| {r.problem} | {r.family} | {bold}{f['score']:.2f}{bold} | "
            f"{pct(f, 'max_e_N')} | {pct(f, 'bellman_gap')} | {pct(f, 'cost_excess')} | "
            f"{f['trials']} ({f['pruned']}) | {f['spent_s'] / 60:.0f} of {f['budget_s'] / 60:.0f} min | "
            f"{f['train_s'] / 60:.1f} min |"
        )
    return "\n".join(lines)


#: the committed worst-case run of the pretrained policy (``worst-case`` block)
WORST_CASE = Path(__file__).resolve().parents[1] / "reports" / "worst-case-pretrained" / "report.json"


def worst_case_table(path: Path = WORST_CASE) -> str:
    """The pretrained policy's mean, tail and searched worst-case errors and its certificates, per N,
    from the committed report (the command that made it is in the text)."""
    from harness.io import read_json

    report = read_json(path)
    checks, head, opts = report["checks"], report["header"], report["options"]
    g = opts["guarantee"]
    falsify = {row["N"]: row for row in checks["falsify"]["summary"]}
    lines = [
        f"`harness verify --policy {head['policy']} --dataset D --checks policy_error,falsify "
        f"--guarantee eps={g['eps']:g},mu={g['mu']:g},delta={g['delta']:g} --steps {opts['steps']}` on "
        f"{head['samples']} held-out points (dataset {head['dataset_hash'][:16]}, {head['dataset_solver']}; "
        f"`harness build-dataset --problem vehicle --samples {head['samples']} --seed 7`), "
        f"{head['date'][:10]}; the "
        "errors are `|pi^N - u0*^N|` over the control range; falsify used "
        f"{checks['falsify']['budget']} exact solves per N, and so did the random baseline "
        f"(report: `{path.parent.relative_to(path.parents[2])}/report.md`):",
        "",
        "| N | e_N | p99 | max (400 samples) | falsify worst | random worst | share > eps (95% bound) | "
        "P(err > eps) <= mu? |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in checks["policy_error"]["summary"]:
        f = falsify.get(row["N"], {})
        lines.append(
            f"| {row['N']} | {row['e']:.4f} | {row['e_p99']:.4f} | {row['e_max']:.4f} | "
            f"{f.get('worst_found', float('nan')):.4f} | {f.get('worst_random', float('nan')):.4f} | "
            f"{row[next(k for k in row if k.startswith('P(e>'))]} | {row['guarantee']} |"
        )
    return "\n".join(lines)


#: the committed ``harness bench`` runs (``scaling`` block: the newest)
BENCHMARKS = Path(__file__).resolve().parents[1] / "reports" / "benchmarks"


def scaling_block(directory: Path = BENCHMARKS) -> str:
    """How cost grows with work: each sweep's log-log slope from the newest benchmark JSON (the last
    by name: ``harness bench`` names them by date and time), as ``timing.md`` states them."""
    from harness.timing.report import load_warning
    from harness.timing.runs import SWEEPS, load_run
    from harness.timing.targets import scaling_sweeps, slope_table

    runs = sorted(directory.glob("*.json"))
    if not runs:
        return f"No benchmark run under `{directory.name}/` yet: `make bench` writes one."
    meta, timings = load_run(runs[-1])
    where = runs[-1].relative_to(directory.parents[1])
    load = ", ".join(f"{v:.2f}" for v in meta.get("load_average") or []) or "?"
    lines = [
        f"How cost grows with work, from `{where}` ({str(meta.get('datetime', '?'))[:10]}, "
        f"{meta.get('cpu_count', '?')} cores, load average at start {load}): the least-squares slope of "
        "log(time) against log(size), 1 = linear in the work, below 1 = a fixed cost still dominates at "
        "these sizes (figures and the performance targets: `reports/timing.md`, `make bench`).",
        "",
    ]
    warning = load_warning(meta)
    lines += [warning, ""] if warning else []
    lines += slope_table(timings)
    ratio = backend_ratio(timings, "casadi-c", "native")
    if ratio:
        lines += ["", ratio]
    absent = [name for name in SWEEPS if name not in {s.name for s in scaling_sweeps(timings)}]
    if absent:
        lines += ["", f"Not in this run: {', '.join(absent)} (`harness/timing/benchmarks/test_scaling.py`)."]
    return "\n".join(lines)


def backend_ratio(timings: list, slow: str, fast: str) -> str | None:
    """One line: ``slow``'s median time per control over ``fast``'s at each c both were timed at
    (None when they share none)."""
    from harness.timing.report import per_horizon

    ratios = {}
    for n, rows in per_horizon(timings).items():
        median = {t.backend: t.median for t in rows if t.kind == "policy"}
        if slow in median and fast in median:
            ratios[n] = median[slow] / median[fast]
    if not ratios:
        return None
    return (
        f"`{slow}` over `{fast}`, median time per control: "
        + ", ".join(f"{r:.1f}x at c = {n}" for n, r in ratios.items())
        + "."
    )


#: the committed full-size verify run of the pretrained policy (``verify-pretrained`` block)
VERIFY_PRETRAINED = Path(__file__).resolve().parents[1] / "reports" / "verify-pretrained" / "report.json"


def _pct_range(values: list[float]) -> str:
    return f"{min(values):.2%}-{max(values):.2%}"


def verify_pretrained_block(path: Path = VERIFY_PRETRAINED) -> str:
    """The full-size report of the shipped policy: every check with its verdict (failures first),
    then the numbers a summary quotes (e_N, cost gap, signed L deviations per plant and c >= the
    gate's first c, MPC wall time, bounds), each read from ``path``."""
    from harness.io import read_json
    from harness.report import check_verdicts, format_table

    report = read_json(path)
    head, opts, limits, checks = report["header"], report["options"], report["thresholds"], report["checks"]
    where = path.relative_to(path.parents[2]).as_posix()
    lines = [
        f"From `{where}` ({head['date'][:10]}, {head['cpu']}): policy `{head['policy']}`, "
        f"{head['samples']} held-out samples (dataset {head['dataset_hash'][:16]}, "
        f"{head['dataset_solver']}), "
        f"{opts['initial_states']} initial states x {opts['steps']} steps, c = {min(opts['cycles'])}.."
        f"{max(opts['cycles'])}, plants {', '.join(f'`{p}`' for p in opts['plants'])}. "
        f"Verdict: **{'PASS' if report['passed'] else 'FAIL'}**; every check, failures first:",
        "",
        format_table(check_verdicts(report), markdown=True),
        "",
    ]
    if "policy_error" in checks:
        e = [h["e"] for h in checks["policy_error"]["horizons"]]
        lines.append(
            f"- e_N = {_pct_range(e)} over N = 1..{len(e)} (gate {limits['max_error']:.0%} for N >= "
            f"{limits['error_from_horizon']})."
        )
    if "bellman" in checks:
        gaps = [row["cost_gap_mean"] for row in checks["bellman"]["summary"]]
        lines.append(
            f"- Bellman: mean cost gap V/V* - 1 at most {max(gaps):.2%} over N "
            f"(gate {limits['max_cost_gap']:.0%})."
        )
    sections = {"model": checks["closed_loop"]} if "closed_loop" in checks else {}
    sections.update((checks.get("plant") or {}).get("plants") or {})
    if sections:
        lines += _deviation_table(sections, limits)
    if "bounds" in checks:
        b = checks["bounds"]
        lines.append(
            f"- bounds: {b['violations']} of {b['controls_checked']:,} controls outside [u_min, u_max] "
            f"(the network's output is `mid + half tanh(.)`, inside by construction), {b['missing']} missing."
        )
    return "\n".join(lines)


def _deviation_table(sections: dict, limits: dict) -> list[str]:
    """Signed ``L_policy/L_mpc - 1`` of the means (gated; failures in bold) and of the medians (not
    gated) per plant for c >= the gate's first c, and the exact-MPC loops' wall time."""
    first = limits["cost_from_cycles"]
    gate = limits.get("cost_gate", "two-sided")  # reports from before the option were gated two-sided
    cycles = sorted({row["c"] for d in sections.values() for row in d["cycles"] if row["c"] >= first})
    lines = [
        f"- Closed-loop L against exact MPC (`{gate}` gate +-{limits['max_cost_ratio']:.0%} on the means, "
        f"c >= {first}; failures in bold): L_policy/L_mpc - 1 of the means, and of the medians (not gated).",
        "",
        "| plant | of the | " + " | ".join(f"c = {c}" for c in cycles) + " |",
        "|---|---|" + "---:|" * len(cycles),
    ]
    medians = []
    for plant, d in sections.items():
        rows = {row["c"]: row for row in d["cycles"]}
        means = [rows[c]["ratio"] - 1 for c in cycles]
        meds = [rows[c]["L_policy_median"] / rows[c]["L_mpc_median"] - 1 for c in cycles]
        medians += meds
        cells = [
            f"{m:+.2%}" if rows[c]["passed"] else f"**{m:+.2%}**" for c, m in zip(cycles, means, strict=True)
        ]
        lines.append(f"| `{plant}` | means | " + " | ".join(cells) + " |")
        lines.append("| | medians | " + " | ".join(f"{m:+.2%}" for m in meds) + " |")
    minutes = [d["wall_time_s"]["mpc"] / 60 for d in sections.values()]
    seconds = [d["wall_time_s"]["policy"] for d in sections.values()]
    d = next(iter(sections.values()))
    lines += [
        "",
        f"- The medians agree within {max(abs(m) for m in medians):.2%} at every c >= {first} on every "
        "plant. "
        f"Wall time per plant of {len(d['initial_states'])} states x {d['steps']} steps x {len(d['cycles'])} "
        f"cycles: exact MPC ({d['mpc_solver']}) {min(minutes):.1f}-{max(minutes):.1f} min, the policy "
        f"{min(seconds):.1f}-{max(seconds):.1f} s.",
    ]
    return lines


#: marker name -> the function that generates its block, in README.md
BLOCKS = {
    "cli-reference": cli_reference,
    "problems": problem_table,
    "worst-case": worst_case_table,
    "verify-pretrained": verify_pretrained_block,
    "scaling": scaling_block,
    "recipes": recipes_table,
}

#: the pretrained policies' training logs (``policies/pretrained/README.md``'s blocks)
PRETRAINED = Path(__file__).resolve().parents[1] / "policies" / "pretrained"
#: which rows of the logs the comparison table shows (the rest is in the files)
SHOWN_ITERATIONS, SHOWN_HORIZONS = (1000, 3000, 6000), (1, 2, 3, 4, 5, 6, 7, 8, 10, 15)


def _log(name: str, directory: Path) -> list[dict]:
    from harness.experiments.records import read_training_log

    records = [rec for rec in read_training_log(directory / name) if "e_N" in rec]
    if not records:
        raise ValueError(f"{directory / name} holds no evaluated iterations")
    return records


def pretrained_training(directory: Path = PRETRAINED) -> str:
    """Iterations, wall time and speed of the two committed training logs (balanced: the shipped
    checkpoint's; paper objective: the same command with ``--objective paper``)."""
    lines = []
    for label, name in (
        ("balanced (the shipped checkpoint)", "vehicle-rmpc.jsonl"),
        ("paper objective", "vehicle-rmpc-paper-objective.jsonl"),
    ):
        last = _log(name, directory)[-1]
        lines.append(
            f"- {label}, `{name}`: {last['iteration']} iterations in {last['wall_s'] / 60:.1f} min "
            f"({last['iteration'] / last['wall_s']:.1f} it/s; `wall_s` times the training steps only), "
            f"final max e_N {max(last['e_N'].values()):.2%}."
        )
    return "\n".join(lines)


def pretrained_comparison(directory: Path = PRETRAINED) -> str:
    """e_N in % per objective at a few iterations of the two logs, and the paper objective's short-
    horizon stall (its e_2..e_6 at the last iteration)."""
    logs = {
        "paper": _log("vehicle-rmpc-paper-objective.jsonl", directory),
        "balanced": _log("vehicle-rmpc.jsonl", directory),
    }
    lines = [
        "| objective | iteration | wall [s] | " + " | ".join(f"e_{n}" for n in SHOWN_HORIZONS) + " | max |",
        "|---|---:|---:|" + "---:|" * (len(SHOWN_HORIZONS) + 1),
    ]
    for it in SHOWN_ITERATIONS:
        for objective, records in logs.items():
            rec = next((r for r in records if r["iteration"] == it), None)
            if rec is None:
                continue
            e = [100 * rec["e_N"][str(n)] for n in SHOWN_HORIZONS]
            lines.append(
                f"| {objective} | {it} | {rec['wall_s']:.0f} | "
                + " | ".join(f"{v:.2f}" for v in e)
                + f" | {100 * max(rec['e_N'].values()):.2f} |"
            )
    last = logs["paper"][-1]
    stall = [last["e_N"][str(n)] for n in range(2, 7)]
    lines += [
        "",
        f"At iteration {last['iteration']} the paper objective's e_2..e_6 are still {_pct_range(stall)} "
        f"(balanced: {_pct_range([logs['balanced'][-1]['e_N'][str(n)] for n in range(2, 7)])}); max over "
        f"all N is in the last column.",
    ]
    return "\n".join(lines)


def suite_policies(directory: Path = PRETRAINED) -> str:
    """The policies ``harness suite publish`` shipped: per problem the file, the command that trained
    it and the last evaluation of its log (from ``suite-policies.json`` and the logs)."""
    manifest = directory / "suite-policies.json"
    if not manifest.exists():
        return "No suite policies shipped yet (`harness suite publish`)."
    lines = [
        "| problem | policy | iterations | wall [s] | final max e_N | command |",
        "|---|---|---:|---:|---:|---|",
    ]
    for name, entry in sorted(json.loads(manifest.read_text()).items()):
        last = _log(f"{name}-rmpc.jsonl", directory)[-1]
        lines.append(
            f"| `{entry['problem']}` | `rmpc:pretrained/{name}` | {last['iteration']} | "
            f"{last['wall_s']:.0f} | {max(last['e_N'].values()):.2%} | `{entry['command']}` |"
        )
    return "\n".join(lines)


#: marker name -> generator, in policies/pretrained/README.md
PRETRAINED_BLOCKS = {
    "training": pretrained_training,
    "objectives": pretrained_comparison,
    "suite-policies": suite_policies,
}

ROOT = Path(__file__).resolve().parents[1]
#: each README with its blocks (relative to the repository root)
FILES = {"README.md": BLOCKS, "policies/pretrained/README.md": PRETRAINED_BLOCKS}


def render(readme: str, blocks: dict = BLOCKS, where: str = "README") -> str:
    """``readme`` with every generated block rewritten from its source (every block's markers are
    checked before any is generated)."""
    for name in blocks:
        markers.block(readme, name, where)
    for name, generate in blocks.items():
        readme = markers.replace(readme, name, generate(), where)
    return readme


def blocks_for(path: Path) -> dict:
    """The blocks of one of :data:`FILES`, by its path; ValueError for any other file."""
    for name, blocks in FILES.items():
        if path.resolve() == (ROOT / name).resolve():
            return blocks
    raise ValueError(f"{path} has no generated blocks; known: {', '.join(FILES)}")


def main(*paths: str) -> int:
    """Rewrite the blocks of each README (both by default); a file that cannot be used is one line
    on stderr and exit code 2, and no file is written before every one is checked."""
    try:
        todo = [(Path(path), blocks_for(Path(path))) for path in paths or [str(ROOT / n) for n in FILES]]
        texts = {p: markers.read_marked(p, *blocks) for p, blocks in todo}
    except (ValueError, markers.MarkerError) as err:
        print(f"Error: {err}", file=sys.stderr)
        return 2
    for p, blocks in todo:
        write_text_atomic(p, render(texts[p], blocks, str(p)))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
