"""Keep the README's generated blocks equal to their source: the CLI reference (``harness --help``
of every subcommand) and the problem suite table (``harness problems``).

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


#: marker name -> the function that generates its block
BLOCKS = {"cli-reference": cli_reference, "problems": problem_table}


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
