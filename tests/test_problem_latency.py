"""Per-problem latency: the benchmark module run for real (double integrator, random-weight policies),
its JSON read by :func:`harness.timing.latency.problem_latency`, and ``harness bench``'s checks of
``--problem`` / ``--policy`` before pytest starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner
from harness.policies.checkpoint import save_checkpoint
from harness.policies.rmpc import PRESETS, Arch
from harness.policies.training import Trainer, TrainSettings
from harness.solvers import solver_status

from harness.cli import main
from harness.commands.bench import ROOT, SUITE
from harness.problems import get_problem
from harness.timing.latency import (
    ENV_POLICIES,
    EXACT,
    RTI,
    LatencyError,
    parse_policies,
    parse_problems,
    policy_option,
    problem_latency,
    request_environment,
)
from harness.timing.runs import BenchReportError

PROBLEM = "double_integrator"
MODULE = SUITE / "test_problem_latency.py"


def write_policy(path, horizon: int, **settings) -> str:
    """A random-weight policy written by the checkpoint writer ``harness train`` uses (no training)."""
    trainer = Trainer(TrainSettings(problem=get_problem(PROBLEM).spec, horizons=(horizon,), **settings))
    return str(save_checkpoint(path, trainer.checkpoint()))


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """An RMPC policy of the small preset, an MLP, both at c = N_max, and the closed form (no
    network, so no native kernel), as policy specs."""
    root, n = tmp_path_factory.mktemp("policies"), get_problem(PROBLEM).N_max
    return {
        "rmpc": f"rmpc:{write_policy(root / 'rmpc.pt', n, arch=PRESETS['small'])}",
        "mlp": f"mlp:{write_policy(root / 'mlp.pt', n, kind='mlp', arch=Arch(hidden=8, head=(8,)))}",
        "closed-form": "closed-form",
    }


def run_module(json_path, env, select=None) -> str:
    """The module in a fresh pytest (as ``harness bench`` runs it), few rounds; returns its output."""
    cmd = [sys.executable, "-m", "pytest", str(MODULE), "--benchmark-enable", f"--benchmark-json={json_path}"]
    cmd += ["--benchmark-max-time=0.01", "--benchmark-min-rounds=2", "-p", "no:cacheprovider", "-q"]
    cmd += ["-k", select] if select else []
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


@pytest.fixture(scope="module")
def latency_run(tmp_path_factory, policies):
    path = tmp_path_factory.mktemp("latency") / "latency.json"
    asked = [f"{PROBLEM}={spec}" for spec in policies.values()]
    run_module(path, request_environment([PROBLEM], asked, os.environ))
    return path, problem_latency(path)


def test_every_row_is_timed_with_ratios_against_the_same_run(latency_run, policies):
    path, table = latency_run
    assert list(table) == [PROBLEM]
    entry, pb = table[PROBLEM], get_problem(PROBLEM)
    assert (entry["n_x"], entry["n_u"], entry["N"]) == (pb.n_x, pb.n_u, pb.N_max)
    runnable = [name for name in (*EXACT, RTI) if solver_status()[name] is None]
    rmpc, mlp, other = policies["rmpc"], policies["mlp"], policies["closed-form"]
    expected = {f"{name} (warm)" for name in runnable} | {
        f"{rmpc} (torch)",
        f"{rmpc} (native)",
        f"{mlp} (torch)",
        f"{mlp} (native)",
        f"{other} (torch)",
    }
    rows = {r["label"]: r for r in entry["rows"]}
    assert set(rows) == expected
    # the reader's medians are the JSON's, fastest first
    medians = {
        b["extra_info"]["label"]: b["stats"]["median"] for b in json.loads(path.read_text())["benchmarks"]
    }
    assert {label: r["median_s"] for label, r in rows.items()} == medians
    assert [r["median_s"] for r in entry["rows"]] == sorted(medians.values())
    # the double integrator is convex: ipopt certifies every timed problem, so there is a reference
    assert rows["ipopt (warm)"]["certified"] == 1.0 and rows["ipopt (warm)"]["reached_rate"] == 1.0
    exact = [r for r in rows.values() if r["kind"] == "solver" and r["certified"] == 1.0]
    fastest = rows[entry["fastest_exact"]]
    assert fastest["median_s"] == min(r["median_s"] for r in exact)
    rti = rows.get(entry["rti"]) if entry["rti"] else None
    assert (rti is None) == (RTI not in runnable)
    for r in rows.values():
        assert r["p99_s"] >= r["median_s"] > 0 and r["rounds"] >= 2
        assert r["ratio_vs_fastest_exact"] == pytest.approx(fastest["median_s"] / r["median_s"])
        assert r["ratio_vs_rti"] == (None if rti is None else pytest.approx(rti["median_s"] / r["median_s"]))
        assert (r["certified"] is None) == (r["kind"] != "solver")
    assert rows[f"{rmpc} (native)"]["policy"] == rmpc and rows[f"{mlp} (native)"]["policy"] == mlp
    # the closed form has no native kernel: listed with why, not dropped
    (native,) = [u for u in entry["unavailable"] if u["label"] == f"{other} (native)"]
    assert native["kind"] == "policy" and "no native kernel for ClosedFormPolicy" in native["reason"]


def test_a_solver_that_cannot_be_built_is_listed_with_its_reason(tmp_path):
    env = request_environment([PROBLEM], [], {**os.environ, "RMPC_ACADOS_DIR": str(tmp_path / "no-acados")})
    env[ENV_POLICIES] = "{}"  # no policies: the solver rows alone
    output = run_module(tmp_path / "l.json", env, "ipopt or acados")
    assert "acados runtime not found" in output  # the skip says why
    entry = problem_latency(tmp_path / "l.json")[PROBLEM]
    assert [r["label"] for r in entry["rows"]] == ["ipopt (warm)"]
    assert entry["fastest_exact"] == "ipopt (warm)" and entry["rti"] is None
    assert entry["rows"][0]["ratio_vs_fastest_exact"] == 1.0 and entry["rows"][0]["ratio_vs_rti"] is None
    missing = {u["label"]: u for u in entry["unavailable"]}
    assert set(missing) == {"acados (warm)", "acados-rti (warm)"}
    assert missing["acados-rti (warm)"]["kind"] == "rti"
    assert all("acados runtime not found" in u["reason"] for u in missing.values())


def bench(*args):
    return CliRunner().invoke(main, ["-q", "bench", *args])


@pytest.fixture(scope="module")
def short_policy(tmp_path_factory):
    """An RMPC policy trained (here: written) for 5 cycles, fewer than the double integrator's N_max."""
    return f"rmpc:{write_policy(tmp_path_factory.mktemp('short') / 'p.pt', 5, arch=Arch(8, (8,)))}"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--problem", "nosuch"], "unknown problem 'nosuch'"),
        (["--problem", "chain:masses=2"], "masses must be an integer >= 3"),
        (["--problem", PROBLEM, "--problem", PROBLEM], "asked for twice"),
        (["--policy", "cartpole=rmpc:p.pt"], "expected PROBLEM=SPEC with PROBLEM one of the problems"),
        (["--problem", PROBLEM, "--policy", f"{PROBLEM}=nosuch:x"], "unknown policy 'nosuch:x'"),
        (["--problem", PROBLEM, "--policy", f"{PROBLEM}=rmpc:/no/such.pt"], "policy 'rmpc:/no/such.pt' for"),
        (["--problem", "vehicle", "--from-json", "x.json"], "do not go with --from-json"),
    ],
)
def test_bad_request_is_one_line_and_exit_2_before_any_run(tmp_path, args, message):
    result = bench("--quick", "--out", str(tmp_path), "-k", "problem_latency", *args)
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1 and message in result.output, result.output
    assert not (tmp_path / "benchmarks").exists()


