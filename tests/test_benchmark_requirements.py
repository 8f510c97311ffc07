"""The timing benchmarks fail, never skip, when something ``make`` installs, the machine has or the
repository ships is missing: the acados runtime, a C compiler, the committed pretrained policy.

Planted defect: the benchmark modules run in a fresh pytest as the test run runs them
(``--benchmark-disable``) with the runtime looked for in an empty folder, ``CC`` naming no compiler
(and an empty native-kernel cache, so no kernel built earlier stands in) and the pretrained policy's
path pointed at a missing file by a small plugin.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path
from xml.etree import ElementTree

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "harness" / "timing" / "benchmarks"
#: the path of the pretrained policy the closed-loop and scaling benchmarks read, moved away
PLUGIN = """
from pathlib import Path
import sys

def pytest_collection_modifyitems(session, config, items):
    for name in ("test_closed_loop_timing", "test_scaling"):
        module = sys.modules["harness.timing.benchmarks." + name]
        module.SHIPPED = Path(MISSING)
"""
#: test -> what its failure must say
EXPECTED = {
    "test_acados_rti_step[N1]": "acados runtime not found",
    "test_solver_latency[vehicle-acados]": "acados runtime not found",
    "test_solver_latency[vehicle-acados-rti]": "acados runtime not found",
    "test_policy_latency[vehicle-rmpc0-native]": "no C compiler 'no-such-cc' found",
    "test_closed_loop_step[ipopt-N15]": "no pretrained policy at",
    "test_verify_against_initial_states": "no pretrained policy at",
}


def test_missing_runtime_compiler_or_pretrained_policy_fails_the_benchmarks(tmp_path):
    missing = tmp_path / "no-such-policy.pt"
    (tmp_path / "hide_pretrained.py").write_text(f"MISSING = {str(missing)!r}\n{textwrap.dedent(PLUGIN)}")
    env = {
        **os.environ,
        "RMPC_ACADOS_DIR": str(tmp_path / "no-acados"),
        "CC": "no-such-cc",
        "RMPC_NATIVE_CACHE": str(tmp_path / "native"),
        "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]),
    }
    modules = ["test_solver_timing", "test_problem_latency", "test_closed_loop_timing", "test_scaling"]
    junit = tmp_path / "junit.xml"
    done = subprocess.run(
        [sys.executable, "-m", "pytest", *(str(SUITE / f"{m}.py") for m in modules), "-p", "hide_pretrained",
         "-p", "no:cacheprovider", "--benchmark-disable", "-q", f"--junitxml={junit}",
         "-k", " or ".join(EXPECTED)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 1, done.stdout[-4000:] + done.stderr[-2000:]
    outcomes = {}
    for case in ElementTree.parse(junit).iter("testcase"):
        verdict = [(c.tag, c.get("message", "")) for c in case if c.tag in ("failure", "error", "skipped")]
        outcomes[case.get("name")] = verdict[0] if verdict else ("passed", "")
    assert set(outcomes) == set(EXPECTED), outcomes
    for test, reason in EXPECTED.items():
        verdict, message = outcomes[test]
        assert verdict in ("failure", "error") and reason in message, (test, verdict, message)
