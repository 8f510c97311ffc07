"""Verify checks, found the way problems and policies are: built-ins, the ``harness.checks``
entry point group, or an import path (``--checks mypkg.mycheck:MyCheck``).

Each check is one module with a :class:`~harness.checks.base.Check` subclass; adding a check is
adding that file (and, to ship it in a package, one entry point).
"""

from __future__ import annotations

import importlib
import logging
from importlib import metadata

from harness.checks.base import Check, Context, Section, Threshold, VerifyError

#: name -> "module:Class", in report order; plugins run before ``bounds`` (which judges every
#: control the run produced) and ``anytime`` (which times the policy on its own)
BUILTIN: dict[str, str] = {
    "policy_error": "harness.checks.policy_error:PolicyErrorCheck",
    "bellman": "harness.checks.bellman_policy:BellmanCheck",
    "closed_loop": "harness.checks.closed_loop:ClosedLoopCheck",
    "plant": "harness.checks.plant:PlantCheck",
    "constraints": "harness.checks.constraints:ConstraintCheck",
    "falsify": "harness.checks.falsify:FalsifyCheck",
    "bounds": "harness.checks.bounds:BoundsCheck",
    "anytime": "harness.checks.anytime:AnytimeCheck",
}
LAST = ("bounds", "anytime")
log = logging.getLogger(__name__)


def _load(target: str, what: str) -> type[Check]:
    module, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise VerifyError(f"cannot import check {what!r}: {err}") from None
    if not (isinstance(cls, type) and issubclass(cls, Check) and isinstance(getattr(cls, "name", None), str)):
        raise VerifyError(f"{what!r} is not a harness Check class (subclass harness.checks.base.Check)")
    return cls


def registered() -> dict[str, str]:
    """Built-in checks and the entry point group's, name -> "module:Class" (built-ins win)."""
    found = dict(BUILTIN)
    for ep in metadata.entry_points(group="harness.checks"):
        found.setdefault(ep.name, ep.value)
    return found


def get_check(name: str) -> Check:
    """A check by registered name or by import path ``package.module:Class``."""
    known = registered()
    if name in known:
        return _load(known[name], name)()
    if ":" in name:
        return _load(name, name)()
    raise VerifyError(f"unknown check(s) {name}; known: {', '.join(known)}, all, or package.module:Class")


def resolve_checks(text: str | list) -> list[Check]:
    """``"all"`` (every check with ``in_all``), names, import paths or Check instances -> report order:
    the built-ins in :data:`BUILTIN` order, then plugins as given, then :data:`LAST`."""
    items = [
        i.strip() if isinstance(i, str) else i for i in (text.split(",") if isinstance(text, str) else text)
    ]
    items = [i for i in items if i != ""]
    known = registered()
    unknown = [i for i in items if isinstance(i, str) and i != "all" and ":" not in i and i not in known]
    if unknown or not items:
        raise VerifyError(
            f"unknown check(s) {', '.join(unknown) or '(none)'}; known: {', '.join(known)}, all, "
            "or package.module:Class"
        )
    wanted: list[Check] = []
    for item in items:
        if item == "all":
            wanted += [check for check in map(get_check, known) if check.in_all]
        else:
            wanted.append(item if isinstance(item, Check) else get_check(item))
    rank = {name: k for k, name in enumerate(BUILTIN)}

    def place(check: Check) -> tuple[int, int]:
        if check.name not in rank:
            return 1, 0  # sorted() is stable: plugins keep their given order
        return (2 if check.name in LAST else 0), rank[check.name]

    return sorted({c.name: c for c in wanted}.values(), key=place)


def _loadable() -> list[type[Check]]:
    """Every registered check class; an entry point that cannot load is skipped here (and refused
    with its error when it is asked for), so one broken plugin never breaks ``--help``."""
    classes = []
    for name, target in registered().items():
        try:
            classes.append(_load(target, name))
        except VerifyError as err:
            log.warning("%s", err)
    return classes


def all_thresholds(checks: list[Check] | None = None) -> dict[str, Threshold]:
    """Thresholds by name of ``checks`` (default: every registered one); one name, one declaration."""
    classes = [type(c) for c in checks] if checks is not None else _loadable()
    out: dict[str, Threshold] = {}
    for cls in classes:
        for t in cls.thresholds:
            if out.setdefault(t.name, t) != t:
                raise VerifyError(f"check {cls.name!r} redeclares threshold {t.name!r} differently")
    return out


__all__ = [
    "BUILTIN",
    "Check",
    "Context",
    "Section",
    "Threshold",
    "VerifyError",
    "all_thresholds",
    "get_check",
    "registered",
    "resolve_checks",
]
