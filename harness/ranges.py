"""Integer lists as every command and the Python API write them: ``7``, ``1-15``, ``7,10,15``."""

from __future__ import annotations

from harness.errors import HarnessError

#: the most values a list may expand to (checked before expanding: ``1-1000000000`` is refused at once)
MAX_VALUES = 10_000


def parse_int_list(text: str, what: str = "horizon", limit: int = MAX_VALUES) -> list[int]:
    """``"7"``, ``"1-15"`` or ``"7,10,15"`` (items may be ranges) -> sorted unique ints >= 1."""
    values: set[int] = set()
    for item in filter(None, (s.strip() for s in str(text).split(","))):
        lo, sep, hi = item.partition("-")
        try:
            a, b = (int(lo), int(hi)) if sep else (int(item), int(item))
        except ValueError:
            raise HarnessError(
                f"{what} must be an integer, a range A-B or a comma list, got {text!r}"
            ) from None
        if a < 1 or b < a:
            raise HarnessError(f"{what} range must satisfy 1 <= A <= B, got {item!r}")
        if b - a + 1 + len(values) > limit:
            raise HarnessError(f"{what} lists at most {limit} values, got {item!r}")
        values.update(range(a, b + 1))
    if not values:
        raise HarnessError(f"no {what} given")
    return sorted(values)
