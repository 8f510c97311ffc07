"""Closed loop at N = c = 15: the time per control step, and the closed-loop cost it buys.

On the vehicle (its own model as the plant), the sine reference :data:`REFERENCE`, from the
first :data:`STATES` benchmark points' initial states (the default sampler, seed 0), every
controller runs :data:`STEPS` steps through the one simulator
(:func:`harness.simulation.simulate`; :data:`DISABLED_STEPS` under ``--benchmark-disable``, so
``make test`` stays fast). What is timed is the controller's call alone, step by step
(``time.perf_counter`` around ``control``; the plant step and the driver are not), and the
closed-loop cost ``L`` is :func:`harness.simulation.closed_loop_cost` of the same run.

Controllers, each at N = c = 15:

- ``ipopt``, ``acados`` (converged SQP): :class:`harness.simulation.MPCController` on the
  backend's own ``Solver.solve``, warm-started with its shifted previous solution. The
  certificate ``get_solver`` attaches is not part of a controller's step: it is computed
  afterwards (untimed) to count the steps that were not certified optimal (``failed_steps``);
- ``acados-rti``: the same with one SQP-RTI iteration per step (its first step iterates from
  the cold start to convergence, as RTI controllers start: it is in the worst case);
  ``failed_steps`` counts failed QPs;
- ``rmpc native``: the pretrained policy's native kernel, ``NativeRMPC.control`` (only ``pi^c``);
- ``rmpc torch``: the pretrained policy itself through :class:`harness.simulation.PolicyController`
  (single-threaded torch);
- ``rmpc native safe``, ``rmpc torch safe``: either behind the safety layer
  (:mod:`harness.policies.safety`): each step rolls a 15-step candidate out on the model and checks
  it, so its price against the bare policy and against RTI is read off the same run.

``extra_info`` holds the per-step median, 99th percentile and worst case (``step_*_s``), the
mean ``L`` over the initial states and each one's; the report divides by ipopt's ``L``. The
benchmark's own statistics are of the whole run (one round).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from harness.policies.loaders import PRETRAINED
from harness.sampling import parse_reference
from harness.simulation import (
    MPCController,
    PolicyController,
    closed_loop_cost,
    model_step,
    reference_values,
    simulate,
)
from harness.solvers import get_solver, solver_status
from harness.solvers.certificate import Certifier

HORIZON = 15
REFERENCE = "sine:amplitude=1,period=5"
STATES = 3
STEPS = 200
DISABLED_STEPS = 20
SHIPPED = PRETRAINED / "vehicle-rmpc.pt"
CONTROLLERS = (
    "ipopt", "acados", "acados-rti", "rmpc native", "rmpc torch", "rmpc native safe", "rmpc torch safe",
)  # fmt: skip
#: acados SQP converges to ipopt's optimum every step: its L must match ipopt's this closely
SAME_OPTIMUM_L = 1e-4
#: L of each controller run in this session (the acados check compares with ipopt's)
_L: dict[str, float] = {}


class TimedController:
    """A controller whose every ``control`` call is timed (seconds in :attr:`times`)."""

    def __init__(self, controller) -> None:
        self.controller = controller
        self.times: list[float] = []
        self.windows: list[np.ndarray] = []

    def control(self, k, x, ref):
        begin = time.perf_counter()
        u = self.controller.control(k, x, ref)
        self.times.append(time.perf_counter() - begin)
        self.windows.append(ref[0])
        return u


class KernelController:
    """``NativeRMPC.control`` for the one state: the kernel computes only ``pi^c``."""

    def __init__(self, native) -> None:
        self.native = native

    def control(self, k, x, ref):
        return self.native.control(x[0], ref[0])[None]


@pytest.fixture(scope="module")
def pretrained(bench_problem):
    if not SHIPPED.exists():  # committed with the repository: missing is a broken checkout, not a skip
        pytest.fail(f"no pretrained policy at {SHIPPED} (it is committed with the repository)")
    from harness.policies import load_policy

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield load_policy(f"rmpc:{SHIPPED}", bench_problem)
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def make_controller(bench_problem, pretrained):
    """``make(name) -> (fresh controller factory, certified-or-None)``: backends built once."""
    from harness.policies.native import NativeRMPC
    from harness.policies.safety import SafetyLayer

    built: dict = {}

    def make(name: str):
        if name not in built:
            if name.endswith("safe"):
                native = NativeRMPC(pretrained) if "native" in name else None
                layer = SafetyLayer(native or pretrained)
                built[name] = (layer.controller, None)
            elif name.startswith("rmpc"):
                if name == "rmpc native":
                    native = NativeRMPC(pretrained)
                    built[name] = (lambda: KernelController(native), None)
                else:
                    built[name] = (lambda: PolicyController(pretrained), None)
            else:
                reason = solver_status()[name]
                if reason is not None:  # ipopt comes with CasADi, acados with make: never a skip
                    pytest.fail(f"{name}: {reason}")
                # the backend, without the certificate and with one start per step
                raw = get_solver(name, bench_problem, starts=None).solver
                built[name] = (lambda: MPCController(raw), raw)
        return built[name]

    return make


def failed_steps(problem, raw, runs) -> int:
    """Steps an MPC controller did not solve: not certified optimal (exact) or a failed QP (RTI)."""
    if raw is None:
        return 0
    if not raw.exact:
        return sum(not sol.success for timed, _ in runs for sol in timed.controller.solutions)
    certifier = Certifier(problem)
    failed = 0
    for timed, _ in runs:
        for sol, window in zip(timed.controller.solutions, timed.windows, strict=True):
            cert = certifier.certify(
                sol.x[0], window, sol.u, sol.success, sol.status, sol.bound_violation, sol.defect
            )
            failed += not cert.certified
    return failed


@pytest.mark.parametrize("name", CONTROLLERS, ids=lambda name: f"{name.replace(' ', '-')}-N{HORIZON}")
def test_closed_loop_step(benchmark, bench_problem, bench_points, pretrained, make_controller, name):
    problem = bench_problem
    steps = DISABLED_STEPS if benchmark.disabled else STEPS
    x0 = bench_points[0][:STATES]
    r = reference_values(parse_reference(REFERENCE)[0], problem.dt, steps + HORIZON + 1)
    fresh, raw = make_controller(name)
    step = model_step(problem)
    simulate(fresh(), step, x0[:1], r, 1, HORIZON)  # untimed warm-up: first-call costs (NLP, solver)
    runs = []

    def closed_loops():
        runs.clear()
        for j in range(x0.shape[0]):
            timed = TimedController(fresh())
            runs.append((timed, simulate(timed, step, x0[j : j + 1], r, steps, HORIZON)))

    benchmark.pedantic(closed_loops, rounds=1, iterations=1, warmup_rounds=0)
    times = np.concatenate([timed.times for timed, _ in runs])
    costs = [float(closed_loop_cost(problem, run.x, run.u, r)[0]) for _, run in runs]
    u = np.concatenate([run.u for _, run in runs])
    assert np.all(np.isfinite(costs)) and times.size == STATES * steps
    assert np.all(u >= problem.u_min - 1e-9) and np.all(u <= problem.u_max + 1e-9)
    failed = failed_steps(problem, raw, runs)
    _L[name] = float(np.mean(costs))
    if name == "acados" and "ipopt" in _L:  # the same optimum at every step: the same closed loop
        assert abs(_L[name] / _L["ipopt"] - 1) < SAME_OPTIMUM_L, (_L[name], _L["ipopt"])
    benchmark.group = f"closed loop N={HORIZON}"
    benchmark.extra_info.update(
        kind="closed_loop", backend=name, N=HORIZON, reference=REFERENCE, states=int(x0.shape[0]),
        steps=steps, step_count=int(times.size), step_median_s=float(np.median(times)),
        step_p99_s=float(np.percentile(times, 99)), step_max_s=float(times.max()),
        L_mean=float(np.mean(costs)), L=costs, failed_steps=int(failed),
    )  # fmt: skip
    if name.startswith("rmpc"):
        benchmark.extra_info["policy"] = pretrained.name
