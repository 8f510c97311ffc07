"""A gate's declaration: one name, default, help text and valid range everywhere it appears (the
CLI option, report.json's ``thresholds``, the claims), checked when it is parsed."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from harness.errors import VerifyError


@dataclasses.dataclass(frozen=True)
class Threshold:
    """A gate of a check: one name everywhere (``--max-error``, ``thresholds.max_error``)."""

    name: str
    default: float | int | str
    help: str
    type: type = float
    #: older CLI spellings that still work
    aliases: tuple[str, ...] = ()
    #: a gate that is a named choice (``cost_gate``) rather than a number: the allowed values
    choices: tuple[str, ...] = ()
    #: the valid values, ends included (None: unbounded on that side); ``exclusive`` leaves out the
    #: ends that are given (``guarantee_delta`` in (0, 1)). Every value is refused outside it.
    low: float | None = None
    high: float | None = None
    exclusive: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def range_text(self) -> str:
        """The valid values in words: ``>= 0``, ``in (0, 1)``, a count ``>= 2 and <= 100000``; ''
        when any finite value goes."""
        low, high = (v if v is None or self.type is not int else int(v) for v in (self.low, self.high))
        above = f"{'>' if self.exclusive else '>='} {low:g}" if low is not None else ""
        below = f"{'<' if self.exclusive else '<='} {high:g}" if high is not None else ""
        if above and below and self.type is not int:
            left, right = "()" if self.exclusive else "[]"
            return f"in {left}{low:g}, {high:g}{right}"
        return " and ".join(part for part in (above, below) if part)

    def _in_range(self, value: float) -> bool:
        above = self.low is None or (value > self.low if self.exclusive else value >= self.low)
        below = self.high is None or (value < self.high if self.exclusive else value <= self.high)
        return above and below

    def parse(self, value: Any) -> float | int | str:
        """``value`` as this gate's type, or :class:`VerifyError`: not a number (an integer for an
        int gate: 2.5 is not rounded), not finite, or outside its declared range."""
        if self.choices:
            if value not in self.choices:
                raise VerifyError(
                    f"threshold {self.name} must be one of {', '.join(self.choices)}, got {value!r}"
                )
            return value
        kind = "an integer" if self.type is int else "a number"
        fraction = self.type is int and isinstance(value, float) and not value.is_integer()
        try:
            if isinstance(value, bool) or fraction:
                raise TypeError
            parsed = self.type(value)
            finite = math.isfinite(parsed) and abs(parsed) < 1e300  # an int of 20 digits is no gate
        except (TypeError, ValueError, OverflowError):
            raise VerifyError(f"threshold {self.name} must be {kind}, got {value!r}") from None
        if not finite:
            raise VerifyError(f"threshold {self.name} must be finite, got {value!r}")
        if not self._in_range(parsed):
            raise VerifyError(f"threshold {self.name} must be {self.range_text}, got {value!r}")
        return parsed
