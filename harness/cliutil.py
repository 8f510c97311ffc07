"""Shared pieces of the command line: the exit-2 error, the ``--problem`` and ``--threads`` options,
small parsers."""

from __future__ import annotations

from collections.abc import Callable

import click

#: the most processes or threads an option may ask for (a typo must not exhaust the machine)
MAX_PROCESSES = 256
#: a finite number >= 0 (weights, penalties, margins, clipping norms)
NONNEGATIVE = click.FloatRange(0, max_open=True, max=float("inf"))


class BadInput(click.ClickException):
    """Bad user input: a one-line ``Error: ...`` and exit code 2."""

    exit_code = 2


def problem_option(help_text: str = "") -> Callable:
    """``--problem`` as every subcommand takes it (one spec syntax, one default)."""
    spec = "vehicle, lq, vehicle:mass=1650,mu=0.8 or package.module:Class[:key=value]"
    return click.option(
        "--problem", default="vehicle", show_default=True, help=f"{help_text}Problem spec: {spec}."
    )


def threads_option(help_text: str) -> Callable:
    """``--threads``, torch's threads, as training and the recipe search take it (1 by default)."""
    return click.option(
        "--threads", type=click.IntRange(1, MAX_PROCESSES), default=1, show_default=True, help=help_text
    )


def parse_floats(text: str, what: str) -> list[float]:
    """``"0.5,0.02,-0.1"`` -> floats; NaN and inf are let through for the problem to refuse."""
    try:
        return [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise BadInput(f"{what} must be comma-separated numbers, got {text!r}") from None


def parse_key_values(items: tuple[str, ...], what: str) -> dict[str, str]:
    """Repeated ``KEY=VALUE`` options -> dict, read by the specs' own key=value reader
    (``parse_pairs``): a key given twice is an error, not the last one silently winning."""
    from harness.problems import ProblemError, parse_pairs

    for item in items:
        if "=" not in item or not item.partition("=")[0].strip():
            raise BadInput(f"{what} must look like KEY=VALUE, got {item!r}")
    try:
        return parse_pairs(items)
    except ProblemError as err:
        raise BadInput(f"{what}: {err}") from None


def starts_options(fn: Callable) -> Callable:
    """``--starts`` and ``--random-starts``, as ``solve`` and ``build-dataset`` take them."""
    from harness.solvers.starts import MAX_RANDOM_STARTS, START_MODES

    fn = click.option(
        "--random-starts",
        type=click.IntRange(0, MAX_RANDOM_STARTS),
        default=0,
        show_default=True,
        help="Uniform random control sequences tried after the structured starts (bounded controls only).",
    )(fn)
    return click.option(
        "--starts",
        "start_mode",
        type=click.Choice(START_MODES),
        default="default",
        show_default=True,
        help="all: solve from every structured start (warm, cold, constant controls at the bounds, "
        "centre and quarter levels, single shooting from each) and keep the best certified; first: "
        "keep the first certified (the others are retries); default: all, unless the problem is "
        "declared convex.",
    )(fn)
