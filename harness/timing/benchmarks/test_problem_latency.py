"""Per-problem batch-1 latency at N = c = N_max: exact solvers, acados SQP-RTI and learned policies.

What it times is set by two environment variables (``harness bench --problem SPEC --policy
PROBLEM=SPEC`` sets them; parsed and checked by :mod:`harness.timing.latency`):

- ``HARNESS_BENCH_PROBLEMS``: problem specs separated by ``;``, e.g.
  ``chain:masses=3;chain:masses=5;cartpole`` (default ``vehicle``, so ``make test`` runs it cheaply);
- ``HARNESS_BENCH_POLICIES``: JSON ``{problem spec: [policy spec, ...]}``, the keys spelled as in
  ``HARNESS_BENCH_PROBLEMS``, e.g. ``{"cartpole": ["rmpc:runs/cp.pt", "mlp:runs/cp-mlp.pt"]}``;
  unset: the shipped ``rmpc:pretrained/NAME`` of a problem spelled NAME, if there is one.

Per problem, on the :data:`~harness.timing.benchmarks.conftest.POINTS` points of its default sampler
(seed 0), one closed-loop step in (:func:`~harness.timing.benchmarks.test_solver_timing.closed_loop_step`:
ipopt solves each point, its first control is applied, and the timed problem is the one at
``x_1``, warm-started with the shifted solution, as an MPC closed loop is), at N = c = N_max:

- ``ipopt``, ``fatrop``: the ``nlpsol`` call alone (as ``test_solver_timing``'s core rows);
- ``acados`` (converged SQP) and ``acados-rti`` (one SQP-RTI iteration): the generated solver's
  call alone, each point loaded beforehand (untimed);
- every policy at batch 1: ``torch`` (``policy.controls`` for one state, every column, one torch
  thread) and ``native`` (``NativeRMPC.control`` or ``NativeMLP.control``, only ``pi^c``); a policy
  behind the safety layer (``safe:SPEC``) is timed by its closed-loop step (:class:`SafeStep`), over
  torch or over the native kernel.

A solver's accuracy is recorded, not asserted (a solver that misses the optimum on a problem is
a result of the benchmark): ``reached_rate`` (share of points within ``U_TOL`` of ipopt's optimum),
``max_du_from_optimum``, ``not_success_flagged``, ``certified_rate`` for exact solvers (the share
whose ``get_solver(...).solve`` of the same problem from the same start is certified optimal) and
``qp_success_rate`` for RTI. A policy's controls must be finite and within the bounds; its
distance from the optimum is recorded too. In a timing run (``harness bench``, the benchmark
enabled) a solver or native kernel that cannot be built here is skipped with the reason and
recorded in the JSON's ``"unavailable"`` list (:data:`~harness.timing.benchmarks.conftest.UNAVAILABLE`);
in the test run (``--benchmark-disable``: ``make``'s setup, the default problem and its committed
policy) it fails instead, since ``make`` installs acados and the machine has a C compiler. A policy
with no native kernel at all (not RMPC, mlp or stepmlp) is skipped in both; ipopt, the reference,
must build.

``extra_info``: ``kind="problem_latency"``, ``role`` (solver | rti | policy), ``problem`` (the
spec as asked), ``problem_spec``, ``label``, ``backend``, ``n_x``, ``n_u``, ``N``, ``points``,
``start`` (solvers), ``policy``, ``batch``, ``columns`` (policies). Read by
:func:`harness.timing.latency.problem_latency`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from harness.policies.mlp import MLPPolicy
from harness.policies.native import NativeError, NativeRMPC
from harness.policies.native_mlp import NativeMLP
from harness.policies.rmpc import RMPCPolicy
from harness.policies.safety import SafetyLayer
from harness.policies.stepmlp import StepMLPPolicy
from harness.problems import Problem, get_problem
from harness.solvers import SolverError, get_solver, solver_status
from harness.timing.benchmarks.conftest import UNAVAILABLE, sample_points
from harness.timing.benchmarks.test_policy_timing import single_thread  # noqa: F401 (a fixture, used by name)
from harness.timing.benchmarks.test_solver_timing import (
    U_TOL,
    acados_cases,
    acados_errors,
    certified_rate,
    certified_solutions,
    closed_loop_step,
    core_call_errors,
    solve_arguments,
    time_generated_call,
)
from harness.timing.latency import (
    BACKENDS,
    ENV_POLICIES,
    ENV_PROBLEMS,
    EXACT,
    KIND,
    RTI,
    load_latency_policy,
    parse_policies,
    parse_problems,
)

PROBLEMS = parse_problems(os.environ.get(ENV_PROBLEMS))
POLICIES = parse_policies(os.environ.get(ENV_POLICIES), PROBLEMS)
SOLVER_CASES = [pytest.param(p, name, id=f"{p}-{name}") for p in PROBLEMS for name in (*EXACT, RTI)]
POLICY_CASES = [
    pytest.param(p, spec, backend, id=f"{p}-{spec.partition(':')[0]}{i}-{backend}")
    for p in PROBLEMS
    for i, spec in enumerate(POLICIES.get(p, []))
    for backend in BACKENDS
]


def build_solver(problem: Problem, name: str) -> Any:
    """``get_solver(name, problem)`` with its N_max problem built, or (a str) why it cannot be here."""
    reason = solver_status().get(name)
    if reason is not None:
        return reason
    try:
        solver = get_solver(name, problem, starts=None)  # one solve from one start: what is timed
        if name.startswith("acados"):
            solver.solver.prepare([problem.N_max])
        else:
            solver._nlp(problem.N_max)
    except SolverError as err:
        return str(err).partition("\n")[0]
    return solver


class SafeStep:
    """A safety layer's deployed step for one state, ``control(x (n_x,), ref (c, n_r)) -> u``: its
    closed-loop controller's (the candidate rolled out and checked), not its memoryless
    ``controls``, which checks a candidate for every column."""

    def __init__(self, layer: SafetyLayer) -> None:
        self.controller = layer.controller()

    def control(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        return self.controller.control(0, x[None], ref[None])[0]


def build_native(policy: Any) -> Any:
    """The policy's native kernel (RMPC's GRU, or the mlp and stepmlp networks; a safety layer over
    its policy's kernel), or (a str) why there is none."""
    if isinstance(policy, SafetyLayer):
        inner = build_native(policy.policy)
        return inner if isinstance(inner, str) else SafeStep(SafetyLayer(inner))
    if not isinstance(policy, RMPCPolicy | MLPPolicy | StepMLPPolicy):
        return f"no native kernel for {type(policy).__name__} (RMPC, mlp and stepmlp have one)"
    try:
        return NativeRMPC(policy) if isinstance(policy, RMPCPolicy) else NativeMLP(policy)
    except NativeError as err:
        return str(err).partition("\n")[0]


