"""Shared pieces of the command line: input errors (exit 2) and list/range parsing."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click


class BadInput(click.ClickException):
    """Bad user input: a one-line ``Error: ...`` and exit code 2."""

    exit_code = 2


def problem_option(help_text: str = "") -> Callable:
    """``--problem`` as every subcommand takes it (one spec syntax, one default)."""
    spec = "vehicle, lq, vehicle:mass=1650,mu=0.8 or package.module:Class[:key=value]"
    return click.option(
        "--problem", default="vehicle", show_default=True, help=f"{help_text}Problem spec: {spec}."
    )


def parse_int_list(text: str, what: str = "horizon") -> list[int]:
    """``"7"``, ``"1-15"`` or ``"7,10,15"`` (items may be ranges) -> sorted unique ints >= 1."""
    values: set[int] = set()
    for item in filter(None, (s.strip() for s in str(text).split(","))):
        lo, sep, hi = item.partition("-")
        try:
            a, b = (int(lo), int(hi)) if sep else (int(item), int(item))
        except ValueError:
            raise BadInput(f"{what} must be an integer, a range A-B or a comma list, got {text!r}") from None
        if a < 1 or b < a:
            raise BadInput(f"{what} range must satisfy 1 <= A <= B, got {item!r}")
        values.update(range(a, b + 1))
    if not values:
        raise BadInput(f"no {what} given")
    return sorted(values)


def parse_floats(text: str, what: str) -> list[float]:
    """``"0.5,0.02,-0.1"`` -> floats; NaN and inf are let through for the problem to refuse."""
    try:
        return [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise BadInput(f"{what} must be comma-separated numbers, got {text!r}") from None


def parse_key_values(items: tuple[str, ...], what: str) -> dict[str, str]:
    """Repeated ``KEY=VALUE`` options -> dict."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise BadInput(f"{what} must look like KEY=VALUE, got {item!r}")
        out[key] = value
    return out


def read_jsonl(path: Path) -> Iterator[tuple[int, dict[str, Any] | None, str | None]]:
    """``(line_number, object, error)`` per non-blank line; a bad line yields its error, not a crash."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as err:
        raise BadInput(f"cannot read {path}: {err.strerror}") from None
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            yield number, None, f"not valid JSON ({err.msg})"
            continue
        if not isinstance(obj, dict):
            yield number, None, "expected a JSON object"
            continue
        yield number, obj, None
