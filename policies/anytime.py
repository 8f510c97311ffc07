"""The anytime controller: as many recurrent cycles as the time budget of a control step allows.

The paper's adaptivity: with a budget ``T`` per step, run cycle after cycle and apply
``pi^k`` for the largest ``k`` whose cycles fit. Cycle and output costs are not known in
advance (the machine is shared, caches are cold or warm), so they are estimated online
from the cycles just run; a cycle starts only if it and the output are expected to fit.

The guarantee, exactly: a step whose last cycle was started because it was expected to fit
overruns its budget by at most that cycle's duration plus the output's, whatever the
costs, the budget or the estimates (less the two estimates that decision used, both >= 0).
Before the output has been timed once (no :meth:`AnytimeController.warm_up`), or when the
output takes longer than its estimate, the output part is real: a 40 us output can exceed
the longest cycle. A budget too small for even the first ``min_cycles`` cycles gives a
*forced* step: those cycles and the output run anyway (a control is always returned), so
it ends ``start + min_cycles cycles + output`` after it began, and it runs nothing beyond
them (a 2 us budget with 10 us cycles overruns by more than a cycle). ``tests/test_anytime.py``
checks both on a fake clock: any costs from 0 to 1 ms (the rule is scale-free), budgets from
0 to inf, outputs longer than cycles, any ``min_cycles``, with and without warm-up.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from harness.policies.base import Policy, PolicyError, to_bounds


@runtime_checkable
class RecurrentStepper(Protocol):
    """A recurrent policy evaluated one cycle at a time, for one state (batch 1)."""

    max_cycles: int

    def start(self, x0: np.ndarray) -> None:
        """``h_0 = 0`` for the state ``x0 (n_x,)``."""

    def cycle(self, r: np.ndarray) -> None:
        """``h_c`` from ``h_{c-1}`` and the reference ``r_c (n_r,)``."""

    def output(self) -> np.ndarray:
        """``pi^c = mid + half tanh(head(h_c))`` (in ``[u_min, u_max]``) for the current ``c``, ``(n_u,)``."""


class CostEstimate:
    """Online estimate of a duration: smoothed mean plus four smoothed deviations.

    The rule TCP uses for its retransmission timeout (Jacobson/Karels): it follows a
    drifting cost within a few samples and stays above the usual jitter, so an
    estimate is rarely too low, and never for long. Samples are capped at
    ``spike_cap`` times the current estimate first: on a shared machine a cycle that
    was preempted takes a scheduler time slice (milliseconds), which says nothing
    about the next cycle and would otherwise starve the following steps. A lasting
    slow-down is still followed (the estimate can grow by ``spike_cap`` per sample). While the
    estimate is 0 (a clock too coarse to see a cycle) nothing is capped, or it would stay 0.
    """

    def __init__(self, initial_s: float | None = None, gain: float = 0.125, spike_cap: float = 2.0) -> None:
        if initial_s is not None and not initial_s >= 0:
            raise PolicyError(f"initial cost estimate must be >= 0 seconds, got {initial_s}")
        if not 0 < gain <= 1 or not spike_cap >= 1:
            raise PolicyError(
                f"cost estimate needs 0 < gain <= 1 and spike_cap >= 1, got {gain}, {spike_cap}"
            )
        self.mean = initial_s
        self.deviation = 0.0 if initial_s is None else initial_s / 2
        self.gain = gain
        self.spike_cap = spike_cap
        #: expected worst case; 0 before the first sample (the first cycle always runs)
        self.value = 0.0 if initial_s is None else 3 * initial_s

    def update(self, seconds: float) -> None:
        if self.mean is None:
            self.mean, self.deviation = seconds, seconds / 2
        else:
            if self.value > 0:
                seconds = min(seconds, self.spike_cap * self.value)
            self.deviation += self.gain * (abs(seconds - self.mean) - self.deviation)
            self.mean += self.gain * (seconds - self.mean)
        self.value = self.mean + 4 * self.deviation


@dataclass(frozen=True)
class StepRecord:
    """What one control step did: ``cycles`` = k, and where the time went."""

    cycles: int
    elapsed_s: float
    budget_s: float
    longest_cycle_s: float
    #: the last cycle ran only because ``min_cycles`` requires it, not expected to fit (no guarantee)
    forced: bool = False
    #: the durations :attr:`bound_s` is made of
    last_cycle_s: float = 0.0
    output_s: float = 0.0

    @property
    def missed(self) -> bool:
        """The control came later than the budget."""
        return self.elapsed_s > self.budget_s

    @property
    def overrun_s(self) -> float:
        return max(0.0, self.elapsed_s - self.budget_s)

    @property
    def bound_s(self) -> float | None:
        """The guaranteed bound on :attr:`overrun_s`: the last cycle plus the output (None if forced)."""
        return None if self.forced else self.last_cycle_s + self.output_s


class AnytimeController:
    """Runs a :class:`RecurrentStepper` for as many cycles as fit a budget and applies ``pi^k``.

    ``clock`` is a monotonic clock in seconds (injectable for deterministic tests). At
    least ``min_cycles`` cycles always run: a control is always returned, possibly late
    (the step is then marked ``forced``; the module doc states what is guaranteed).
    """

    def __init__(
        self,
        stepper: RecurrentStepper,
        clock: Callable[[], float] = time.perf_counter,
        min_cycles: int = 1,
        cycle_estimate: CostEstimate | None = None,
        output_estimate: CostEstimate | None = None,
    ) -> None:
        if not 1 <= min_cycles <= stepper.max_cycles:
            raise PolicyError(f"min_cycles must be in 1..{stepper.max_cycles}, got {min_cycles}")
        self.stepper = stepper
        self.clock = clock
        self.min_cycles = min_cycles
        self.cycle_cost = cycle_estimate or CostEstimate()
        self.output_cost = output_estimate or CostEstimate()

    def warm_up(self, x0: np.ndarray, ref: np.ndarray, steps: int = 3) -> None:
        """Seed the cost estimates with a few unbudgeted steps, as a controller does before it starts.

        Until the output has been timed once its cost is unknown, and the first budgeted
        step could overrun by the output on top of one cycle.
        """
        for _ in range(steps):
            self.control(x0, ref, budget_s=np.inf)

    def control(self, x0: np.ndarray, ref: np.ndarray, budget_s: float) -> tuple[np.ndarray, StepRecord]:
        """``pi^k(x0, r_1..r_k)`` with the largest ``k <= len(ref)`` that fits ``budget_s`` (inf: all)."""
        ref = np.asarray(ref, dtype=float)
        if ref.ndim != 2 or ref.shape[0] < self.min_cycles:
            raise PolicyError(
                f"ref must be (C, n_r) with C >= min_cycles = {self.min_cycles}, got {ref.shape}"
            )
        if not budget_s >= 0:
            raise PolicyError(f"budget_s must be >= 0 seconds (inf: no budget), got {budget_s}")
        limit = min(self.stepper.max_cycles, ref.shape[0])
        clock, step = self.clock, self.stepper
        t0 = clock()
        step.start(x0)
        k, longest, took, forced = 0, 0.0, 0.0, False
        cycle_cost, reserve = self.cycle_cost, self.output_cost.value
        now = clock()
        while k < limit:  # every clock interval is charged to a cycle, or to the output
            late = now - t0 + cycle_cost.value + reserve > budget_s
            if late and k >= self.min_cycles:
                break
            forced = late  # of the cycle about to run: the last one's decides what is guaranteed
            step.cycle(ref[k])
            k += 1
            after = clock()
            took = after - now
            cycle_cost.update(took)
            if took > longest:
                longest = took
            now = after
        u = step.output()
        end = clock()
        self.output_cost.update(end - now)
        return u, StepRecord(k, end - t0, budget_s, longest, forced, took, end - now)


def recurrent_stepper(policy: Policy, backend: str = "auto") -> RecurrentStepper:
    """A stepper for an RMPC policy: ``native`` (compiled C), ``torch``, or ``auto`` (native if it builds).

    Wrappers that keep the wrapped policy as ``.policy`` (e.g. a bounds monitor) are unwrapped.
    """
    from harness.policies.rmpc import RMPCPolicy

    inner = policy
    while not isinstance(inner, RMPCPolicy) and hasattr(inner, "policy"):
        inner = inner.policy
    if not isinstance(inner, RMPCPolicy):
        raise PolicyError(f"the anytime controller needs a recurrent (rmpc) policy, got {policy.name!r}")
    if backend in ("auto", "native"):
        from harness.policies.native import NativeError, NativeRMPC

        try:
            return NativeRMPC(inner)
        except NativeError:
            if backend == "native":
                raise
    elif backend != "torch":
        raise PolicyError(f"unknown stepper backend {backend!r}; use auto, native or torch")
    return TorchStepper(inner)


class TorchStepper:
    """One GRU cycle per call through the policy's own torch modules (slow, but needs no compiler)."""

    def __init__(self, policy: Policy) -> None:
        import torch

        self.torch = torch
        self.policy = policy
        self.net = policy.net
        self.max_cycles = policy.max_cycles
        self._x = None
        self._h = None

    def start(self, x0: np.ndarray) -> None:
        torch = self.torch
        with torch.no_grad():
            self._x = self.net.x_norm(torch.as_tensor(np.asarray(x0), dtype=torch.float32)).view(1, 1, -1)
        self._h = None

    def cycle(self, r: np.ndarray) -> None:
        torch = self.torch
        with torch.no_grad():
            rn = self.net.r_norm(torch.as_tensor(np.asarray(r), dtype=torch.float32)).view(1, 1, -1)
            _, self._h = self.net.gru(torch.cat([self._x, rn], dim=-1), self._h)

    def output(self) -> np.ndarray:
        with self.torch.no_grad():
            return to_bounds(self.policy, self.net.output(self._h[0, 0]).double().numpy())
