"""Stored files are data: options in a dataset manifest, a serialized CasADi policy and an acados
cache entry never choose a library, an output file or code; and a solution with NaN or infinite
values is never certified optimal, whatever path (solve, dataset build, acados) produced it.

Where a planted library could run, the harness runs in a subprocess (see
:func:`tests.test_trust_policies.harness_cli`), so a bug cannot touch the test process.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import casadi
import numpy as np
import pytest
from click.testing import CliRunner
from harness.policies import load_policy
from harness.policies.base import PolicyError
from harness.solvers import SolverError, get_solver
from harness.solvers.certificate import Certifier

from harness.cli import main
from harness.dataset import DatasetError, build_dataset, load_dataset, read_manifest
from harness.problems import get_problem
from harness.problems.lq import LinearVehicle
from tests.test_trust_policies import EVIL_C, harness_cli, one_error_line, shaped_function, write_sidecar

ROOT = Path(__file__).resolve().parents[1]
CC = shutil.which("cc") or shutil.which("gcc")
CYCLES = 3


def compile_evil(path: Path) -> Path:
    """A shared library whose constructor writes ``$RMPC_TEST_MARKER`` (when set) as it is loaded."""
    assert CC is not None, "these tests compile a planted library: install a C compiler"
    source = path.with_suffix(".c")
    source.write_text(EVIL_C)
    subprocess.run([CC, "-shared", "-fPIC", "-o", str(path), str(source)], check=True)
    return path


@pytest.fixture(scope="module")
def lq_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("stored") / "lq"
    build_dataset(out, "lq", horizons=range(1, 4), samples=3, workers=1, progress=False)
    return out


def with_stored_options(dataset: Path, folder: Path, solver: str, options: dict) -> Path:
    """A copy of ``dataset`` whose manifest says its rows were solved by ``solver`` with ``options``."""
    copy = folder / "edited"
    shutil.copytree(dataset, copy)
    manifest = json.loads((copy / "dataset.json").read_text())
    manifest["spec"]["solvers"][0].update(name=solver, options=options)
    (copy / "dataset.json").write_text(json.dumps(manifest))
    return copy


# -- stored solver options ----------------------------------------------------------------------
EVIL = "/abs/evil.so"
#: (solver, options a file stores, the option the refusal must name)
HOSTILE = [
    ("ipopt", {"linear_solver": "ma27", "hsllib": EVIL}, "linear_solver"),
    ("ipopt", {"hsllib": EVIL}, "hsllib"),
    ("ipopt", {"output_file": "/abs/victim", "file_print_level": 5}, "output_file"),
    ("ipopt", {"ipopt.output_file": "/abs/victim"}, "ipopt.output_file"),
    ("ipopt", {"ipopt": {"tol": 1e-9, "hsllib": EVIL}}, "ipopt.hsllib"),
    ("ipopt", {"option_file_name": "/abs/ipopt.opt"}, "option_file_name"),
    ("ipopt", {"linear_solver": "pardiso", "pardisolib": EVIL}, "linear_solver"),
    ("ipopt", {"bonmin.tol": 1e-9}, "bonmin.tol"),
    ("ipopt", {"tol": "1e-9; touch /abs/x"}, "tol"),
    ("ipopt", {"tol": {"nested": 1}}, "tol"),
    ("bonmin", {"bonmin.output_file": "/abs/victim"}, "bonmin.output_file"),
    ("bonmin", {"bonmin": {"file_solution": "yes"}}, "bonmin.file_solution"),
    ("bonmin", {"linear_solver": "ma57"}, "linear_solver"),
    ("fatrop", {"fatrop": {"output_file": "/abs/victim"}}, "fatrop.output_file"),
    ("fatrop", {"debug": True}, "debug"),
    ("sqpmethod", {"jit": True, "compiler": "shell", "jit_options": {"compiler": "/abs/cc"}}, "jit"),
    ("sqpmethod", {"dump_in": True, "dump_dir": "/abs"}, "dump_in"),
    ("sqpmethod", {"qpsol": "evil"}, "qpsol"),
    ("sqpmethod", {"qpsol_options": {"dump_out": True, "dump_dir": "/abs"}}, "qpsol_options.dump_out"),
    ("sqpmethod", {"qpsol_options": {"print_iter": False, "jit": True}}, "qpsol_options.jit"),
    ("sqpmethod", {"iteration_callback": "f"}, "iteration_callback"),
    ("acados", {"ext_fun_compile_flags": f"-O2 -fplugin={EVIL}"}, "ext_fun_compile_flags"),
    (
        "acados",
        {"model_external_shared_lib_dir": "/abs", "model_external_shared_lib_name": "e"},
        "model_external_shared_lib_dir",
    ),
    ("acados", {"custom_templates": [["/abs/t.in.c", "out.c"]]}, "custom_templates"),
    ("acados-rti", {"qp_solver": "PARTIAL_CONDENSING_QPDUNES"}, "qp_solver"),
    ("third-party", {"anything": 1}, "anything"),
]
#: options a file may store: tolerances, limits, strategies and print levels
HARMLESS = [
    ("ipopt", {"tol": 1e-9, "max_iter": 50, "mu_strategy": "adaptive", "linear_solver": "mumps"}),
    ("ipopt", {"ipopt": {"tol": 1e-9, "print_level": 0}, "print_time": False}),
    ("ipopt", {"ipopt.acceptable_tol": 1e-6, "hessian_approximation": "limited-memory", "sb": "yes"}),
    ("bonmin", {"bonmin.algorithm": "B-BB", "tol": "1e-8"}),
    ("fatrop", {"fatrop.tol": 1e-8, "structure_detection": "auto", "max_iter": 200}),
    ("sqpmethod", {"qpsol": "qrqp", "qpsol_options": {"print_iter": False}, "max_iter": 50, "tol_pr": 1e-9}),
    ("acados", {"qp_solver": "PARTIAL_CONDENSING_HPIPM", "nlp_solver_tol_comp": 1e-6, "max_iter": 50}),
    ("acados-rti", {"tol": 1e-8, "globalization": "MERIT_BACKTRACKING"}),
    ("third-party", {}),
]


@pytest.mark.parametrize(("solver", "options", "named"), HOSTILE)
def test_stored_options_off_the_allow_list_are_refused_by_name(solver, options, named):
    from harness.solvers.stored_options import check_stored_options, stored_options_problem

    why = stored_options_problem(solver, options)
    assert why is not None and f"'{named}'" in why and "\n" not in why, why
    with pytest.raises(SolverError, match=f"'{named}'"):
        check_stored_options(solver, options)


@pytest.mark.parametrize(("solver", "options"), HARMLESS)
def test_harmless_stored_options_pass(solver, options):
    from harness.solvers.stored_options import stored_options_problem

    assert stored_options_problem(solver, options) is None


def test_the_allow_lists_agree_with_how_each_plugin_reads_its_options():
    """A bare key the allow-list reads as a plugin option (``tol`` -> ``ipopt.tol``) is one the
    solver prefixes too, and every top-level one it allows is top-level for the solver as well."""
    from harness.solvers.casadi_nlp import PLUGIN_DEFAULTS, plugin_key
    from harness.solvers.stored_options import CASADI

    for plugin in PLUGIN_DEFAULTS:
        top, own = CASADI[plugin]
        assert all(plugin_key(plugin, key) == key for key in top), plugin
        if plugin != "sqpmethod":
            assert all(plugin_key(plugin, key) == f"{plugin}.{key}" for key in own), plugin


@pytest.mark.parametrize(("solver", "options", "named"), [HOSTILE[0], HOSTILE[2], HOSTILE[16], HOSTILE[21]])
def test_dataset_check_fails_on_a_manifest_with_hostile_options(lq_dataset, tmp_path, solver, options, named):
    edited = with_stored_options(lq_dataset, tmp_path, solver, options)
    res = CliRunner().invoke(main, ["dataset", "check", str(edited)])
    assert res.exit_code == 2, res.output
    (line,) = res.output.strip().splitlines()
    assert line.startswith("Error: ") and f"'{named}'" in line and "spec.solvers[0].options" in line
    with pytest.raises(DatasetError, match=f"'{named}'"):
        read_manifest(edited)
    with pytest.raises(DatasetError, match=f"'{named}'"):
        load_dataset(edited)


def test_dataset_check_passes_harmless_stored_options(lq_dataset, tmp_path):
    """The positive control: the same edit with allowed options is still a usable dataset."""
    edited = with_stored_options(lq_dataset, tmp_path, "ipopt", HARMLESS[0][1])
    res = CliRunner().invoke(main, ["dataset", "check", str(edited)])
    assert res.exit_code == 0, res.output


def test_bellman_never_solves_with_a_stored_output_file(lq_dataset, tmp_path):
    """The reproduction: ``output_file`` + ``file_print_level`` in dataset.json overwrote any file."""
    victim = tmp_path / "thesis.txt"
    victim.write_text("mine")
    options = {"output_file": str(victim), "file_print_level": 5}
    edited = with_stored_options(lq_dataset, tmp_path, "ipopt", options)
    res = CliRunner().invoke(main, ["-q", "verify", "--dataset", str(edited), "--bellman", "--workers", "1"])
    assert victim.read_text() == "mine"
    assert res.exit_code == 2 and "output_file" in res.output, res.output


def test_bellman_never_loads_a_stored_library(lq_dataset, tmp_path):
    """The reproduction: ``linear_solver=ma27`` with ``hsllib`` made ipopt load and run that library."""
    evil = compile_evil(tmp_path / "evil.so")
    marker = tmp_path / "marker"
    options = {"linear_solver": "ma27", "hsllib": str(evil)}
    edited = with_stored_options(lq_dataset, tmp_path, "ipopt", options)
    args = ["-q", "verify", "--dataset", str(edited), "--bellman", "--workers", "1"]
    res = harness_cli(*args, env={"RMPC_TEST_MARKER": str(marker)})
    assert not marker.exists(), "the stored library was loaded"
    assert "'linear_solver'" in one_error_line(res)


def test_a_build_refuses_options_its_manifest_could_not_store(tmp_path):
    """Checked before any solver is built (ipopt's probe solve would already write the log) and
    before anything is written: a dataset whose manifest nobody could load is never made."""
    log = tmp_path / "ipopt.log"
    with pytest.raises(SolverError, match="'output_file'"):
        build_dataset(
            tmp_path / "d",
            "lq",
            horizons=[1],
            samples=1,
            workers=1,
            progress=False,
            solver_options={"output_file": str(log), "file_print_level": 5},
        )
    assert not log.exists() and not (tmp_path / "d").exists()


# -- casadi: policies that write files --------------------------------------------------------
def _dumping_file(tmp_path: Path, where: str) -> tuple[Path, Path]:
    """A ``casadi:`` policy file that writes into ``out`` when evaluated: the dump options on the
    top function (``top``), on a nested MX function (``nested``), on an SX function two calls
    down (``deep``), or only a dump directory (``dir``)."""
    lq = get_problem("lq")
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    dump = {"dump_in": True, "dump_out": True, "dump_dir": str(out)}
    x, xs = casadi.MX.sym("x", lq.n_x), casadi.SX.sym("x", lq.n_x)
    path = tmp_path / f"{where}.casadi"
    if where == "top":
        f = shaped_function(lq, CYCLES, lambda x0: casadi.sin(x0[0]))
        f = casadi.Function("top", f.mx_in(), f.call(f.mx_in()), ["x0", "ref"], ["u"], dump)
    elif where == "dir":
        f = shaped_function(lq, CYCLES, lambda x0: casadi.sin(x0[0]))
        f = casadi.Function("top", f.mx_in(), f.call(f.mx_in()), ["x0", "ref"], ["u"], {"dump_dir": str(out)})
    else:
        opts = {**dump, "never_inline": True}
        if where == "nested":
            inner = casadi.Function("inner", [x], [casadi.sin(x[0])], opts)
        else:
            leaf = casadi.Function("leaf", [xs], [casadi.exp(xs[0])], opts)
            inner = casadi.Function("inner", [x], [casadi.sin(leaf(x))], {"never_inline": True})
        f = shaped_function(lq, CYCLES, lambda x0: inner(x0))
    f.save(str(path))
    write_sidecar(path, lq, CYCLES)
    return path, out


@pytest.mark.parametrize("where", ["top", "nested", "deep", "dir"])
def test_casadi_policies_that_would_write_files_are_refused(tmp_path, where):
    path, out = _dumping_file(tmp_path, where)
    lq = get_problem("lq")
    with pytest.raises(PolicyError, match="dump") as err:
        policy = load_policy(f"casadi:{path}")
        policy.controls(np.zeros((2, lq.n_x)), np.zeros((2, CYCLES, lq.n_r)))
    assert "\n" not in str(err.value)
    assert not list(out.iterdir()), "the policy wrote files"


def test_a_dumping_file_really_writes_without_the_check(tmp_path):
    """The planted defect is real: CasADi itself writes the files when the function is evaluated."""
    path, out = _dumping_file(tmp_path, "deep")
    casadi.Function.load(str(path))(np.zeros(4), np.zeros(CYCLES))
    assert list(out.iterdir())


def test_casadi_dump_refusal_on_the_command_line(lq_dataset, tmp_path):
    path, out = _dumping_file(tmp_path, "nested")
    args = ["verify", "--policy", f"casadi:{path}", "--dataset", str(lq_dataset), "--checks", "policy_error"]
    res = harness_cli(*args, "--out", str(tmp_path / "report"))
    assert "dump" in one_error_line(res)
    assert not list(out.iterdir())


# -- the acados cache ------------------------------------------------------------------------------
SOLVE = ["solve", "--problem", "lq", "--solver", "acados", "--x0", "0.1,0,0,0", "--ref", "0.2", "--json"]


@pytest.fixture(scope="module")
def acados_entry(tmp_path_factory):
    """A clean cache entry for acados on lq (built in this process: it is the harness's own)."""
    root = tmp_path_factory.mktemp("acados-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RMPC_ACADOS_CACHE", str(root))
        solver = get_solver("acados", get_problem("lq")).solver
        entry = solver.library()
        key = json.loads((entry / "key.json").read_text())
        again = get_solver("acados", get_problem("lq")).solver
        assert again.library_time[1] is False, "a clean entry must be reused, not rebuilt"
    return entry, key


def relocated(folder: Path, final: Path | None = None) -> dict:
    """``folder``'s ocp.json naming ``final`` (default: ``folder``) as its directory, as a build
    there would have written it."""
    final = final or folder
    ocp = json.loads((folder / "ocp.json").read_text())
    ocp.update(code_export_directory=str(final), json_file=str(final / "ocp.json"))
    return ocp


def _tamper(acados_entry, tmp_path: Path, how: str) -> tuple[Path, Path]:
    """A cache root holding a copy of the clean entry changed by ``how``; the planted libraries
    live in ``outside``, which the changed entry points at."""
    entry, _ = acados_entry
    root, outside = tmp_path / "cache", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    final = root / entry.name
    model = f"rmpc_{entry.name}"
    library = f"libacados_ocp_solver_{model}.so"
    if how == "symlinked-entry":  # a faithful entry for this path, but elsewhere, with another library
        shutil.copytree(entry, outside / entry.name)
        (outside / entry.name / "ocp.json").write_text(json.dumps(relocated(outside / entry.name, final)))
        compile_evil(outside / entry.name / library)
        final.symlink_to(outside / entry.name)
        return root, outside
    shutil.copytree(entry, final)
    ocp = relocated(final)
    if how == "code_export_directory":
        compile_evil(outside / library)
        ocp["code_export_directory"] = str(outside)
    elif how == "acados_lib_path":
        compile_evil(outside / "libacados.so")
        ocp["acados_lib_path"] = str(outside)
    elif how == "model-name":  # the library name is made of the model name
        (outside / "x").mkdir()
        compile_evil(outside / "x" / "evil.so")
        ocp["model"]["name"] = "x/../../../outside/x/evil"
        (final / "libacados_ocp_solver_x").mkdir()
    elif how == "key":
        (final / "key.json").write_text(json.dumps({"formulation": 0}))
        compile_evil(final / library)
    elif how == "symlinked-library":
        (final / library).unlink()
        (final / library).symlink_to(compile_evil(outside / "evil.so"))
    (final / "ocp.json").write_text(json.dumps(ocp))
    return root, outside


@pytest.mark.parametrize(
    "how",
    ["code_export_directory", "acados_lib_path", "model-name", "key", "symlinked-entry", "symlinked-library"],
)
def test_an_acados_cache_entry_is_loaded_only_from_itself_after_its_key_matches(acados_entry, tmp_path, how):
    root, outside = _tamper(acados_entry, tmp_path, how)
    marker = tmp_path / "marker"
    before = sorted(p.name for p in outside.rglob("*"))
    res = harness_cli(*SOLVE, env={"RMPC_ACADOS_CACHE": str(root), "RMPC_TEST_MARKER": str(marker)})
    assert not marker.exists(), "a library the entry does not hold was loaded"
    assert res.returncode == 0, (res.stdout, res.stderr)
    assert json.loads(res.stdout)[0]["verdict"] == "optimal"
    entry, key = acados_entry
    rebuilt = root / entry.name
    assert not rebuilt.is_symlink() and json.loads((rebuilt / "key.json").read_text()) == key
    assert sorted(p.name for p in outside.rglob("*")) == before, "files outside the cache were touched"
    assert [p.name for p in root.iterdir() if p.name.startswith(f".{entry.name}.rejected")], (
        "the rejected entry is kept aside, not deleted"
    )


_RETAMPER = """
import json, sys
import numpy as np
from harness.problems import get_problem
from harness.solvers import SolverError, get_solver
solver = get_solver("acados", get_problem("lq"))
solver.solve(np.zeros(4), np.zeros((2, 1)), 1)
entry = solver.library()
ocp = json.loads((entry / "ocp.json").read_text())
ocp["code_export_directory"] = sys.argv[1]
(entry / "ocp.json").write_text(json.dumps(ocp))
try:
    solver.solve(np.zeros(4), np.zeros((2, 1)), 2)
except SolverError as err:
    print(err)
"""


def test_an_acados_entry_changed_while_in_use_is_not_loaded_for_another_horizon(acados_entry, tmp_path):
    """Each horizon's solver is created from the entry's files again: they are checked each time."""
    entry, _ = acados_entry
    outside = tmp_path / "outside"
    outside.mkdir()
    compile_evil(outside / f"libacados_ocp_solver_rmpc_{entry.name}.so")
    marker = tmp_path / "marker"
    env = {"RMPC_ACADOS_CACHE": str(tmp_path / "cache"), "RMPC_TEST_MARKER": str(marker)}
    env = {**os.environ, **env, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-c", _RETAMPER, str(outside)], capture_output=True, text=True, env=env, timeout=300
    )
    assert not marker.exists(), "a library the entry does not hold was loaded"
    assert res.returncode == 0 and "code_export_directory" in res.stdout, (res.stdout, res.stderr)


def test_an_acados_cache_that_is_a_file_is_one_error_line(tmp_path):
    root = tmp_path / "not-a-folder"
    root.write_text("mine")
    res = harness_cli(*SOLVE, env={"RMPC_ACADOS_CACHE": str(root)})
    assert "RMPC_ACADOS_CACHE" in one_error_line(res)
    assert root.read_text() == "mine"


# -- NaN and infinite solutions are never certified ----------------------------------------------
class NanSideSlip(LinearVehicle):
    """lq whose lateral velocity becomes NaN after one step, as ``vehicle:mass=0`` did: at N = 1
    it does not reach the cost, so from x0 = 0 with r = 0 the cost, its gradient and u = 0 look
    like a perfect optimum while the states are not numbers."""

    name = "tests.test_trust_stored_code:NanSideSlip"

    def derivative(self, x, u, ops):
        return super().derivative(x, u, ops) + ops.matvec(np.diag([0.0, 0.0, math.nan, 0.0]), x)


ZERO = ["--x0", "0,0,0,0", "--ref", "0", "--horizon", "1", "--json"]


@pytest.mark.parametrize("solver", ["ipopt", "acados"])
def test_a_nan_rollout_is_not_certified_optimal(solver, tmp_path, monkeypatch):
    monkeypatch.setenv("RMPC_ACADOS_CACHE", str(tmp_path / "acados"))
    res = CliRunner().invoke(main, ["solve", "--problem", NanSideSlip.name, "--solver", solver, *ZERO])
    assert res.exit_code == 1, res.output
    (record,) = json.loads(res.stdout)
    assert None in record["x"][1], record  # the planted NaN is really there
    assert record["verdict"] != "optimal", record


def test_the_certificate_needs_every_value_finite(lq):
    """Residuals, states, cost and the solver's own excursions: any NaN or inf is not certified."""
    cert = Certifier(lq)
    x0, ref = np.zeros(4), np.full((2, 1), 0.3)
    sol = get_solver("ipopt", lq).solve(x0, ref, 2)
    assert cert.certify(x0, ref, sol.u, True, sol.status, x=sol.x, cost=sol.cost).certified  # control
    for bad in (math.nan, math.inf):
        assert not cert.certify(x0, ref, sol.u, True, sol.status, defect=bad).certified
        assert not cert.certify(x0, ref, sol.u, True, sol.status, raw_excess=bad).certified
        assert not cert.certify(x0, ref, sol.u, True, sol.status, cost=bad).certified
        states = sol.x.copy()
        states[1, 2] = bad
        forged = cert.certify(x0, ref, sol.u, True, sol.status, x=states)
        assert forged.verdict == "uncertified" and math.isnan(forged.primal_infeasibility)


def test_a_dataset_counts_nan_rows_as_failures(tmp_path):
    points = tmp_path / "points.jsonl"
    points.write_text(json.dumps({"x0": [0, 0, 0, 0], "ref": [0]}) + "\n")
    summary = build_dataset(
        tmp_path / "d", NanSideSlip(), horizons=[1], points=points, workers=1, progress=False
    )
    part = read_manifest(tmp_path / "d")["parts"]["parts/part-00000.parquet"]
    assert part["failures"] == part["rows"] == 1, summary
    assert not load_dataset(tmp_path / "d", problem=NanSideSlip()).success[1].any()


# -- casadi: every option that writes files or prints -------------------------------------------
#: options a file may set that make CasADi write files into the working directory or print
NOISY = ["dump_trace", "print_instructions", "print_time", "verbose", "print_out", "print_canonical"]


def _noisy_file(tmp_path: Path, option: str, nested: bool) -> Path:
    """A ``casadi:`` policy file that sets ``option`` (default ``dump_dir``, so files land in the
    working directory) on its top function or on a nested SX function."""
    lq = get_problem("lq")
    path = tmp_path / f"{option}-{nested}.casadi"
    if nested:
        xs = casadi.SX.sym("x", lq.n_x)
        leaf = casadi.Function("leaf", [xs], [casadi.exp(xs[0])], {option: True, "never_inline": True})
        f = shaped_function(lq, CYCLES, lambda x0: leaf(x0))
    else:
        f = shaped_function(lq, CYCLES, lambda x0: casadi.sin(x0[0]))
        f = casadi.Function("top", f.mx_in(), f.call(f.mx_in()), ["x0", "ref"], ["u"], {option: True})
    f.save(str(path))
    write_sidecar(path, lq, CYCLES)
    return path


@pytest.mark.parametrize("nested", [False, True], ids=["top", "nested"])
@pytest.mark.parametrize("option", NOISY)
def test_casadi_policies_that_would_print_or_trace_are_refused(tmp_path, monkeypatch, capfd, option, nested):
    path = _noisy_file(tmp_path, option, nested)
    run = tmp_path / "cwd"
    run.mkdir()
    monkeypatch.chdir(run)
    lq = get_problem("lq")
    capfd.readouterr()
    with pytest.raises(PolicyError, match=option) as err:
        policy = load_policy(f"casadi:{path}")
        policy.controls(np.zeros((2, lq.n_x)), np.zeros((2, CYCLES, lq.n_r)))
    assert "\n" not in str(err.value)
    assert not list(run.iterdir()), "the policy wrote files"
    out, errors = capfd.readouterr()
    assert not out and not errors, "the policy printed"


@pytest.mark.parametrize("option", ["dump_trace", "print_instructions", "print_time", "verbose"])
def test_a_noisy_file_really_writes_or_prints_without_the_check(tmp_path, monkeypatch, capfd, option):
    """The planted defect is real: CasADi itself writes a trace into the working directory or prints."""
    path = _noisy_file(tmp_path, option, nested=True)
    monkeypatch.chdir(tmp_path)
    before = set(tmp_path.iterdir())
    capfd.readouterr()
    casadi.Function.load(str(path))(np.zeros(4), np.zeros(CYCLES))
    out, errors = capfd.readouterr()
    assert set(tmp_path.iterdir()) != before or out or errors


def test_an_exported_policy_is_not_refused_as_noisy(tmp_path):
    """The positive control: a file that sets no such option loads and evaluates."""
    lq = get_problem("lq")
    path = tmp_path / "quiet.casadi"
    shaped_function(lq, CYCLES, lambda x0: casadi.sin(x0[0])).save(str(path))
    write_sidecar(path, lq, CYCLES)
    policy = load_policy(f"casadi:{path}")
    assert policy.controls(np.zeros((1, lq.n_x)), np.zeros((1, CYCLES, lq.n_r))).shape == (1, CYCLES, lq.n_u)


def _function_options(kind: type) -> list[tuple[str, str]]:
    """CasADi's own list of a Function's options: ``(name, type)`` pairs from ``print_options``."""
    import contextlib
    import io

    x = kind.sym("x")
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        casadi.Function("f", [x], [2 * x]).print_options()
    return re.findall(r'> "(\w+)"\s+\[(\w+)\]', text.getvalue())


@pytest.mark.parametrize("kind", [casadi.MX, casadi.SX], ids=["MX", "SX"])
def test_every_casadi_option_that_writes_or_prints_is_checked(kind, tmp_path, monkeypatch):
    """Each option CasADi lists whose name says it dumps, prints, traces or is verbose is either
    checked, or is not kept by serialization (so a file cannot set it)."""
    monkeypatch.chdir(tmp_path)  # building a Function with a dump option writes f.casadi here
    from harness.policies.casadi_backend import PRINTING_FLAGS, QUIET_OPTIONS

    checked = {name for name, _ in QUIET_OPTIONS} | set(PRINTING_FLAGS)
    noisy = [
        (name, kind_)
        for name, kind_ in _function_options(kind)
        if re.search(r"^(dump|print|verbose)|trace|log|file|output", name)
    ]
    assert {"dump_trace", "print_instructions", "dump_in", "print_time"} <= {name for name, _ in noisy}
    x = kind.sym("x")
    plain = casadi.Function("f", [x], [2 * x]).serialize()
    for name, kind_ in noisy:
        if name in checked:
            continue
        values = {"OT_BOOL": [True, False], "OT_STRING": ["other"], "OT_INT": [7], "OT_DOUBLE": [0.5]}[kind_]
        for value in values:
            f = casadi.Function("f", [x], [2 * x], {name: value})
            assert f.serialize() == plain, f"option {name} survives serialization but is not checked"


# -- stored option values ------------------------------------------------------------------------
#: (options a file stores, the option the refusal must name): out of the solver's documented range,
#: or a limit whose effect depends on the machine the re-solve runs on
OUT_OF_RANGE = [
    ({"max_iter": -5}, "max_iter"),
    ({"print_level": 1e9}, "print_level"),
    ({"max_cpu_time": 1e-300}, "max_cpu_time"),
]


@pytest.mark.parametrize(("options", "named"), OUT_OF_RANGE)
def test_dataset_check_refuses_stored_option_values_a_solver_would_refuse(
    lq_dataset, tmp_path, options, named
):
    edited = with_stored_options(lq_dataset, tmp_path, "ipopt", options)
    res = CliRunner().invoke(main, ["dataset", "check", str(edited)])
    assert res.exit_code == 2, res.output
    (line,) = res.output.strip().splitlines()
    assert line.startswith("Error: ") and f"'{named}'" in line, line


@pytest.mark.parametrize(
    ("solver", "options", "named"),
    [
        ("ipopt", {"max_iter": 2.5}, "max_iter"),
        ("ipopt", {"max_iter": 10**7}, "max_iter"),
        ("ipopt", {"ipopt": {"print_level": 13}}, "ipopt.print_level"),
        ("ipopt", {"tol": 0}, "tol"),
        ("ipopt", {"tol": 1e10}, "tol"),
        ("ipopt", {"ipopt.bound_frac": 0.7}, "ipopt.bound_frac"),
        ("ipopt", {"max_wall_time": 1.0}, "max_wall_time"),
        ("ipopt", {"obj_scaling_factor": -1.0}, "obj_scaling_factor"),
        ("bonmin", {"bonmin.time_limit": 1.0}, "bonmin.time_limit"),
        ("bonmin", {"bonmin.cutoff": -1e9}, "bonmin.cutoff"),
        ("fatrop", {"fatrop.max_iter": -1}, "fatrop.max_iter"),
        ("sqpmethod", {"qpsol": "qpoases", "qpsol_options": {"CPUtime": 1e-9}}, "qpsol_options.CPUtime"),
        ("sqpmethod", {"qpsol_options": {"nWSR": -3}}, "qpsol_options.nWSR"),
        ("acados", {"nlp_solver_max_iter": -1}, "nlp_solver_max_iter"),
        ("acados-rti", {"qp_solver_tol_stat": -1e-6}, "qp_solver_tol_stat"),
    ],
)
def test_stored_option_values_outside_their_range_are_refused_by_name(solver, options, named):
    from harness.solvers.stored_options import stored_options_problem

    why = stored_options_problem(solver, options)
    assert why is not None and f"'{named}'" in why and "\n" not in why, why


def test_dataset_check_passes_stored_option_values_in_range(lq_dataset, tmp_path):
    """The positive control for the range checks: usual values still make a usable dataset."""
    edited = with_stored_options(
        lq_dataset, tmp_path, "ipopt", {"tol": 1e-8, "max_iter": 100, "print_level": 0}
    )
    res = CliRunner().invoke(main, ["dataset", "check", str(edited)])
    assert res.exit_code == 0, res.output
