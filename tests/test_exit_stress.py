"""A command that has finished its work exits with its own exit code, never with an abort at exit.

A native thread still running when the interpreter exits, and needing the GIL then, kills the
process with SIGABRT ("terminate called without an active exception") after it printed its
result. Arrow's thread pool did that: ``pq.read_table`` could drop its last reference to a part's
bytes on a pool thread after the read had returned. The harness reads Parquet on the calling
thread; the slow stress test runs the commands many times and checks every exit, and first shows
that it tells a planted abort at exit.
"""

import json
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from harness import mpc_cache
from harness.dataset import build_dataset, store
from harness.problems import get_problem

HARNESS = [sys.executable, "-m", "harness"]
#: the harness command with libstdc++'s std::terminate called at exit, as a still-running std::thread does
PLANTED = [
    sys.executable,
    "-c",
    "import atexit, ctypes, ctypes.util, sys; "
    "atexit.register(ctypes.CDLL(ctypes.util.find_library('stdc++'))._ZSt9terminatev); "
    "sys.argv[0] = 'harness'; from harness.cli import main; main()",
]
#: commands run in parallel, as a CI runner's two cores run a test alongside other load
LANES = 2
#: builds in-process (the pipeline test's command), then with a process pool; each is checked after
ROUNDS, POOL_ROUNDS = 20, 3
#: what stderr holds when a process is aborted at exit (a C++ std::terminate, CPython's own abort)
ABORTS = ("terminate called", "Fatal Python error")


def exit_problem(proc: subprocess.CompletedProcess) -> str | None:
    """Why a command's exit is not the clean one it should be (None: it is)."""
    if proc.returncode != 0 or any(said in proc.stderr for said in ABORTS):
        return f"{proc.args[3:]}: exit code {proc.returncode}, stderr ends {proc.stderr[-300:]!r}"
    return None


def run(args: list[str], prefix: list[str] = HARNESS) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, *args], capture_output=True, text=True, timeout=300)


def _points(tmp_path):
    points = tmp_path / "points.jsonl"
    points.write_text('{"x0": [0.1, 0, 0, 0], "ref": [[0.5]]}\n')
    return points


def _build(points, out, workers=1):
    """The command a pipeline stage runs (``tests/test_pipeline.py``'s chain)."""
    args = ["build-dataset", "--problem", "lq", "--points", str(points), "--horizons", "1"]
    return [*args, "--workers", str(workers), "--out", str(out)]


#: reads every kind of Parquet part the harness has (dataset parts: summary, check, load, and a
#: part adopted on resume; a cached closed loop), counting this process's native threads (its
#: threads but Python's own, such as tqdm's monitor) around them
READS = textwrap.dedent(
    """
    import json, os, sys, threading
    import numpy as np
    import pyarrow as pa, pyarrow.parquet as pq
    from harness import mpc_cache
    from harness.dataset import build_dataset, check_dataset, describe, load_dataset
    from harness.parallel import cached_problem, cached_solver

    data, unlisted, cache, part = sys.argv[1:5]
    pb = cached_problem("double_integrator")
    cached_solver(cached_problem("lq").spec, "ipopt")  # what a build loads before it reads a part
    threads = lambda: len(os.listdir("/proc/self/task")) - threading.active_count()
    before = threads()
    describe(data)
    assert check_dataset(data) == []
    load_dataset(data)
    build_dataset(unlisted, problem="lq", samples=2, horizons=[1], part_size=1, workers=1, progress=False)
    spec = mpc_cache.closed_loop_spec(pb.spec, "model", np.zeros((1, pb.n_x)), "ref", 2, "ipopt", {})
    runs = mpc_cache.ClosedLoopCache(cache).load(spec, 1, np.zeros((3, 1)), pb.n_x, pb.n_u)
    assert runs is not None
    after = threads()
    pq.read_table(pa.BufferReader(open(part, "rb").read()))  # the control: Arrow's pool starts
    print(json.dumps({"before": before, "after": after, "control": threads()}), flush=True)
    # the control's pool thread is the very defect: at interpreter exit it can abort the process
    # ("terminate called without an active exception", seen once in a fresh-clone run), so leave
    # without finalising; the harness's reads above were judged by the thread counts
    os._exit(0)
    """
)


def test_reading_parts_starts_no_arrow_pool_thread_that_could_outlive_the_command(tmp_path):
    """No read leaves work on Arrow's pool, so none is still running (and needing the GIL) at exit."""
    data, unlisted = tmp_path / "data", tmp_path / "unlisted"
    build_dataset(data, problem="lq", samples=2, horizons=[1], part_size=1, workers=1, progress=False)
    build_dataset(unlisted, problem="lq", samples=2, horizons=[1], part_size=1, workers=1, progress=False)
    manifest = store.read_manifest(unlisted)
    del manifest["parts"][store.part_name(1)]  # written, not yet listed: a resume adopts it
    store.write_manifest(unlisted, manifest)
    pb = get_problem("double_integrator")
    spec = mpc_cache.closed_loop_spec(pb.spec, "model", np.zeros((1, pb.n_x)), "ref", 2, "ipopt", {})
    runs = mpc_cache.Runs(
        np.zeros((1, 3, pb.n_x)), np.zeros((1, 2, pb.n_u)), np.zeros(1), np.zeros(1, int), [["optimal"] * 2]
    )
    mpc_cache.ClosedLoopCache(tmp_path / "cache").save(spec, 1, np.zeros((3, 1)), runs)
    part = data / store.part_name(0)
    args = [str(data), str(unlisted), str(tmp_path / "cache"), str(part)]
    proc = subprocess.run([sys.executable, "-c", READS, *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    counts = json.loads(proc.stdout.splitlines()[-1])
    assert counts["after"] == counts["before"], counts
    assert counts["control"] > counts["after"], counts  # the count sees Arrow's pool when it starts


@pytest.mark.slow
def test_commands_exit_cleanly_every_time(tmp_path):
    """The pipeline chain's build (in-process, then with a process pool) and its check or info, two at
    a time: every run exits 0 with no abort at exit; a planted abort at exit is told apart."""
    points = _points(tmp_path)
    planted = run(_build(points, tmp_path / "planted"), prefix=PLANTED)
    assert "rows" in planted.stdout and planted.returncode == -6  # finished, then aborted at exit
    assert "terminate called without an active exception" in exit_problem(planted)

    def chain(i: int) -> list[subprocess.CompletedProcess]:
        out = tmp_path / f"data-{i}"
        built = run(_build(points, out, workers=2 if i >= ROUNDS else 1))
        return [built, run(["dataset", "check" if i % 2 else "info", str(out)])]

    with ThreadPoolExecutor(LANES) as lanes:
        done = [proc for procs in lanes.map(chain, range(ROUNDS + POOL_ROUNDS)) for proc in procs]
    problems = [why for why in map(exit_problem, done) if why]
    assert not problems, f"{len(problems)} of {len(done)} runs: " + "\n".join(problems)
