"""The exact-MPC closed-loop cache is keyed on content: a problem of one's own edited in code (its
cost, its dynamics, its constraints) or an edited simulator or solver wrapper is another key, so a
miss that is solved again, never a stale closed loop priced at the new cost; the same content is the
same key in a fresh process, so a hit."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from harness import mpc_cache
from harness.problems import DoubleIntegrator
from harness.simulation import closed_loop_cost
from tests.test_mpc_cache import OTHER, SETTINGS

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "own_content_keyed_problems"
PROBLEM = f"{PACKAGE}.di:OwnDI"
#: a double integrator of one's own whose input weight and speed limit are written in its code
MODULE = textwrap.dedent(
    '''
    from harness.problems import DoubleIntegrator


    class OwnDI(DoubleIntegrator):
        """The double integrator with its input weight and speed limit as class attributes."""

        W_U = 0.01
        V_LIM = 1.0

        def utility(self, x_next, r, u, ops):
            p, v = ops.split(x_next)
            (ref,) = ops.split(r)
            (a,) = ops.split(u)
            return (p - ref) ** 2 + self.params.w_v * v**2 + self.W_U * a**2

        def constraints(self, x_next, u, ops):
            _, v = ops.split(x_next)
            return ops.join([v - self.V_LIM, -v - self.V_LIM])
    '''
)
#: what a closed loop in these tests is: small, one process
RUN = ["--cycles", "3", "--steps", str(SETTINGS["steps"])]
RUN += ["--initial-states", str(SETTINGS["initial_states"])]
SOLVING_AGAIN = "solving those closed loops again"  # the warning of a part refused on load


def write_problem(tmp_path: Path) -> Path:
    """:data:`MODULE` as ``PACKAGE/di.py`` under ``tmp_path/src``; the path of the module."""
    package = tmp_path / "src" / PACKAGE
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "di.py").write_text(MODULE)
    return package / "di.py"


def verify_fresh(tmp_path: Path, name: str, *cache: str) -> tuple[dict[str, Any], str]:
    """``python -m harness verify`` of the closed loop in a new process (which imports the problem's
    module as it is on disk now); the closed-loop section of its report and its stderr."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path / "src"), os.environ.get("PYTHONPATH")])),
        "PYTHONDONTWRITEBYTECODE": "1",  # the edited module is never read from a stale .pyc
    }
    out = tmp_path / name
    args = ["verify", "--policy", OTHER, "--problem", PROBLEM, "--checks", "closed_loop", *RUN]
    args += ["--workers", "1", "--out", str(out), *cache]
    command = [sys.executable, "-m", "harness", *args]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode in (0, 1), done.stderr  # 1: c = 3 is below the cost gate (checked nothing)
    return json.loads((out / "report.json").read_text())["checks"]["closed_loop"], done.stderr


def l_mpc(section: dict[str, Any]) -> float:
    (row,) = section["cycles"]
    return row["L_mpc_mean"]


def test_the_same_problem_verified_again_in_a_fresh_process_is_a_cache_hit(tmp_path):
    """The positive control: the key of unchanged content is the same in every process."""
    write_problem(tmp_path)
    cache = tmp_path / "cache"
    first, _ = verify_fresh(tmp_path, "a", "--mpc-cache", str(cache))
    again, _ = verify_fresh(tmp_path, "b", "--mpc-cache", str(cache))
    (entry,) = mpc_cache.entries(cache)
    assert first["mpc_source"] == {"solved": [3]}
    assert again["mpc_source"] == {f"cache {entry}": [3]}
    assert l_mpc(again) == l_mpc(first)


