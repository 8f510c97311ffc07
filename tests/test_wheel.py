"""The package works outside its checkout: built as a wheel, installed into a fresh virtual
environment in an empty folder, every entry point a user starts with runs there.

The wheel is built from this checkout without build isolation (offline) and installed with
``--no-deps``; the fresh environment sees the dependencies through one ``.pth`` line naming the
project venv's site-packages (which holds the checkout only as an editable-install hook that a
``.pth``-added directory never runs), so ``harness`` itself can only come from the wheel.
"""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, (
        f"{' '.join(map(str, cmd))} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    )
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """``(bin directory, empty working folder)`` of a fresh venv with only the wheel installed."""
    base = tmp_path_factory.mktemp("wheel")
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(base / "dist"),
            str(ROOT),
        ],
        base,
    )
    (wheel,) = (base / "dist").glob("rmpc_harness-*.whl")
    env = base / "env"
    run([sys.executable, "-m", "venv", "--without-pip", str(env)], base)
    bin_dir = env / "bin"
    purelib = Path(
        run(
            [str(bin_dir / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], base
        ).stdout.strip()
    )
    (purelib / "project-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(bin_dir / "python"),
            "install",
            "--no-deps",
            "--no-index",
            "-q",
            str(wheel),
        ],
        base,
    )
    work = base / "work"
    work.mkdir()
    return bin_dir, work


def test_harness_comes_from_the_wheel_not_the_checkout(installed):
    bin_dir, work = installed
    where = run(
        [
            str(bin_dir / "python"),
            "-c",
            "import harness, harness.policies; print(harness.__file__, harness.policies.__file__)",
        ],
        work,
    )
    for path in where.stdout.split():
        assert str(bin_dir.parent) in path and str(ROOT) not in path


def test_the_entry_points_run_in_an_empty_folder(installed):
    bin_dir, work = installed
    harness = str(bin_dir / "harness")
    assert "version" in run([harness, "--version"], work).stdout
    listed = run([harness, "problems", "--json"], work).stdout.splitlines()
    assert {json.loads(line)["name"] for line in listed} >= {"vehicle", "cstr", "quadrotor"}
    run([harness, "-q", "build-dataset", "--problem", "vehicle", "--samples", "3", "--horizons", "1-3",
         "--sampler", "vehicle-lane-change", "--workers", "1", "--out", "data"], work)  # fmt: skip
    # the plumbing from a wheel is under test, not the policy: the gate judges these three horizons loosely
    run([harness, "-q", "verify", "--policy", "rmpc:pretrained/vehicle", "--dataset", "data", "--checks",
         "policy_error", "--error-from-horizon", "1", "--max-error", "1", "--out", "report",
         "--no-mpc-cache"], work)  # fmt: skip
    report = json.loads((work / "report" / "report.json").read_text())
    assert report["complete"] and report["passed"] is True


def test_the_shipped_benchmark_suite_runs_from_the_wheel(installed):
    bin_dir, work = installed
    done = run([str(bin_dir / "harness"), "-q", "bench", "--quick", "-k", "test_one_control[torch-c1]",
                "--out", "bench"], work)  # fmt: skip
    (saved,) = (work / "bench" / "benchmarks").glob("*.json")
    assert json.loads(saved.read_text())["benchmarks"], done.stdout