def test_a_policy_for_another_problem_or_too_few_cycles_is_refused(tmp_path, policies, short_policy):
    other = bench("--out", str(tmp_path), "--problem", "vehicle", "--policy", f"vehicle={policies['rmpc']}")
    assert other.exit_code == 2 and other.output.count("\n") == 1, other.output
    assert f"policy {policies['rmpc']!r} for vehicle" in other.output
    short = bench("--out", str(tmp_path), "--problem", PROBLEM, "--policy", f"{PROBLEM}={short_policy}")
    assert short.exit_code == 2 and "answers for 1..5 cycles" in short.output, short.output
    assert not (tmp_path / "benchmarks").exists()


def test_request_parsing():
    assert parse_problems(None) == ["vehicle"]
    assert parse_problems(" chain:masses=3 ;cartpole;") == ["chain:masses=3", "cartpole"]
    # a problem spec holds '=' itself: PROBLEM is the asked-for spec the value starts with
    asked = ["chain", "chain:masses=3"]
    assert policy_option("chain:masses=3=rmpc:p.pt", asked) == ("chain:masses=3", "rmpc:p.pt")
    assert policy_option("chain=mlp:q=1.pt", asked) == ("chain", "mlp:q=1.pt")
    assert parse_policies('{"chain": ["rmpc:a.pt"], "cartpole": []}', ["chain", "cartpole"]) == {
        "chain": ["rmpc:a.pt"]
    }
    for text, message in [
        ("[1]", "must be a JSON object"),
        ("{nope", "is not JSON"),
        ('{"cstr": ["rmpc:a.pt"]}', "which is not asked for"),
        ('{"chain": ["rmpc:a.pt", "rmpc:a.pt"]}', "asked for twice"),
    ]:
        with pytest.raises(LatencyError, match=message):
            parse_policies(text, ["chain"])


def latency_entry(label: str, role: str, median: float, **info) -> dict:
    """One pytest-benchmark entry of the latency module (statistics and ``extra_info``)."""
    stats = {"median": median, "q1": median, "q3": median, "max": median, "rounds": 3}
    where = {"problem": "p", "n_x": 2, "n_u": 1, "N": 15}
    extra = {"kind": "problem_latency", "role": role, "label": label, "backend": label, **where, **info}
    return {"name": label, "stats": stats, "extra_info": extra}


def test_a_solver_that_missed_a_certificate_is_never_the_reference(tmp_path):
    benchmarks = [
        latency_entry("fast", "solver", 1e-4, certified_rate=0.8),
        latency_entry("slow", "solver", 1e-3, certified_rate=1.0),
        latency_entry("rti", "rti", 2e-5),
        latency_entry("policy", "policy", 1e-5),
    ]
    path = tmp_path / "l.json"
    path.write_text(json.dumps({"benchmarks": benchmarks}))
    entry = problem_latency(path)["p"]
    assert entry["fastest_exact"] == "slow" and entry["rti"] == "rti" and entry["unavailable"] == []
    rows = {r["label"]: r for r in entry["rows"]}
    assert rows["policy"]["ratio_vs_fastest_exact"] == pytest.approx(100)
    assert rows["policy"]["ratio_vs_rti"] == pytest.approx(2)
    assert rows["fast"]["ratio_vs_fastest_exact"] == pytest.approx(10) and rows["fast"]["certified"] == 0.8
    del benchmarks[0]["extra_info"]["n_x"]
    path.write_text(json.dumps({"benchmarks": benchmarks}))
    with pytest.raises(BenchReportError, match="fast .*lacks n_x"):
        problem_latency(path)