@pytest.mark.parametrize(
    ("old", "new"),
    [("W_U = 0.01", "W_U = 1.0"), ("V_LIM = 1.0", "V_LIM = 0.8")],
    ids=["input-weight", "speed-limit"],
)
def test_an_edited_problem_is_solved_again_and_matches_a_run_without_the_cache(tmp_path, old, new):
    """The input weight is the reported case (the old closed loop was priced at the new cost); a
    speed limit leaves a stored loop's states and costs as they were, so no replay on load can
    find that edit: only the key does."""
    source = write_problem(tmp_path)
    cache = tmp_path / "cache"
    first, _ = verify_fresh(tmp_path, "a", "--mpc-cache", str(cache))
    source.write_text(source.read_text().replace(old, new))
    edited, stderr = verify_fresh(tmp_path, "b", "--mpc-cache", str(cache))
    uncached, _ = verify_fresh(tmp_path, "c", "--no-mpc-cache")
    assert edited["mpc_source"] == {"solved": [3]}
    assert SOLVING_AGAIN not in stderr  # a miss by its key, not a stored part refused on load
    assert len(mpc_cache.entries(cache)) == 2  # the edited problem's closed loops stored under their own key
    assert l_mpc(edited) == pytest.approx(l_mpc(uncached), rel=1e-9, abs=1e-9)
    assert l_mpc(edited) != pytest.approx(l_mpc(first), rel=1e-6)  # the edit changed the closed loop


# -- the key, in this process ------------------------------------------------------------------------


class Own(DoubleIntegrator):
    """The double integrator with its input weight, input gain and speed limit as attributes (an
    instance may change one without changing its name, parameters or source)."""

    W_U = 0.01
    GAIN = 1.0
    V_LIM = 1.0

    def step(self, x, u, ops):
        return super().step(x, self.GAIN * u, ops)

    def utility(self, x_next, r, u, ops):
        p, v = ops.split(x_next)
        (ref,) = ops.split(r)
        (a,) = ops.split(u)
        return (p - ref) ** 2 + self.params.w_v * v**2 + self.W_U * a**2

    def constraints(self, x_next, u, ops):
        _, v = ops.split(x_next)
        return ops.join([v - self.V_LIM, -v - self.V_LIM])


X0 = np.array([[0.5, 0.0], [-1.0, 0.2]])
REFERENCE = "sine:amplitude=2,period=8"


def key_of(problem, monkeypatch, solver: str = "ipopt") -> str:
    """The cache key of a closed loop of ``problem`` (the spec names it; this is the one it gets)."""
    with monkeypatch.context() as m:
        m.setattr(mpc_cache, "cached_problem", lambda spec: problem)
        spec = mpc_cache.closed_loop_spec(problem.spec, "model", X0, REFERENCE, 12, solver, {})
    return mpc_cache.spec_key(spec)


def changed(**attributes: float) -> Own:
    problem = Own()
    for name, value in attributes.items():
        setattr(problem, name, value)
    return problem


def test_the_same_problem_built_twice_has_the_same_key(monkeypatch):
    assert key_of(Own(), monkeypatch) == key_of(Own(), monkeypatch)
    assert key_of(changed(W_U=1.0), monkeypatch) == key_of(changed(W_U=1.0), monkeypatch)


@pytest.mark.parametrize(
    "change", [{"W_U": 1.0}, {"GAIN": 0.5}, {"V_LIM": 0.8}], ids=["cost", "dynamics", "constraints"]
)
def test_a_changed_cost_dynamics_or_constraint_changes_the_key(monkeypatch, change):
    """Same name, parameters and source file: only the problem's CasADi functions differ."""
    problem = changed(**change)
    assert problem.spec == Own().spec
    assert key_of(problem, monkeypatch) != key_of(Own(), monkeypatch)


