"""Import direction: each layer imports only the layers below it, no modules import each other in a
circle, and only the command-line layer may use click (or ``harness.cliutil``).

The sources are parsed with ``ast``, not imported, so an optional dependency or a slow
import cannot hide an offender.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("harness", "solvers", "policies")
#: the command-line layer: the only modules allowed to import click or harness.cliutil
CLI_LAYER = ("harness/cli.py", "harness/cliutil.py", "harness/commands/")
#: the timing suite shipped in the package is a test suite: it may drive the CLI as a user does
SHIPPED_TESTS = ("harness/timing/benchmarks/",)
FORBIDDEN = ("click", "harness.cliutil")


def module_name(path: Path) -> str:
    """The import name of a source file: ``solvers/`` and ``policies/`` are ``harness.solvers`` and
    ``harness.policies``."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    if parts[0] in ("solvers", "policies"):
        parts = ("harness", *parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module an import statement in ``source`` names, relative imports resolved.

    ``from a import b`` yields ``a`` and ``a.b`` (``b`` may be a submodule).
    """
    package = module if is_package else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            names.add(origin)
            names.update(f"{origin}.{alias.name}" for alias in node.names)
    return names


def forbidden_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    found = imported_modules(source, module, is_package)
    return sorted(n for n in found if any(n == f or n.startswith(f + ".") for f in FORBIDDEN))


@pytest.mark.parametrize(
    "source",
    [
        "import click",
        "import click.testing",
        "import click as c",
        "from click import echo",
        "from click.testing import CliRunner",
        "import harness.cliutil",
        "from harness.cliutil import BadInput",
        "from harness import cliutil",
        "from harness import ops, cliutil as cu",
        "from . import cliutil",
        "from .cliutil import BadInput",
        "def f():\n    import click\n",
    ],
)
def test_every_import_form_is_caught(source):
    assert forbidden_imports(source, "harness.plants"), source


@pytest.mark.parametrize(
    "source", ["import clickhouse", "from harness import ops", "from .checks import cli"]
)
def test_similar_names_are_not_flagged(source):
    assert not forbidden_imports(source, "harness.plants"), source


def test_only_the_cli_layer_imports_click():
    offenders = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(CLI_LAYER + SHIPPED_TESTS):
                continue
            bad = forbidden_imports(path.read_text(), module_name(path), path.name == "__init__.py")
            if bad:
                offenders.append(f"{rel}: {', '.join(bad)}")
    assert not offenders, "outside the CLI layer, these import click or harness.cliutil:\n" + "\n".join(
        offenders
    )


#: the layers, bottom to top, by source path prefix (the longest prefix decides); a module may import
#: only its own layer and those below (README, Architecture)
LAYERS = {
    "core": (
        "harness/ops.py", "harness/errors.py", "harness/io.py", "harness/stats.py", "harness/metrics.py",
        "harness/progress.py", "harness/ranges.py", "harness/machine.py", "harness/silence.py",
        "harness/thresholds.py", "harness/deprecated.py",
    ),
    "problems": ("harness/problems/",),
    "solvers": ("solvers/",),
    "data": ("harness/dataset/", "harness/sampling.py", "harness/plants.py", "harness/parallel.py"),
    "policies": ("policies/",),
    "verification": (
        "harness/checks/", "harness/simulation.py", "harness/verification.py", "harness/report.py",
        "harness/mpc_cache.py",
    ),
    "timing": ("harness/timing/",),
    "experiments": ("harness/experiments/",),
    # the face: the command line, the lazy front door (harness/__init__) and the shipped benchmarks,
    # which drive the library as a user does
    "face": ("harness/__init__.py", "harness/__main__.py", *CLI_LAYER, "harness/timing/benchmarks/"),
}  # fmt: skip
RANK = {name: i for i, name in enumerate(LAYERS)}


def layer_of(rel: str) -> str:
    """The layer of a source path: the one with the longest matching prefix."""
    matches = [(len(pre), name) for name, pres in LAYERS.items() for pre in pres if rel.startswith(pre)]
    assert matches, f"{rel} is in no layer: add it to LAYERS"
    return max(matches)[1]


def sources() -> dict[str, Path]:
    """Every module of the three packages, by dotted name."""
    return {
        module_name(path): path for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))
    }


def dependencies(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (``from a import b`` counts ``a.b`` when that is a
    module, else ``a``), lazy and TYPE_CHECKING imports included: a circle through them is a circle."""
    graph = {}
    for name, path in modules.items():
        mine = imported_modules(path.read_text(), name, path.name == "__init__.py") & set(modules)
        # ``from a import b`` names ``a`` and ``a.b``: when ``a.b`` is a module, ``a`` is not a dependency
        graph[name] = {m for m in mine if m != name and not any(e.startswith(m + ".") for e in mine)}
    return graph


def layer_violations(graph: dict[str, set[str]], modules: dict[str, Path]) -> list[str]:
    def layer(m: str) -> str:
        return layer_of(modules[m].relative_to(ROOT).as_posix())

    return sorted(
        f"{m} ({layer(m)}) imports {d} ({layer(d)})"
        for m, deps in graph.items()
        for d in deps
        if RANK[layer(d)] > RANK[layer(m)]
    )


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                found.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_module_imports_a_higher_layer():
    modules = sources()
    bad = layer_violations(dependencies(modules), modules)
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_no_import_circles():
    found = circles(dependencies(sources()))
    assert not found, "modules that import each other in a circle:\n" + "\n".join(map(" <-> ".join, found))


def test_the_layer_and_circle_checks_catch_a_planted_offender():
    """Positive controls: a problem importing a solver, and two modules importing each other."""
    y = "harness.solvers.y"
    modules = {"harness.problems.x": ROOT / "harness/problems/x.py", y: ROOT / "solvers/y.py"}
    graph = {"harness.problems.x": {y}, y: {"harness.problems.x"}}
    assert layer_violations(graph, modules) == [f"harness.problems.x (problems) imports {y} (solvers)"]
    assert circles(graph) == [["harness.problems.x", y]]
    assert circles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_the_deprecated_names_are_the_same_modules_and_say_so():
    """``import solvers`` / ``policies`` still works (from a checkout, as here, and through the shims
    a wheel ships), gives the very modules of ``harness.solvers`` / ``harness.policies`` (one
    registry, one class) and warns; a fresh process, so the warning is not already spent."""
    import subprocess
    import sys

    code = (
        "import warnings; warnings.simplefilter('error')\n"
        "import harness.solvers, harness.policies.base as base\n"
        "try:\n    import solvers\nexcept DeprecationWarning as w:\n    print('warned', w)\n"
        "warnings.simplefilter('ignore')\n"
        "import solvers, solvers.casadi_nlp, policies.base\n"
        "assert solvers is harness.solvers and policies.base is base\n"
        "assert solvers.casadi_nlp.__spec__.name == 'harness.solvers.casadi_nlp'\n"
        "print('same')\n"
    )
    for where in (ROOT, ROOT / "compat"):  # the checkout's folder, then the shim a wheel installs
        out = subprocess.run([sys.executable, "-c", code], cwd=where, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert "warned the import name 'solvers' is deprecated" in out.stdout and "same" in out.stdout


def test_every_package_folder_is_installed():
    """pyproject lists the packages (two of them from other folders): a new subpackage not listed
    would be missing from the wheel."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {module_name(p) for package in PACKAGES for p in (ROOT / package).rglob("__init__.py")}
    assert found - listed == set(), "add these to [tool.setuptools] packages"
