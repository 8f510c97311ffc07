"""``harness bench``: the pytest-benchmark timing suite, its JSON, and ``reports/timing.md``."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import click

from harness.cliutil import BadInput
from harness.io import make_folder, strict_json, writable_dir, write_text_atomic
from harness.machine import load_average
from harness.timing import latency
from harness.timing.report import load_warning, write_report
from harness.timing.runs import load_run, tail_stats

#: the timing suite, shipped in the package (so `harness bench` works from a wheel)
SUITE = Path(__file__).resolve().parents[1] / "timing" / "benchmarks"
#: a source checkout's root: its pyproject.toml holds the pytest settings the suite runs with there
ROOT = SUITE.parents[1]


def pytest_command(json_path: Path, quick: bool, select: str | None, quiet: bool) -> list[str]:
    """The pytest call: benchmarks enabled (the project default disables them), JSON saved."""
    cmd = [sys.executable, "-m", "pytest", str(SUITE), "--benchmark-enable", f"--benchmark-json={json_path}"]
    cmd += ["-p", "no:cacheprovider", "--benchmark-columns=median,iqr,rounds", "--benchmark-sort=name"]
    if quick:
        cmd += ["--benchmark-max-time=0.1", "--benchmark-min-rounds=3"]
    if select:
        cmd += ["-k", select]
    cmd += ["-q", "-p", "no:warnings"] if quiet else ["-v"]
    return cmd


def drop_raw_timings(json_path: Path, load_before: list[float] | None = None) -> None:
    """pytest-benchmark's JSON keeps every single timing (tens of MB for microsecond calls);
    the statistics it also stores are what the report and a reader need, plus the tail its
    statistics lack: ``stats["p99"]``, computed here from the raw timings before they go
    (the worst case is ``stats["max"]``). ``load_before`` (the load average before pytest
    started) is kept as ``machine_info["load_average_before"]``."""
    data = json.loads(json_path.read_text())
    for bench_record in data.get("benchmarks", []):
        stats = bench_record.get("stats") or {}
        raw = stats.pop("data", None)
        if raw:
            stats.update(tail_stats(raw))
    if load_before is not None and isinstance(data.get("machine_info"), dict):
        data["machine_info"]["load_average_before"] = list(load_before)
    write_text_atomic(json_path, strict_json(data, indent=1))


@click.command()
@click.option("--report", is_flag=True, help="Also write timing.md and timing.png from the JSON.")
@click.option("--quick", is_flag=True, help="Few rounds per benchmark (~0.1 s each): a fast, noisier run.")
@click.option("--name", help="JSON name under OUT/benchmarks/ (default: the date and time).")
@click.option("-k", "select", metavar="EXPR", help="Only benchmarks matching this pytest -k expression.")
@click.option(
    "--problem",
    "problems",
    multiple=True,
    metavar="SPEC",
    help=f"A problem for the per-problem latency benchmarks (repeatable; default vehicle): "
    f"sets {latency.ENV_PROBLEMS}.",
)
@click.option(
    "--policy",
    "policies",
    multiple=True,
    metavar="PROBLEM=SPEC",
    help=f"A policy the latency benchmarks time on PROBLEM, one of the --problem specs (repeatable; "
    f"e.g. cartpole=rmpc:run/policy.pt): sets {latency.ENV_POLICIES}.",
)
@click.option(
    "--from-json",
    "from_json",
    type=click.Path(path_type=Path),
    help="Skip the run: write the report from this benchmark JSON.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=Path("reports"),
    show_default=True,
    help="Where benchmarks/NAME.json, timing.md and timing.png go.",
)
@click.pass_context
def bench(ctx, report, quick, name, select, problems, policies, from_json, out_dir) -> None:
    """Time exact solvers and RMPC policy backends with pytest-benchmark.

    Runs the suite shipped in harness/timing/benchmarks (pip install 'rmpc-harness[bench]': every
    solver, cold and warm, at N = 1, 3, 5, 7, 10, 15: the core call, the Python wrapper and the
    wall time with the certificate; acados SQP-RTI; every policy backend at the same cycle
    counts; closed loops at N = c = 15; batched throughput; verify with the closed-loop cache
    and solver policies; training time to accuracy; scaling sweeps) and saves the JSON with
    machine info (CPU, load at the start, versions) under OUT/benchmarks/. --report turns it
    into OUT/timing.md (per N: median, p99, worst, IQR, certified share, speed-ups against
    ipopt and the fastest exact solver; the overhead split; the closed-loop table; scaling and
    the performance targets) and OUT/timing.png (time against N, log scale).

    Per-problem latency (-k problem_latency): for every --problem at N = c = its N_max, ipopt,
    fatrop and acados SQP (warm), one acados SQP-RTI step, and every --policy PROBLEM=SPEC at
    batch 1 (torch; native for RMPC), from one closed-loop step; a solver that cannot be built is
    listed in the JSON's "unavailable" with its reason. Every problem and policy is checked
    before the run.

    Timings are only as good as the machine is quiet: check `uptime` first.
    Exit codes: 0 done, 1 a benchmark failed (the JSON and report are still written), 2 bad input.
    """
    quiet = bool((ctx.obj or {}).get("quiet"))
    failed = False
    # every output is checked before the suite runs (minutes): not when its JSON is written
    writable_dir(out_dir, "--out")
    if report or from_json is not None:
        for made in ("timing.md", "timing.png"):
            if (out_dir / made).is_dir():
                raise BadInput(f"--out {out_dir}: {out_dir / made} is a directory")
    if (problems or policies) and from_json is not None:
        raise BadInput("--problem and --policy choose what a run times: they do not go with --from-json")
    env = None  # the latency request, checked now (inherited variables too), not minutes into the run
    requested = problems or policies or {latency.ENV_PROBLEMS, latency.ENV_POLICIES} & set(os.environ)
    if from_json is None and requested:
        env = latency.request_environment(problems, policies, os.environ)
    if from_json is None:
        missing = [m for m in ("pytest", "pytest_benchmark") if importlib.util.find_spec(m) is None]
        if missing:
            raise BadInput(f"harness bench needs {' and '.join(missing)}: pip install 'rmpc-harness[bench]'")
        if name is not None and (not name or "/" in name or name in (".", "..")):
            raise BadInput(f"--name must be a plain file name, got {name!r}")
        json_path = out_dir / "benchmarks" / f"{name or time.strftime('%Y%m%d-%H%M%S')}.json"
        writable_dir(json_path.parent, "--out")
        if json_path.is_dir():
            raise BadInput(f"--out {out_dir}: {json_path} is a directory")
        make_folder(out_dir, json_path.parent, "--out")
        load_before = load_average()
        busy = load_warning({"cpu_count": os.cpu_count(), "load_average_before": load_before})
        if busy:
            click.echo(busy.strip("*"), err=True)
        checkout = (ROOT / "pyproject.toml").is_file()
        done = subprocess.run(
            pytest_command(json_path.resolve(), quick, select, quiet),
            cwd=ROOT if checkout else SUITE,
            env=env,
        )
        if done.returncode == 5:
            raise BadInput(f"no benchmark matches -k {select!r}" if select else "no benchmarks collected")
        failed = done.returncode != 0
        if failed:
            click.echo(f"Error: benchmark run failed (pytest exit {done.returncode})", err=True)
        if not json_path.exists():
            sys.exit(1 if failed else 2)
        drop_raw_timings(json_path, load_before)
        click.echo(f"wrote {json_path}")
        if busy:
            click.echo(busy.strip("*"), err=True)
    else:
        json_path = from_json
        busy = load_warning(load_run(json_path)[0])
        if busy:
            click.echo(busy.strip("*"), err=True)
    if report or from_json is not None:
        md, png, verdict = write_report(json_path, out_dir)
        click.echo(f"wrote {md} and {png}")
        if verdict:
            for solver in ("ipopt", "fatrop"):
                if solver in verdict:
                    v = verdict[solver]
                    click.echo(
                        f"native c=15 vs {solver} N=15: {v['ratio']:.1f}x (target {v['target']:g}x: "
                        f"{'met' if v['met'] else 'NOT met'})"
                    )
    sys.exit(1 if failed else 0)
