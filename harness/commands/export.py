"""``harness export``: an RMPC checkpoint as ONNX, a CasADi Function, C source or TorchScript."""

from __future__ import annotations

from pathlib import Path

import click

from policies.export import FORMATS, export_policy


@click.command()
@click.option("--policy", "policy_spec", required=True, help="The policy to export: rmpc:PATH.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    required=True,
    help="onnx (ONNX Runtime), casadi (Function.save), c (CasADi code generation: .c + .h), torchscript.",
)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="Output file; for c, NAME.c where NAME (a C identifier) is also the function's name.",
)
@click.option("--cycles", type=click.IntRange(1), help="Columns computed (default: the policy's N_max).")
def export(policy_spec: str, fmt: str, out: Path, cycles: int | None) -> None:
    """Export a trained RMPC policy for deployment.

    Every form returns the controls for c = 1..cycles (column c-1 answers the c-step
    problem) and reproduces the torch policy to 1e-5. A FILE.json next to the output
    records the problem and the cycles; onnx:FILE and casadi:FILE load the exports.

    \b
    The C form needs no Python or CasADi at run time:
      cc -O3 -c rmpc_policy.c   # then call rmpc_policy(arg, res, iw, w, 0), see rmpc_policy.h
    """
    for f in export_policy(policy_spec, fmt, out, cycles):
        click.echo(str(f))
