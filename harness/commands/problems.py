"""``harness problems``: what problems this installation knows, in one table."""

from __future__ import annotations

from typing import Any

import click

from harness.io import strict_json
from harness.problems import available_problems, get_problem
from harness.sampling import default_spec


def problem_rows(names: list[str] | None = None) -> list[dict[str, Any]]:
    """``Problem.describe()`` of every registered problem (or of ``names``, which may be specs), with
    the default sampler's x0 box and reference table (what a first ``--x0``/``--ref`` should look like)."""
    rows = []
    for name in names or sorted(available_problems()):
        pb = get_problem(name)
        spec = default_spec(pb)
        box = spec.get("x0", {})
        rows.append(
            {
                **pb.describe(),
                "x0_low": list(box.get("low", pb.x0_low.tolist())),
                "x0_high": list(box.get("high", pb.x0_high.tolist())),
                "sampler_reference": spec.get("reference", {}),
            }
        )
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The suite as a Markdown table (the README's problem table is this output)."""
    lines = [
        "| problem | n_x | n_u | n_r | constraints | terminal cost | model | N_max | source |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        bounds = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(r["u_min"], r["u_max"], strict=True))
        constraints = "; ".join([f"u in {bounds}", *r["constraints"]])
        lines.append(
            f"| `{r['name']}` | {r['n_x']} | {r['n_u']} | {r['n_r']} | {constraints} | "
            f"{'yes' if r['terminal_cost'] else 'no'} | {r['model']}, dt = {r['dt']:g} s | {r['N_max']} | "
            f"{r['source']} |"
        )
    return "\n".join(lines)


@click.command("problems")
@click.argument("names", nargs=-1)
@click.option("--json", "as_json", is_flag=True, help="One JSON object per problem instead of the table.")
def problems(names: tuple[str, ...], as_json: bool) -> None:
    """List the problems: sizes, bounds, path constraints, model, default horizon and source.

    NAMES (optional) are problem specs, e.g. ``chain:masses=5`` or ``mypkg.mod:MyProblem``.
    Every problem listed can be given to ``--problem`` of the other commands.
    """
    rows = problem_rows(list(names) or None)
    if as_json:
        for row in rows:
            click.echo(strict_json(row))
    else:
        click.echo(markdown_table(rows))
