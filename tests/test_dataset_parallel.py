"""Process pool, Dask and SIGKILL: every path ends with the rows of one uninterrupted local build."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness.checks.data_bellman import format_bellman_table, verify_dataset_bellman
from harness.dataset import build_dataset, check_dataset
from tests.test_dataset import rows

SPEC = {"problem": "vehicle", "samples": 8, "horizons": range(1, 6), "part_size": 3, "progress": False}


@pytest.fixture(scope="module")
def inline(tmp_path_factory):
    path = tmp_path_factory.mktemp("inline") / "data"
    build_dataset(path, **SPEC, workers=1)
    return path


@pytest.mark.slow
def test_process_pool_gives_the_same_rows(tmp_path, inline):
    build_dataset(tmp_path / "pool", **SPEC, workers=2)
    assert rows(tmp_path / "pool") == rows(inline)


@pytest.mark.slow
def test_dask_cluster_gives_the_same_rows(tmp_path, inline):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        build_dataset(tmp_path / "dask", **SPEC, scheduler=cluster.scheduler_address)
        # the data check runs on the same cluster through the same executor
        results = verify_dataset_bellman(tmp_path / "dask", 3, 1e-6, None, cluster.scheduler_address, False)
        assert all(r["passed"] for r in results)
    assert rows(tmp_path / "dask") == rows(inline)


def children(pid):
    """Live child processes of ``pid`` (from /proc; zombies count as gone)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_sigkill_mid_build_then_resume_gives_identical_rows(tmp_path, workers):
    out = tmp_path / "killed"
    args = ["build-dataset", "--problem", "vehicle", "--samples", "24", "--horizons", "1-10"]
    args += ["--part-size", "3", "--workers", str(workers), "--out", str(out)]
    harness = [str(Path(sys.executable).parent / "harness")]
    proc = subprocess.Popen([*harness, "-q", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list((out / "parts").glob("part-*.parquet")):
        time.sleep(0.005)
    workers_pids = children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    manifest = json.loads((out / "dataset.json").read_text())
    assert not manifest["complete"], "the build finished before it could be killed; make it bigger"
    assert len(workers_pids) >= (workers if workers > 1 else 0)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in workers_pids):
        time.sleep(0.05)
    assert not any(alive(p) for p in workers_pids), "workers outlived the killed build"
    done = subprocess.run([*harness, "-q", *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    reference = tmp_path / "reference"
    build_dataset(
        reference,
        problem="vehicle",
        samples=24,
        horizons=range(1, 11),
        part_size=3,
        workers=1,
        progress=False,
    )
    assert rows(out) == rows(reference)
    assert check_dataset(out) == []


@pytest.mark.slow
def test_bellman_check_of_vehicle_default_passes_at_1e6(tmp_path):
    path = tmp_path / "vehicle"
    build_dataset(
        path,
        problem="vehicle",
        sampler="vehicle",
        samples=4,
        horizons=range(1, 16),
        workers=1,
        progress=False,
    )
    results = verify_dataset_bellman(path, None, 1e-6, 2, None, False)
    assert all(r["passed"] for r in results)
    out = "\n".join(format_bellman_table(r) for r in results)
    assert out.strip().endswith("PASS") and " 15       56 " in out  # 4 samples x 14 tails at N = 15


def test_a_scheduler_that_cannot_be_reached_leaves_the_dask_config_as_it_was():
    """A failed ``distributed.Client`` leaves dask's default scheduler set to a Client that never
    was (the control below shows it), so a later dask call in the same process fails; ``connect``
    restores the config."""
    import dask
    from distributed import Client

    from harness.parallel import SchedulerError, connect

    before = dask.config.get("scheduler", None)
    for address in ("bogus", "http://127.0.0.1:1", "tcp://127.0.0.1:1"):
        with pytest.raises(SchedulerError, match="cannot use the Dask scheduler"):
            connect(address, "1s")
        assert dask.config.get("scheduler", None) == before, address
    try:  # the control: distributed itself leaks the setting for an address it cannot parse
        with pytest.raises(ValueError):
            Client("bogus", timeout="1s")
        assert dask.config.get("scheduler", None) == "dask.distributed"
    finally:
        dask.config.set(scheduler=before)
