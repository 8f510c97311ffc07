"""Keep the README's CLI reference equal to ``harness --help`` of every subcommand.

``python -m harness.readme`` rewrites the block between the markers; a test fails
when the README is stale, so the reference can never drift from the code.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
from click.testing import CliRunner

START, END = "<!-- cli-reference:start -->", "<!-- cli-reference:end -->"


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


def render(readme: str) -> str:
    head, sep, rest = readme.partition(START)
    _, sep2, tail = rest.partition(END)
    if not sep or not sep2:
        raise ValueError(f"README needs the markers {START} and {END}")
    return f"{head}{START}\n{cli_reference()}\n{END}{tail}"


def main(path: str = "README.md") -> None:
    p = Path(path)
    p.write_text(render(p.read_text()))


if __name__ == "__main__":
    main(*sys.argv[1:])
