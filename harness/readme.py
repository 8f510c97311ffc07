"""Keep the README's generated blocks equal to their source: the CLI reference (``harness --help``
of every subcommand), the problem suite table (``harness problems``), the committed worst-case
report and the scaling slopes of the newest committed benchmark JSON.

``python -m harness.readme`` rewrites the blocks between their markers; a test fails
when the README is stale, so neither can drift from the code.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
from click.testing import CliRunner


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
    from harness.bench_report import load_run, load_warning
    from harness.bench_targets import SWEEPS, scaling_sweeps, slope_table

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
        "these sizes (figures and issue 15's targets: `reports/timing.md`, `make bench`).",
        "",
    ]
    warning = load_warning(meta)
    lines += [warning, ""] if warning else []
    lines += slope_table(timings)
    absent = [name for name in SWEEPS if name not in {s.name for s in scaling_sweeps(timings)}]
    if absent:
        lines += ["", f"Not in this run: {', '.join(absent)} (`tests/benchmarks/test_scaling.py`)."]
    return "\n".join(lines)


#: marker name -> the function that generates its block
BLOCKS = {
    "cli-reference": cli_reference,
    "problems": problem_table,
    "worst-case": worst_case_table,
    "scaling": scaling_block,
}


def render(readme: str) -> str:
    for name, generate in BLOCKS.items():
        start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
        head, sep, rest = readme.partition(start)
        _, sep2, tail = rest.partition(end)
        if not sep or not sep2:
            raise ValueError(f"README needs the markers {start} and {end}")
        readme = f"{head}{start}\n{generate()}\n{end}{tail}"
    return readme


def main(path: str = "README.md") -> None:
    p = Path(path)
    p.write_text(render(p.read_text()))


if __name__ == "__main__":
    main(*sys.argv[1:])
