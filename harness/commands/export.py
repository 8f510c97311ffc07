"""``harness export``: an RMPC checkpoint as ONNX, a CasADi Function, C source or TorchScript."""

from __future__ import annotations

import click
from harness.policies.export import FORMATS, export_policy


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
    required=True,
    help="Output file, not a folder (a folder or a path ending in / is refused). For c, NAME.c "
    "(.c is added if missing) where NAME, a C identifier, also names the function and NAME.h.",
)
@click.option("--cycles", type=click.IntRange(1), help="Columns computed (default: the policy's N_max).")
@click.option("--problem", help="The checkpoint's problem when it is an import path (package.module:Class).")
def export(policy_spec: str, fmt: str, out: str, cycles: int | None, problem: str | None) -> None:
    """Export a trained RMPC policy for deployment.

    Every form returns the controls for c = 1..cycles (column c-1 answers the c-step
    problem) and reproduces the torch policy to 1e-5. A FILE.json next to the output
    records the problem and the cycles; onnx:FILE and casadi:FILE load the exports.
    The output path is checked before any work; the files written are printed, one a line.

    \b
    The C form needs no Python or CasADi at run time:
      cc -O3 -c rmpc_policy.c   # then call rmpc_policy(arg, res, iw, w, 0), see rmpc_policy.h
    """
    for f in export_policy(policy_spec, fmt, out, cycles, problem):
        click.echo(str(f))
