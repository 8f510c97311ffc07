"""The bounds check of a squashed network reports how hard it saturates, since its pass is by
construction; an unsquashed policy's pass is evidence and gets no such row."""

import numpy as np

from harness.checks.bounds import bounds_section
from harness.checks.monitor import BoundsMonitor
from harness.problems import get_problem


class Squashed:
    """Answers ``mid + half tanh(y)`` for preset pre-activations ``y`` (one control per column)."""

    squashed = True

    def __init__(self, problem, y):
        self.name, self.problem, self.max_cycles, self.y = "squashed", problem, 10, np.asarray(y, float)

    def controls(self, x0, ref):
        pb = self.problem
        mid, half = (pb.u_max + pb.u_min) / 2, (pb.u_max - pb.u_min) / 2
        u = mid + half * np.tanh(self.y)[None, :, None]
        return np.broadcast_to(u, (x0.shape[0], len(self.y), pb.n_u)).copy()


def test_the_excursion_is_recovered_exactly_from_the_outputs():
    pb = get_problem("double_integrator")
    y = [0.5, -1.5, 2.0, -3.5, 40.0]  # 40: tanh is 1.0 in float64, the output sits on the bound
    monitor = BoundsMonitor(Squashed(pb, y))
    monitor.controls(np.zeros((2, pb.n_x)), np.zeros((2, len(y), pb.n_r)))
    section = bounds_section(monitor)
    pre = section.details["pre_saturation"]
    assert section.passed and pre["outputs"] == 10
    assert pre["share_linear_outside"] == 8 / 10  # |y| > 1: -1.5, 2, -3.5, 40, both states
    assert pre["share_deep_saturation"] == 4 / 10  # |y| > 3: -3.5 and 40
    assert pre["at_bound_to_float_precision"] == 2
    assert abs(pre["max_abs_preactivation"] - 3.5) < 1e-9
    half = (pb.u_max - pb.u_min) / 2
    assert np.allclose(pre["max_linear_excess"], half * 2.5)


def test_a_policy_that_does_not_squash_gets_no_pre_saturation_row():
    pb = get_problem("double_integrator")
    plain = Squashed(pb, [0.5])
    plain.squashed = False
    monitor = BoundsMonitor(plain)
    monitor.controls(np.zeros((1, pb.n_x)), np.zeros((1, 1, pb.n_r)))
    section = bounds_section(monitor)
    assert section.details["pre_saturation"] is None and "pre-saturation |y|>1" not in section.summary[0]


def test_the_shipped_backends_declare_their_squash():
    from harness.policies import load_policy

    assert load_policy("rmpc:pretrained/vehicle").squashed
    assert not getattr(load_policy("solver:ipopt", "vehicle"), "squashed", False)
