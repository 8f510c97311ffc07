"""Training recipes: the ``harness train`` options that work for one problem and policy family.

A recipe is a TOML file, written by ``harness tune`` (or by hand) and read by
``harness train --recipe FILE|NAME``::

    problem = "cartpole"          # what it is for: train refuses it for another problem
    family = "rmpc-balanced"      # a policy kind and objective (FAMILIES)

    [train]                       # harness train options, by their long names
    arch = "small"
    lr = 0.003
    imitation-iterations = 1000

    [imitation]                   # the warm start's dataset: how to build it (build-dataset options)
    samples = 400
    seed = 11
    horizons = "1-20"

    [found]                       # how it was found (shown, never used): trials, budget, e_N, ...

A recipe is data, so it names option values only: never a file to read, a path to write, a
sampler, a problem's code or anything to import. Its ``[train]`` keys are checked against
:data:`RECIPE_OPTIONS`, and their values by the command's own option types. Options given on
the command line win over the recipe's. Shipped recipes live beside this module, in
``recipes/PROBLEM-FAMILY.toml``, and load by that name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harness.policies.base import PolicyError

from harness.io import InputError, read_text, shipped_file

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

#: the learned policy families: name -> ``harness train`` options (the kind and its objective)
FAMILIES: dict[str, dict[str, str]] = {
    "rmpc-balanced": {"policy": "rmpc", "objective": "balanced"},
    "rmpc-paper": {"policy": "rmpc", "objective": "paper"},
    "stepmlp": {"policy": "stepmlp", "objective": "balanced"},
    "mlp": {"policy": "mlp", "objective": "paper"},
}


def family_options(family: str, n_max: int) -> dict[str, str]:
    """``harness train`` options of a family at a problem's ``N_max``: the kind, its objective and the
    horizon (the mlp bank: one network per N = 1..N_max)."""
    options = FAMILIES[family]
    return {**options, "horizon": f"1-{n_max}" if options["policy"] == "mlp" else str(n_max)}


#: the ``harness train`` options a recipe may set (no paths, no sampler, no problem code)
RECIPE_OPTIONS = (
    "horizon",
    "arch",
    "balanced-fraction",
    "constraint-penalty",
    "constraint-method",
    "constraint-margin",
    "lr",
    "lr-schedule",
    "warmup",
    "batch",
    "iterations",
    "grad-clip",
    "imitation-iterations",
    "imitation-weight",
    "imitation-tails",
    "imitation-loss",
    "imitation-sobolev",
)
#: the recipe options that are true or false
FLAGS = ("imitation-tails",)
#: the recipe options that are whole numbers (a float would be cut silently by the option's type)
INTEGERS = ("batch", "iterations", "warmup", "imitation-iterations")
#: the ``harness build-dataset`` options of a recipe's ``[imitation]`` table, and their types
IMITATION_OPTIONS: dict[str, type] = {"samples": int, "seed": int, "horizons": str}
#: shipped recipes
RECIPES = Path(__file__).parent / "recipes"


@dataclass(frozen=True)
class Recipe:
    problem: str
    family: str
    #: ``harness train`` options by long name (dashes), the family's kind and objective included
    train: dict[str, Any]
    #: ``harness build-dataset`` options of the warm start's dataset (empty: none)
    imitation: dict[str, Any] = field(default_factory=dict)
    found: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    @property
    def warm_start(self) -> bool:
        """Whether training with it needs an imitation dataset."""
        return bool(self.train.get("imitation-iterations") or self.train.get("imitation-weight"))

    def dataset_args(self, problem: str, out: str) -> list[str]:
        """``harness build-dataset`` arguments of the warm start's dataset."""
        args = ["build-dataset", "--problem", problem, "--out", out]
        for key, value in self.imitation.items():
            args += [f"--{key}", str(value)]
        return args


def recipe_path(source: str | Path) -> Path:
    """``source`` as a file: a path, or a shipped recipe's name (:func:`~harness.io.shipped_file`)."""
    return shipped_file(source, RECIPES)


def shipped() -> list[str]:
    """The names of the shipped recipes."""
    return sorted(p.stem for p in RECIPES.glob("*.toml"))


