"""The anytime controller against a fake clock: its budget guarantee, and more time -> more cycles."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from harness.policies.anytime import AnytimeController, CostEstimate, RecurrentStepper
from harness.policies.base import PolicyError
from hypothesis import given, settings
from hypothesis import strategies as st

MAX_CYCLES = 15
#: the fake stepper's default start and output costs
START_S, OUTPUT_S = 1e-6, 2e-6


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class FakeStepper:
    """Each call advances the fake clock by its cost; ``output`` returns the number of cycles run.

    Cycle and output costs are iterables (each call takes the next value), so they may jump
    around; ``charged`` is what the last step was charged: start, each cycle, output.
    """

    def __init__(self, clock: FakeClock, cycle_costs, start_cost=START_S, output_cost=OUTPUT_S) -> None:
        self.clock, self.costs = clock, iter(cycle_costs)
        self.start_cost = start_cost
        self.output_costs = itertools.repeat(output_cost) if np.isscalar(output_cost) else iter(output_cost)
        self.max_cycles = MAX_CYCLES
        self.c = 0
        self.charged: dict = {}

    def start(self, x0):
        self.clock.now += self.start_cost
        self.c = 0
        self.charged = {"start": self.start_cost, "cycles": [], "output": None}

    def cycle(self, r):
        cost = next(self.costs)
        self.clock.now += cost
        self.charged["cycles"].append(cost)
        self.c += 1

    def output(self):
        cost = next(self.output_costs)
        self.clock.now += cost
        self.charged["output"] = cost
        return np.array([float(self.c)])


def controller(cycle_costs, min_cycles=1, **kwargs) -> tuple[AnytimeController, FakeStepper]:
    clock = FakeClock()
    stepper = FakeStepper(clock, cycle_costs, **kwargs)
    return AnytimeController(stepper, clock=clock, min_cycles=min_cycles), stepper


X0, REF = np.zeros(4), np.zeros((MAX_CYCLES, 1))
#: the fake clock's float rounding (its values stay below ~1 s): far below any cost drawn
ROUNDING_S = 1e-12


def test_fake_stepper_is_a_recurrent_stepper():
    assert isinstance(FakeStepper(FakeClock(), []), RecurrentStepper)


def assert_guarantee(rec, stepper, budget, min_cycles, limit, reserve=0.0) -> None:
    """The module doc's guarantee for one step, checked against what the fake clock charged.

    ``reserve`` is the output estimate the step started with: the output counts only beyond it.
    """
    charged = stepper.charged
    assert min_cycles <= rec.cycles <= limit and len(charged["cycles"]) == rec.cycles
    assert rec.elapsed_s == pytest.approx(charged["start"] + sum(charged["cycles"]) + charged["output"])
    assert rec.last_cycle_s == pytest.approx(charged["cycles"][-1], abs=ROUNDING_S)
    assert rec.output_s == pytest.approx(charged["output"], abs=ROUNDING_S)
    assert rec.longest_cycle_s == pytest.approx(max(charged["cycles"]), abs=ROUNDING_S)
    if rec.forced:  # nothing beyond the min_cycles it must run
        assert rec.cycles == min_cycles and rec.bound_s is None
    else:
        assert rec.overrun_s <= rec.bound_s + ROUNDING_S
        assert rec.overrun_s <= rec.last_cycle_s + max(0.0, rec.output_s - reserve) + ROUNDING_S
    if budget == np.inf:
        assert rec.cycles == limit and not rec.forced


costs_s = st.floats(0, 1e-3)  # zero included: a clock too coarse to see a call


@settings(max_examples=300, deadline=None)
@given(
    cycle_costs=st.lists(costs_s, min_size=1, max_size=30),
    output_costs=st.lists(costs_s, min_size=1, max_size=10),
    start_cost=costs_s,
    budgets=st.lists(st.one_of(st.floats(0, 5e-3), st.just(np.inf)), min_size=1, max_size=20),
    min_cycles=st.integers(1, MAX_CYCLES),
    extra_refs=st.integers(0, 5),
    warm=st.booleans(),
    initial=st.one_of(st.none(), costs_s),
)
def test_overrun_is_at_most_the_last_cycle_plus_the_output_unless_forced(
    cycle_costs, output_costs, start_cost, budgets, min_cycles, extra_refs, warm, initial
):
    """Every input: costs from 0 to 1 ms jumping around (cycled), budgets from 0 (smaller than any
    cycle) to 5 ms and inf, outputs longer than cycles, any min_cycles, no warm-up, a guessed start."""
    ctrl, stepper = controller(
        itertools.cycle(cycle_costs),
        min_cycles=min_cycles,
        start_cost=start_cost,
        output_cost=itertools.cycle(output_costs),
    )
    if initial is not None:
        ctrl.cycle_cost = CostEstimate(initial)
    ref = np.zeros((min_cycles + extra_refs, 1))
    limit = min(MAX_CYCLES, len(ref))
    if warm:
        ctrl.warm_up(X0, ref)
    for budget in budgets:
        reserve = ctrl.output_cost.value
        u, rec = ctrl.control(X0, ref, budget)
        assert u[0] == rec.cycles  # pi^k is applied for the k recorded
        assert_guarantee(rec, stepper, budget, min_cycles, limit, reserve)


def test_the_bound_is_reached_without_warm_up():
    """Nothing timed yet and no budget: the first cycle starts (nothing says it will not fit) and
    the overrun is exactly that cycle plus the output, so "at most one cycle" alone would be false."""
    ctrl, _ = controller(iter([10e-6] * 10), start_cost=0.0, output_cost=40e-6)
    _, rec = ctrl.control(X0, REF, 0.0)
    assert not rec.forced and rec.cycles == 1
    assert rec.overrun_s == pytest.approx(50e-6) == rec.bound_s
    assert rec.overrun_s > rec.longest_cycle_s


def test_an_output_slower_than_its_estimate_overruns_by_more_than_a_cycle():
    """Warmed up on 2 us outputs, then a 40 us one: over the longest cycle, within cycle + output."""
    ctrl, stepper = controller(iter([10e-6] * 1000), output_cost=iter([2e-6] * 3 + [40e-6]))
    ctrl.warm_up(X0, REF)
    _, rec = ctrl.control(X0, REF, 100e-6)
    assert rec.overrun_s > rec.longest_cycle_s + 20e-6
    assert_guarantee(rec, stepper, 100e-6, 1, MAX_CYCLES)


def test_more_time_gives_more_cycles():
    cycle = 10e-6
    ctrl, stepper = controller(iter([cycle] * 100_000))
    ctrl.warm_up(X0, REF)
    budgets = np.linspace(15e-6, 200e-6, 60)
    ks = [ctrl.control(X0, REF, b)[1].cycles for b in budgets]
    assert np.all(np.diff(ks) >= 0), ks
    assert ks[0] == 1 and ks[-1] == MAX_CYCLES
    # with a steady cost it uses the budget up to one cycle: k is the most that fits, or one less
    fixed = START_S + OUTPUT_S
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
    """A 2 us budget, 10 us cycles: forced, over by more than a cycle (start + cycle + output)."""
    ctrl, stepper = controller(iter([10e-6] * 1000))
    ctrl.warm_up(X0, REF)
    _, rec = ctrl.control(X0, REF, 2e-6)
    assert rec.cycles == 1 and rec.forced and rec.missed and rec.bound_s is None
    assert rec.overrun_s == pytest.approx(11e-6) and rec.overrun_s > rec.longest_cycle_s
    assert_guarantee(rec, stepper, 2e-6, 1, MAX_CYCLES)
    _, rec = ctrl.control(X0, REF, 50e-6)
    assert not rec.forced and not rec.missed


def test_a_forced_first_cycle_that_came_in_cheap_lets_later_cycles_run_under_the_guarantee():
    """The estimate said no cycle fits; the forced one was fast, so the next ones fit after all:
    the step is not forced (its last cycle was expected to fit) and the bound holds."""
    ctrl, stepper = controller(iter([6e-6] * 1000), start_cost=0.0, output_cost=1e-6)
    ctrl.cycle_cost = CostEstimate(10e-6, gain=1.0)  # a guess of 3 x 10 us, then the last sample's
    budget = 29e-6
    assert ctrl.cycle_cost.value > budget  # so the first cycle is forced
    _, rec = ctrl.control(X0, REF, budget)
    assert rec.cycles > 1 and not rec.forced and not rec.missed
    assert_guarantee(rec, stepper, 50e-6, 1, MAX_CYCLES)


@pytest.mark.parametrize(
    "ref, budget, message",
    [
        (np.zeros((0, 1)), 1.0, "min_cycles"),
        (np.zeros(3), 1.0, "min_cycles"),
        (REF, float("nan"), "budget_s"),
        (REF, -1e-6, "budget_s"),
    ],
)
def test_bad_step_inputs_are_refused(ref, budget, message):
    ctrl, _ = controller(iter([1e-6] * 10))
    with pytest.raises(PolicyError, match=message):
        ctrl.control(X0, ref, budget)


def test_cost_estimate_refuses_bad_settings():
    for kwargs in ({"initial_s": -1.0}, {"gain": 0.0}, {"spike_cap": 0.5}):
        with pytest.raises(PolicyError, match="estimate"):
            CostEstimate(**kwargs)


def test_a_zero_first_sample_does_not_pin_the_estimate_at_zero():
    """A coarse clock reads 0 for the first cycle; later real samples must still be followed."""
    est = CostEstimate()
    est.update(0.0)
    for _ in range(30):
        est.update(10e-6)
    assert est.value >= 10e-6


def test_one_preempted_cycle_does_not_starve_the_next_steps():
    est = CostEstimate()
    for _ in range(50):
        est.update(10e-6)
    est.update(4e-3)  # a scheduler time slice
    assert est.value < 60e-6
    for _ in range(20):
        est.update(10e-6)
    assert est.value < 20e-6
