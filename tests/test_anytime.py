"""The anytime controller against a fake clock: its budget guarantee, and more time -> more cycles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.anytime import AnytimeController, CostEstimate, RecurrentStepper
from policies.base import PolicyError

MAX_CYCLES = 15


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class FakeStepper:
    """Each call advances the fake clock by its cost; ``output`` returns the number of cycles run."""

    def __init__(self, clock: FakeClock, cycle_costs, start_cost=1e-6, output_cost=2e-6) -> None:
        self.clock, self.costs = clock, iter(cycle_costs)
        self.start_cost, self.output_cost = start_cost, output_cost
        self.max_cycles = MAX_CYCLES
        self.c = 0

    def start(self, x0):
        self.clock.now += self.start_cost
        self.c = 0

    def cycle(self, r):
        self.clock.now += next(self.costs)
        self.c += 1

    def output(self):
        self.clock.now += self.output_cost
        return np.array([float(self.c)])


def controller(cycle_costs, **kwargs) -> tuple[AnytimeController, FakeStepper]:
    clock = FakeClock()
    stepper = FakeStepper(clock, cycle_costs, **kwargs)
    return AnytimeController(stepper, clock=clock), stepper


X0, REF = np.zeros(4), np.zeros((MAX_CYCLES, 1))


def test_fake_stepper_is_a_recurrent_stepper():
    assert isinstance(FakeStepper(FakeClock(), []), RecurrentStepper)


@settings(max_examples=150, deadline=None)
@given(
    costs=st.lists(st.floats(1e-6, 50e-6), min_size=1, max_size=30),
    budgets=st.lists(st.floats(3e-6, 400e-6), min_size=1, max_size=20),
)
def test_never_exceeds_the_budget_by_more_than_one_cycle(costs, budgets):
    """Cycle costs jump around arbitrarily (cycled); the overrun is at most the longest cycle run."""
    ctrl, _ = controller(iter(np.resize(costs, 100_000)))
    ctrl.warm_up(X0, REF)
    for budget in budgets:
        u, rec = ctrl.control(X0, REF, budget)
        assert 1 <= rec.cycles <= MAX_CYCLES
        assert u[0] == rec.cycles  # pi^k is applied for the k recorded
        assert rec.overrun_s <= rec.longest_cycle_s + 1e-15


def test_more_time_gives_more_cycles():
    cycle = 10e-6
    ctrl, stepper = controller(iter([cycle] * 100_000))
    ctrl.warm_up(X0, REF)
    budgets = np.linspace(15e-6, 200e-6, 60)
    ks = [ctrl.control(X0, REF, b)[1].cycles for b in budgets]
    assert np.all(np.diff(ks) >= 0), ks
    assert ks[0] == 1 and ks[-1] == MAX_CYCLES
    # with a steady cost it uses the budget up to one cycle: k is the most that fits, or one less
    fixed = stepper.start_cost + stepper.output_cost
    most = np.minimum(MAX_CYCLES, np.floor((budgets - fixed) / cycle + 1e-9)).astype(int)
    assert np.all(np.asarray(ks) >= np.maximum(1, most - 1)), (ks, most.tolist())
    assert np.all(np.asarray(ks) <= np.maximum(1, most))


def test_steady_cost_never_misses():
    ctrl, _ = controller(iter([10e-6] * 100_000))
    ctrl.warm_up(X0, REF)
    records = [ctrl.control(X0, REF, b)[1] for b in np.linspace(15e-6, 200e-6, 40)]
    assert not any(r.missed for r in records)


def test_a_slow_cycle_overruns_by_at_most_that_cycle():
    ctrl, _ = controller(iter([10e-6] * 50 + [80e-6] + [10e-6] * 100))
    ctrl.warm_up(X0, REF)  # 45 cycles; the slow one comes at cycle 6 of the next step
    _, rec = ctrl.control(X0, REF, 100e-6)
    assert rec.missed and rec.longest_cycle_s == pytest.approx(80e-6)
    assert rec.overrun_s <= rec.longest_cycle_s


def test_references_limit_the_cycles():
    ctrl, _ = controller(iter([1e-6] * 1000))
    _, rec = ctrl.control(X0, REF[:4], 1.0)
    assert rec.cycles == 4


def test_min_cycles_must_be_possible():
    with pytest.raises(PolicyError, match="min_cycles"):
        AnytimeController(FakeStepper(FakeClock(), []), min_cycles=16)


def test_cost_estimate_follows_a_drift():
    est = CostEstimate()
    assert est.value == 0.0
    for _ in range(50):
        est.update(10.0)
    assert 10.0 <= est.value < 10.1
    for _ in range(50):
        est.update(20.0)
    assert 20.0 <= est.value < 20.5


def test_a_budget_below_one_cycle_forces_one_and_says_so():
    ctrl, _ = controller(iter([10e-6] * 1000))
    ctrl.warm_up(X0, REF)
    _, rec = ctrl.control(X0, REF, 5e-6)
    assert rec.cycles == 1 and rec.forced and rec.missed
    _, rec = ctrl.control(X0, REF, 50e-6)
    assert not rec.forced and not rec.missed


def test_one_preempted_cycle_does_not_starve_the_next_steps():
    est = CostEstimate()
    for _ in range(50):
        est.update(10e-6)
    est.update(4e-3)  # a scheduler time slice
    assert est.value < 60e-6
    for _ in range(20):
        est.update(10e-6)
    assert est.value < 20e-6