def test_the_source_of_the_problems_module_is_in_its_digest(tmp_path, monkeypatch):
    """An edit the CasADi functions do not show (here a comment; as well code that runs in numpy only)."""
    path = write_problem(tmp_path)
    spec = importlib.util.spec_from_file_location("own_problem_module", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    before = mpc_cache.problem_digest(module.OwnDI())
    assert mpc_cache.problem_digest(module.OwnDI()) == before
    path.write_text(path.read_text() + "\n# an edit\n")
    assert mpc_cache.problem_digest(module.OwnDI()) != before


@pytest.mark.parametrize(
    "module",
    [
        "harness.simulation",
        "harness.plants",
        "harness.solvers.casadi_nlp",
        "harness.solvers.certificate",
        "harness.solvers.starts",
        "harness.mpc_cache",
    ],
)
def test_edited_closed_loop_code_changes_the_key(tmp_path, monkeypatch, module):
    """A copy of the module planted in its place: the same bytes are the same key, an edit is another."""
    before = key_of(Own(), monkeypatch)
    real = mpc_cache.module_file
    copy = tmp_path / "copy.py"
    shutil.copyfile(real(module), copy)
    planted = {module: copy}
    monkeypatch.setattr(mpc_cache, "module_file", lambda name: planted.get(name) or real(name))
    assert key_of(Own(), monkeypatch) == before
    copy.write_text(copy.read_text() + "\n# an edit\n")
    assert key_of(Own(), monkeypatch) != before


def test_the_acados_wrapper_is_in_the_code_digest_of_the_acados_solvers_only(tmp_path, monkeypatch):
    real = mpc_cache.module_file
    before = {solver: mpc_cache.code_digest(solver) for solver in ("ipopt", "acados-rti")}
    copy = tmp_path / "acados.py"
    copy.write_bytes(real("harness.solvers.acados").read_bytes() + b"\n# an edit\n")
    planted = {"harness.solvers.acados": copy}
    monkeypatch.setattr(mpc_cache, "module_file", lambda name: planted.get(name) or real(name))
    assert mpc_cache.code_digest("ipopt") == before["ipopt"]
    assert mpc_cache.code_digest("acados-rti") != before["acados-rti"]


# -- entries: the digests are shown, entries from before them are a miss --------------------------------


def saved(root: Path, spec: dict[str, Any]) -> Path:
    """An entry for ``spec`` holding one consistent part (states rolled out from its controls)."""
    pb = DoubleIntegrator()
    u = np.full((X0.shape[0], 12, pb.n_u), 0.3)
    x = pb.rollout(X0, u)
    r = np.zeros((12 + 3, pb.n_r))
    runs = mpc_cache.Runs(x, u, closed_loop_cost(pb, x, u, r), np.zeros(2, int), [["optimal"] * 12] * 2)
    cache = mpc_cache.ClosedLoopCache(root)
    cache.save(spec, 3, r, runs)
    return cache.entry(spec)


def test_an_entry_shows_its_content_digests(tmp_path):
    pb = DoubleIntegrator()
    spec = mpc_cache.closed_loop_spec(pb.spec, "model", X0, "constant:value=0", 12, "ipopt", {})
    text = mpc_cache.format_entry(mpc_cache.describe_entry(saved(tmp_path, spec)))
    digests = spec["problem_sha256"][:12], spec["code_sha256"][:12]
    assert "content: problem sha256 {}..., code sha256 {}...".format(*digests) in text


def test_an_entry_written_before_content_keys_is_listed_and_cleared_but_never_used(tmp_path, caplog):
    """Its spec has the hand-bumped simulator revision instead of the digests: readable, a miss."""
    pb = DoubleIntegrator()
    spec = mpc_cache.closed_loop_spec(pb.spec, "model", X0, "constant:value=0", 12, "ipopt", {})
    old = {k: v for k, v in spec.items() if k not in mpc_cache.CONTENT_DIGESTS} | {"simulator": 2}
    entry = saved(tmp_path, old)
    r = np.zeros((12 + 3, pb.n_r))
    assert mpc_cache.ClosedLoopCache(tmp_path).load(old, 3, r, pb.n_x, pb.n_u) is not None  # intact
    assert mpc_cache.ClosedLoopCache(tmp_path).load(spec, 3, r, pb.n_x, pb.n_u) is None
    assert caplog.text == ""  # a miss, not a refusal
    assert mpc_cache.entries(tmp_path) == [entry] and mpc_cache.check_entry(entry) == []
    assert "content: not recorded" in mpc_cache.format_entry(mpc_cache.describe_entry(entry))
    gone, kept = mpc_cache.clear(tmp_path)
    assert gone == [entry] and kept == []
