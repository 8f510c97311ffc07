"""What a profile name means, the same for every experiment (``reproduce``, ``suite``).

A user who ran ``--profile quick`` of one experiment knows what ``quick`` of another costs and
shows: the names are sizes, not per-experiment labels.
"""

from __future__ import annotations

#: the profile names, smallest first, and what each is for
LEVELS = {
    "tiny": "every stage at toy sizes, the test suite's smoke run: nothing to judge",
    "quick": "small sizes, every table and figure: a first look",
    "full": "the experiment's real sizes: the numbers to judge a method by",
}
#: other names a profile is asked for by: ``reproduce --profile paper`` is its full profile
ALIASES = {"paper": "full"}


def resolve(name: str) -> str:
    """The profile ``name`` asks for (an alias resolved)."""
    return ALIASES.get(name, name)


def choices(aliases: bool = True) -> list[str]:
    """Every name ``--profile`` takes, smallest first (with ``aliases``, the other names too)."""
    return [*LEVELS, *(ALIASES if aliases else ())]


def help_text(expected: dict[str, str], aliases: bool = True) -> str:
    """``--profile``'s help: each level's meaning, then what it costs in this experiment."""
    text = "; ".join(f"{name}: {LEVELS[name]} ({expected[name]})" for name in LEVELS)
    return text + ("; " + ", ".join(f"{a} = {b}" for a, b in ALIASES.items()) if aliases else "") + "."