@dataclass
class Case:
    """One problem's timed step (the points one closed-loop step in, ipopt's optimum) and what was
    built for it: solvers, policies, kernels (a str is why one could not be built)."""

    spec: str
    problem: Problem
    rows: list[tuple]
    built: dict[tuple[str, str], Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return self.problem.N_max

    def info(self, label: str, role: str, backend: str) -> dict[str, Any]:
        pb = self.problem
        return {
            "kind": KIND,
            "role": role,
            "problem": self.spec,
            "problem_spec": pb.spec,
            "label": label,
            "backend": backend,
            "n_x": pb.n_x,
            "n_u": pb.n_u,
            "N": self.horizon,
            "points": len(self.rows),
        }

    def get(
        self,
        key: tuple[str, str],
        make: Callable[[], Any],
        label: str,
        role: str,
        backend: str,
        required: bool,
    ) -> Any:
        """``make()`` once per key; when it cannot be built, the reason is recorded and the test fails
        if the thing is ``required``, else is skipped."""
        if key not in self.built:
            self.built[key] = make()
        value = self.built[key]
        if isinstance(value, str):
            record = {**self.info(label, role, backend), "reason": value}
            if record not in UNAVAILABLE:
                UNAVAILABLE.append(record)
            if required:
                pytest.fail(f"{label} on {self.spec}: {value}")
            pytest.skip(f"{label} on {self.spec}: {value}")
        return value


@pytest.fixture(scope="module")
def latency_case():
    """``get(spec) -> Case``, built once per problem (sampling and ipopt's solves are not timed)."""
    cases: dict[str, Case] = {}

    def get(spec: str) -> Case:
        if spec not in cases:
            problem = get_problem(spec)
            ipopt = build_solver(problem, "ipopt")
            assert not isinstance(ipopt, str), f"ipopt, the reference, on {spec}: {ipopt}"
            n = problem.N_max
            rows = closed_loop_step(ipopt, *sample_points(problem, n + 1), n)
            cases[spec] = Case(spec, problem, rows, {("solver", "ipopt"): ipopt})
        return cases[spec]

    return get


@pytest.mark.parametrize("spec, name", SOLVER_CASES)
def test_solver_latency(benchmark, request, latency_case, spec, name):
    case = latency_case(spec)
    role, label = ("rti" if name == RTI else "solver"), f"{name} (warm)"
    horizon, rows = case.horizon, case.rows
    solver = case.get(
        ("solver", name), lambda: build_solver(case.problem, name), label, role, name, benchmark.disabled
    )
    if name.startswith("acados"):
        cases = acados_cases(rows, horizon, "warm", case.problem.n_x)
        errors, flagged = acados_errors(solver.solver, cases, horizon)

        def timed():
            time_generated_call(benchmark, request, solver.solver, cases, horizon)
    else:
        arguments = solve_arguments(solver, rows, horizon, "warm")
        errors, flagged = core_call_errors(solver, arguments, horizon)
        fn, points = solver._nlp(horizon)[0], itertools.cycle([args for args, _ in arguments])

        def timed():
            benchmark(lambda: fn(**next(points)))

    info = case.info(label, role, name)
    info.update(
        start="warm", not_success_flagged=flagged, reached_rate=float(np.mean(np.array(errors) < U_TOL)),
        max_du_from_optimum=max(errors), median_du_from_optimum=float(np.median(errors)),
    )  # fmt: skip
    if role == "rti":
        info["qp_success_rate"] = 1 - flagged / len(rows)
    else:
        info["certified_rate"] = certified_rate(certified_solutions(solver, rows, horizon, "warm"))
    benchmark.group = f"latency {spec}"
    benchmark.extra_info.update(info)
    timed()


@pytest.mark.usefixtures("single_thread")
@pytest.mark.parametrize("spec, policy_spec, backend", POLICY_CASES)
def test_policy_latency(benchmark, latency_case, spec, policy_spec, backend):
    case = latency_case(spec)
    pb, label = case.problem, f"{policy_spec} ({backend})"

    def built(what: str, make: Callable[[], Any], required: bool) -> Any:
        return case.get((what, policy_spec), make, label, "policy", backend, required)

    policy = built("policy", lambda: load_latency_policy(pb, policy_spec), benchmark.disabled)
    if backend == "native":  # a learned policy has a kernel: one not built here is missing a compiler
        kernel = benchmark.disabled and isinstance(policy, RMPCPolicy | MLPPolicy | StepMLPPolicy)
        call = built("native", lambda: build_native(policy), kernel).control
        inputs = [(x1, ref1) for x1, ref1, *_ in case.rows]
    elif isinstance(policy, SafetyLayer):
        call, inputs = SafeStep(policy).control, [(x1, ref1) for x1, ref1, *_ in case.rows]
    else:
        call, inputs = policy.controls, [(x1[None], ref1[None]) for x1, ref1, *_ in case.rows]
    u = np.array([np.ravel(call(*args))[-pb.n_u :] for args in inputs])  # the applied control, pi^c
    assert np.all(np.isfinite(u)), f"{label} on {spec}: non-finite controls at c = {case.horizon}"
    assert np.all(u >= pb.u_min - 1e-9) and np.all(u <= pb.u_max + 1e-9), f"{label} on {spec}: out of bounds"
    du = np.abs(u - np.array([u_opt[0] for *_, u_opt in case.rows])).max(axis=1)
    info = case.info(label, "policy", backend)
    info.update(
        policy=policy_spec, batch=1, columns="last" if backend == "native" else "all",
        max_du_from_optimum=float(du.max()), median_du_from_optimum=float(np.median(du)),
    )  # fmt: skip
    benchmark.group = f"latency {spec}"
    benchmark.extra_info.update(info)
    points = itertools.cycle(inputs)
    benchmark(lambda: call(*next(points)))