def load_recipe(source: str | Path) -> Recipe:
    """A checked recipe (:class:`PolicyError` with one line on what is wrong)."""
    path = recipe_path(source)
    try:
        data = tomllib.loads(read_text(path))
    except InputError as err:
        names = ", ".join(shipped()) or "none"
        raise PolicyError(f"cannot read recipe {source} ({err}); shipped recipes: {names}") from None
    except (tomllib.TOMLDecodeError, RecursionError) as err:
        raise PolicyError(f"recipe {source} is not valid TOML: {err}") from None
    return parse_recipe(data, str(path))


def parse_recipe(data: dict[str, Any], source: str) -> Recipe:
    """:func:`load_recipe`'s checks on parsed TOML."""
    unknown = sorted(set(data) - {"problem", "family", "train", "imitation", "found"})
    if unknown:
        raise PolicyError(f"recipe {source}: unknown key(s) {', '.join(unknown)}")
    problem, family = data.get("problem"), data.get("family")
    if not isinstance(problem, str) or not problem.isidentifier():
        raise PolicyError(f"recipe {source}: problem must be a registered problem's name, got {problem!r}")
    if family not in FAMILIES:
        raise PolicyError(f"recipe {source}: family must be one of {', '.join(FAMILIES)}, got {family!r}")
    train, imitation, found = (data.get(k, {}) for k in ("train", "imitation", "found"))
    for name, table in (("train", train), ("imitation", imitation), ("found", found)):
        if not isinstance(table, dict):
            raise PolicyError(f"recipe {source}: [{name}] must be a table")
    if bad := sorted(set(train) - set(RECIPE_OPTIONS)):
        raise PolicyError(
            f"recipe {source}: [train] may not set {', '.join(bad)}; "
            f"a recipe sets {', '.join(RECIPE_OPTIONS)}"
        )
    for key, value in train.items():
        if not isinstance(value, int | float | str) or (isinstance(value, bool) and key not in FLAGS):
            raise PolicyError(f"recipe {source}: [train] {key} must be a number or a string, got {value!r}")
        if key in INTEGERS and (isinstance(value, bool) or not isinstance(value, int)):
            raise PolicyError(f"recipe {source}: [train] {key} must be a whole number, got {value!r}")
    for key, value in found.items():
        if not isinstance(value, int | float | str):
            raise PolicyError(f"recipe {source}: [found] {key} must be a number, a string or a boolean")
    for key, value in imitation.items():
        kind = IMITATION_OPTIONS.get(key)
        if kind is None:
            known = ", ".join(IMITATION_OPTIONS)
            raise PolicyError(f"recipe {source}: [imitation] sets {known}, not {key!r}")
        if isinstance(value, bool) or not isinstance(value, kind) or (kind is int and value < 0):
            raise PolicyError(f"recipe {source}: [imitation] {key} must be a {kind.__name__}, got {value!r}")
    recipe = Recipe(problem, family, {**FAMILIES[family], **train}, dict(imitation), dict(found), source)
    if recipe.warm_start and "samples" not in imitation:
        raise PolicyError(f"recipe {source}: its warm start needs [imitation] samples (the dataset's size)")
    return recipe


def dump_recipe(recipe: Recipe) -> str:
    """The TOML text of a recipe (what ``harness tune`` writes), checked as :func:`load_recipe` checks
    a file: its options come from a study's journal, a data file, so a key or value that file was
    given (a TOML line break in a key, an option a recipe may not set) is refused, not written."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)  # JSON's string escapes are TOML's (control characters included)
        return repr(v) if isinstance(v, float) else str(v)

    lines = [f"problem = {value(recipe.problem)}", f"family = {value(recipe.family)}", "", "[train]"]
    lines += [f"{k} = {value(v)}" for k, v in recipe.train.items() if k not in FAMILIES[recipe.family]]
    for name in ("imitation", "found"):
        table = getattr(recipe, name)
        if table:
            lines += ["", f"[{name}]", *(f"{k} = {value(v)}" for k, v in table.items())]
    text = "\n".join(lines) + "\n"
    bare = [
        k
        for t in (recipe.train, recipe.imitation, recipe.found)
        for k in t
        if not str(k).replace("-", "_").isidentifier()
    ]
    if bare:
        raise PolicyError(f"recipe of {recipe.problem}: a key is not a name: {bare[0]!r}")
    try:
        parse_recipe(tomllib.loads(text), "the recipe written")
    except tomllib.TOMLDecodeError as err:
        raise PolicyError(f"recipe of {recipe.problem} is not valid TOML: {err}") from None
    return text
