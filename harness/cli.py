"""The ``harness`` command. Each subcommand lives in its own module under ``harness.commands``."""

from __future__ import annotations

import importlib
import logging
from typing import Any

import click

from harness.cliutil import BadInput
from harness.errors import HarnessError

#: subcommand name -> "module:attribute"; imported only when used, so ``--help`` stays fast.
COMMANDS = {
    "solve": "harness.commands.solve:solve",
    "reproduce": "harness.commands.reproduce:reproduce",
    "bench": "harness.commands.bench:bench",
    "verify": "harness.commands.verify:verify",
    "build-dataset": "harness.commands.dataset:build_dataset_cmd",
    "dataset": "harness.commands.dataset:dataset",
    "train": "harness.commands.train:train",
    "tune": "harness.commands.tune:tune",
    "export": "harness.commands.export:export",
    "problems": "harness.commands.problems:problems",
    "suite": "harness.commands.suite:suite",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module, _, attr = COMMANDS[name].partition(":")
        return getattr(importlib.import_module(module), attr)

    def invoke(self, ctx: click.Context) -> Any:
        """Run the subcommand; a :class:`HarnessError` becomes one ``Error: ...`` line and exit 2."""
        try:
            return super().invoke(ctx)
        except HarnessError as err:
            raise BadInput(str(err).partition("\n")[0]) from None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (repeatable).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors; no progress bars.")
@click.version_option(package_name="rmpc-harness")
@click.pass_context
def main(ctx: click.Context, verbose: int, quiet: bool) -> None:
    """Solver-comparison and verification harness for learned (recurrent) MPC."""
    level = (
        logging.WARNING
        if quiet
        else (logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)
    )
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    ctx.obj = {"quiet": quiet, "verbose": verbose}
