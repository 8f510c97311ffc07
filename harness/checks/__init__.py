"""Verify checks, found the way problems and policies are: built-ins, the ``harness.checks``
entry point group, or an import path (``--checks mypkg.mycheck:MyCheck``).

Each check is one module with a :class:`~harness.checks.base.Check` subclass; adding a check is
adding that file (and, to ship it in a package, one entry point). A name is one check: an entry
point or an import path that takes a built-in's (or another registered check's) name, or two
different checks under one name in a run, is refused with one line, never a silent replacement.
"""

from __future__ import annotations

import importlib
import logging
import re
from importlib import metadata

from harness.checks.base import NEEDS, Check, Context, Section, Threshold, VerifyError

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
#: a check's name: a report key, a table heading and part of file names
NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
log = logging.getLogger(__name__)


def _load(target: str, what: str) -> type[Check]:
    """The Check class at ``module:Class``; every failure to import it (a syntax error, an exception
    at import, an empty name) is one :class:`VerifyError` line, as is a class that breaks the contract."""
    module, _, attr = target.partition(":")
    if not module or not attr:
        raise VerifyError(f"cannot import check {what!r}: an import path is package.module:Class")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except Exception as err:  # a plugin's module runs its own code: any failure is its, not ours
        detail = " ".join(str(err).split()) or type(err).__name__
        raise VerifyError(f"cannot import check {what!r}: {type(err).__name__}: {detail}") from None
    return _contract(cls, what)


def _contract(cls: object, what: str) -> type[Check]:
    """``cls`` if it is a Check class with a usable name, needs and thresholds, else VerifyError."""
    if not (isinstance(cls, type) and issubclass(cls, Check) and isinstance(getattr(cls, "name", None), str)):
        raise VerifyError(f"{what!r} is not a harness Check class (subclass harness.checks.base.Check)")
    if not NAME.fullmatch(cls.name) or cls.name == "all":
        raise VerifyError(f"check {what!r} is named {cls.name!r}: use letters, digits and _ (not 'all')")
    needs, thresholds = cls.needs, cls.thresholds
    if not (isinstance(needs, (set, frozenset)) and needs <= NEEDS):
        raise VerifyError(f"check {cls.name!r} needs {needs!r}: a set of {', '.join(sorted(NEEDS))}")
    if not (isinstance(thresholds, (tuple, list)) and all(isinstance(t, Threshold) for t in thresholds)):
        raise VerifyError(f"check {cls.name!r}: thresholds must be a tuple of harness Threshold")
    return cls


def _registry() -> tuple[dict[str, str], list[str]]:
    """Built-ins and the entry point group's checks, name -> "module:Class", and every name clash: an
    entry point may not take a built-in's name, nor two entry points one name (the same target twice,
    one distribution seen twice on the path, is no clash)."""
    found, clashes = dict(BUILTIN), []
    for ep in metadata.entry_points(group="harness.checks"):
        if ep.name not in found:
            found[ep.name] = ep.value
        elif found[ep.name] != ep.value:
            owner = "the built-in check" if ep.name in BUILTIN else "the entry point"
            clashes.append(
                f"check name {ep.name!r} of entry point {ep.value} is taken by {owner} {found[ep.name]}; "
                "check names are unique: uninstall or rename one"
            )
    return found, clashes


def registered() -> dict[str, str]:
    """Built-in checks and the entry point group's, name -> "module:Class" (a clashing entry point is
    left out here; :func:`get_check` and :func:`resolve_checks` refuse to run while it is installed)."""
    return _registry()[0]


def _refuse_clashes() -> dict[str, str]:
    found, clashes = _registry()
    if clashes:
        raise VerifyError(clashes[0])
    return found


def _check_class(item: str, known: dict[str, str]) -> type[Check]:
    """The class of a registered name or import path; its ``name`` must be its own: a registered
    check named as another, or an import path named as a registered check, is a clash."""
    if item in known:
        cls = _load(known[item], item)
        if cls.name != item:
            raise VerifyError(
                f"check {item!r} ({known[item]}) is named {cls.name!r}; a check must carry the name it "
                "is registered under"
            )
        return cls
    if ":" not in item:
        raise VerifyError(f"unknown check(s) {item}; known: {', '.join(known)}, all, or package.module:Class")
    return _unique(_load(item, item), item, known)


def _unique(cls: type[Check], item: str, known: dict[str, str]) -> type[Check]:
    """``cls`` unless it takes a registered check's name without being that check."""
    if cls.name in known and _load(known[cls.name], cls.name) is not cls:
        owner = "built-in" if cls.name in BUILTIN else "registered"
        raise VerifyError(
            f"check {item} is named {cls.name!r}, the name of the {owner} check {known[cls.name]}; "
            "check names are unique"
        )
    return cls


def _instance(cls: type[Check], what: str) -> Check:
    try:
        return cls()
    except Exception as err:  # a plugin's constructor is its own code
        raise VerifyError(f"cannot create check {what!r}: {type(err).__name__}: {err}") from None


def get_check(name: str) -> Check:
    """A check by registered name or by import path ``package.module:Class``."""
    return _instance(_check_class(name, _refuse_clashes()), name)


def resolve_checks(text: str | list) -> list[Check]:
    """``"all"`` (every check with ``in_all``), names, import paths or Check instances -> report order:
    the built-ins in :data:`BUILTIN` order, then plugins as given, then :data:`LAST`. One name, one
    check: two different classes under one name are refused, whoever wrote them."""
    items = [
        i.strip() if isinstance(i, str) else i for i in (text.split(",") if isinstance(text, str) else text)
    ]
    items = [i for i in items if i != ""]
    known = _refuse_clashes()
    unknown = [i for i in items if isinstance(i, str) and i != "all" and ":" not in i and i not in known]
    if unknown or not items:
        raise VerifyError(
            f"unknown check(s) {', '.join(unknown) or '(none)'}; known: {', '.join(known)}, all, "
            "or package.module:Class"
        )
    wanted: list[Check] = []
    for item in items:
        if item == "all":
            classes = [_check_class(name, known) for name in known]
            wanted += [_instance(cls, cls.name) for cls in classes if cls.in_all]
        elif isinstance(item, Check):
            what = type(item).__qualname__
            _unique(_contract(type(item), what), what, known)
            wanted.append(item)
        elif isinstance(item, str):
            wanted.append(_instance(_check_class(item, known), item))
        else:
            raise VerifyError(f"a check is a name, package.module:Class or a Check, got {item!r}")
    by_name: dict[str, Check] = {}
    for check in wanted:
        other = by_name.setdefault(check.name, check)
        if type(other) is not type(check):
            raise VerifyError(
                f"two checks are named {check.name!r} ({type(other).__module__}:{type(other).__qualname__} "
                f"and {type(check).__module__}:{type(check).__qualname__}); check names are unique"
            )
    rank = {name: k for k, name in enumerate(BUILTIN)}

    def place(check: Check) -> tuple[int, int]:
        if check.name not in rank:
            return 1, 0  # sorted() is stable: plugins keep their given order
        return (2 if check.name in LAST else 0), rank[check.name]

    return sorted(by_name.values(), key=place)


def _loadable() -> list[type[Check]]:
    """Every registered check class; an entry point that cannot load is skipped here with a warning,
    one that clashes silently (both are refused with their error when verify runs), so one broken
    plugin never breaks ``--help``."""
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
