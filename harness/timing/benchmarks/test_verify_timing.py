"""End-to-end verify time where users wait: the exact-MPC closed-loop cache and solver policies.

``verify_cache``: the shipped vehicle policy is verified (checks ``closed_loop`` and ``plant``,
the default plants) with an empty closed-loop cache, then *another* policy of the same size (the
shipped weights, each perturbed by 1%, so its controls differ and its inference costs the same)
with identical closed-loop settings. The second run solves no exact MPC: ``speedup`` is
``first_s / second_s`` (target >= 5), and ``identical`` says that both reports' MPC rows (mean L,
failed solves per c) and MPC trajectories are the same bits.

``solver_policy_verify``: ``verify --policy solver:ipopt --initial-states 5`` with every default
(checks ``all``, 200 steps, c = 1..15, default plants, no cache) on a 24-point dataset, the run that
took more than 10 minutes when solver policies solved every column (target: < 120 s). Its baseline
is the same policy asked for every column (``column_selective`` hidden), on a smaller run
(``baseline_initial_states``, ``baseline_steps``, closed loop at c = 1..15) beside the
column-selective one on that same run, each timed over its policy closed loop alone (the MPC
loops are shared); ``identical`` says their closed-loop controls are equal.

Under ``--benchmark-disable`` (``make test``) both run tiny so the plumbing is still exercised.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from harness import build_dataset, verify
from harness.machine import load_average
from harness.policies import load_policy
from harness.policies.checkpoint import load_checkpoint, save_checkpoint
from harness.policies.loaders import PRETRAINED

SHIPPED = PRETRAINED / "vehicle-rmpc.pt"
#: closed-loop settings of the cache benchmark (full run, and under --benchmark-disable)
CACHE_RUN = {"initial_states": 8, "steps": 100, "cycles": [1, 5, 10, 15]}
CACHE_RUN_DISABLED = {"initial_states": 2, "steps": 8, "cycles": [3]}
SOLVER_RUN = {"initial_states": 5}
SOLVER_RUN_DISABLED = {"initial_states": 1, "steps": 5, "cycles": [1, 2], "horizons": [1, 2]}
BASELINE_RUN = {"initial_states": 1, "steps": 20, "cycles": list(range(1, 16))}
BASELINE_RUN_DISABLED = {"initial_states": 1, "steps": 3, "cycles": [1, 2]}
DATASET_POINTS = 24


def perturbed_policy(path: Path, scale: float = 0.01, seed: int = 0) -> str:
    """The shipped checkpoint with every network weight (not the bounds or the input scaling)
    multiplied by ``1 + scale * N(0, 1)``: another policy of the same size."""
    ckpt = load_checkpoint(SHIPPED)
    gen = torch.Generator().manual_seed(seed)
    ckpt.weights = {
        k: (v * (1 + scale * torch.randn(v.shape, generator=gen))) if k.startswith(("gru.", "head.")) else v
        for k, v in ckpt.weights.items()
    }
    save_checkpoint(path, ckpt)
    return f"rmpc:{path}"


def closed_loop_sections(report) -> dict[str, object]:
    """The closed_loop section and each plant's, by plant spec."""
    found = {"model": report.sections["closed_loop"]}
    if "plant" in report.sections:
        found.update(report.sections["plant"].details["plants"])
    return found


def mpc_rows(report) -> list[tuple]:
    return [
        (plant, row["c"], row["L_mpc_mean"], row["mpc_failed_solves"])
        for plant, section in closed_loop_sections(report).items()
        for row in section.details["cycles"]
    ]


def same_mpc_trajectories(a: Path, b: Path) -> bool:
    files = sorted(p.name for p in a.glob("*_trajectories.npz"))
    if not files or files != sorted(p.name for p in b.glob("*_trajectories.npz")):
        return False
    for name in files:
        x, y = np.load(a / name), np.load(b / name)
        if not (np.array_equal(x["x_mpc"], y["x_mpc"]) and np.array_equal(x["u_mpc"], y["u_mpc"])):
            return False
    return True


