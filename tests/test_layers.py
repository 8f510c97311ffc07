"""Import direction: only the command-line layer may use click (or ``harness.cliutil``).

The sources are parsed with ``ast``, not imported, so an optional dependency or a slow
import cannot hide an offender.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("harness", "solvers", "policies")
#: the command-line layer: the only modules allowed to import click or harness.cliutil
CLI_LAYER = ("harness/cli.py", "harness/cliutil.py", "harness/commands/", "harness/readme.py")
#: the timing suite shipped in the package is a test suite: it may drive the CLI as a user does
SHIPPED_TESTS = ("harness/benchmarks/",)
FORBIDDEN = ("click", "harness.cliutil")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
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