def test_verify_cache(benchmark, tmp_path):
    settings = CACHE_RUN_DISABLED if benchmark.disabled else CACHE_RUN
    common = {**settings, "mpc_cache": tmp_path / "cache", "progress": False}
    other = perturbed_policy(tmp_path / "other.pt")
    times = {}

    def first_then_second():
        start = time.perf_counter()
        times["first_report"] = verify(
            f"rmpc:{SHIPPED}", None, ["closed_loop", "plant"], tmp_path / "a", **common
        )
        times["first"] = time.perf_counter() - start
        start = time.perf_counter()
        times["second_report"] = verify(other, None, ["closed_loop", "plant"], tmp_path / "b", **common)
        times["second"] = time.perf_counter() - start

    benchmark.pedantic(first_then_second, rounds=1, iterations=1)
    first, second = times["first_report"], times["second_report"]
    a = np.load(tmp_path / "a" / "closed_loop_trajectories.npz")
    b = np.load(tmp_path / "b" / "closed_loop_trajectories.npz")
    assert not np.array_equal(a["u_policy"], b["u_policy"]), "the second policy must be another policy"
    identical = mpc_rows(first) == mpc_rows(second) and same_mpc_trajectories(tmp_path / "a", tmp_path / "b")
    assert identical, "the cached exact-MPC closed loops differ from the solved ones"
    sources = [s.details["mpc_source"] for s in closed_loop_sections(second).values()]
    assert all(list(src) != ["solved"] and all(k.startswith("cache ") for k in src) for src in sources)
    benchmark.extra_info.update(
        {
            "kind": "verify_cache",
            "first_s": times["first"],
            "second_s": times["second"],
            "speedup": times["first"] / times["second"],
            "target_speedup": 5.0,
            "checks": ["closed_loop", "plant"],
            "plants": first.options["plants"],
            "identical": identical,
            "load_average": load_average(),
            **{k: v for k, v in settings.items()},
        }
    )


class AllColumns:
    """A policy that hides ``column_selective``: asked for every column, as before the protocol."""

    def __init__(self, policy) -> None:
        self.policy, self.name, self.problem, self.max_cycles = (
            policy,
            policy.name,
            policy.problem,
            policy.max_cycles,
        )

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return self.policy.controls(x0, ref)


def test_solver_policy_verify(benchmark, tmp_path):
    off = benchmark.disabled
    run, base_run = (SOLVER_RUN_DISABLED, BASELINE_RUN_DISABLED) if off else (SOLVER_RUN, BASELINE_RUN)
    data = tmp_path / "data"
    build_dataset(
        data, "vehicle", horizons=run.get("horizons", range(1, 16)), samples=DATASET_POINTS, progress=False
    )
    times = {}

    def full_run():
        start = time.perf_counter()
        times["report"] = verify(
            "solver:ipopt", data, "all", tmp_path / "full", mpc_cache=False, progress=False, **run
        )
        times["full"] = time.perf_counter() - start

    benchmark.pedantic(full_run, rounds=1, iterations=1)
    policy = load_policy("solver:ipopt", "vehicle")
    small = {**base_run, "mpc_cache": tmp_path / "cache", "progress": False, "problem": "vehicle"}
    for name, pol in (("selective", policy), ("all_columns", AllColumns(policy))):
        report = verify(pol, None, ["closed_loop"], tmp_path / name, **small)
        times[name] = report.sections["closed_loop"].details["wall_time_s"]["policy"]
    a = np.load(tmp_path / "selective" / "closed_loop_trajectories.npz")
    b = np.load(tmp_path / "all_columns" / "closed_loop_trajectories.npz")
    identical = bool(
        np.array_equal(a["u_policy"], b["u_policy"]) and np.array_equal(a["x_policy"], b["x_policy"])
    )
    assert identical, "asking for one column changed the solver policy's closed-loop controls"
    assert times["report"].complete
    benchmark.extra_info.update(
        {
            "kind": "solver_policy_verify",
            "column_selective_s": times["full"],
            "target_s": 120.0,
            "initial_states": run["initial_states"],
            "dataset_points": DATASET_POINTS,
            "checks": times["report"].planned,
            "passed": times["report"].passed,
            "baseline_initial_states": base_run["initial_states"],
            "baseline_steps": base_run["steps"],
            "baseline_column_selective_s": times["selective"],
            "all_columns_s": times["all_columns"],
            "baseline_speedup": times["all_columns"] / times["selective"],
            "identical": identical,
            "load_average": load_average(),
        }
    )
