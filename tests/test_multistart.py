"""The multistart probe finds a better optimum than a certified local one, and says so."""

import dataclasses
import json

import numpy as np
from click.testing import CliRunner

from harness.cli import main
from harness.problems import Params, Problem
from solvers import get_solver
from solvers.certificate import multistart


@dataclasses.dataclass(frozen=True)
class WellParams(Params):
    tilt: float = 0.3


class DoubleWell(Problem):
    """x+ = x + u, l = (x^2 - 1)^2 + tilt x + 0.01 u^2: two wells, the one at x = -1 is deeper."""

    name, n_x, n_u = "double-well", 1, 1
    state_names = ("x",)
    x0_low, x0_high = np.array([-1.0]), np.array([1.0])

    def __init__(self, params=None):
        super().__init__(params or WellParams())

    dt = property(lambda self: 1.0)
    u_max = property(lambda self: np.array([2.0]))

    def step(self, x, u, ops):
        return x + u

    def utility(self, x_next, r, u, ops):
        return (x_next**2 - 1.0) ** 2 + self.params.tilt * x_next + 0.01 * u**2


def test_a_local_optimum_is_certified_but_flagged_by_multistart():
    pb = DoubleWell()
    solver = get_solver("ipopt", pb)
    x0, ref = np.array([0.9]), np.zeros((1, 1))
    local = solver.solve(x0, ref, 1)  # from u = 0 it stays in the near, shallower well at x ~ 1
    assert local.certified and local.x[1, 0] > 0.5
    probe = multistart(solver, local, x0, ref, starts=8, seed=0)
    assert probe.flagged and probe.best_cost < local.cost - 0.1 and probe.gap > 0.1
    best = solver.solve(x0, ref, 1, dataclasses.replace(local, u=np.array([[-1.9]])))
    assert not multistart(solver, best, x0, ref, starts=8, seed=0).flagged


def test_solve_multistart_through_the_cli():
    args = ["solve", "--problem", "tests.test_multistart:DoubleWell", "--x0", "0.9", "--ref", "0", "--json"]
    plain = CliRunner().invoke(main, args)
    assert plain.exit_code == 0, plain.output
    probed = CliRunner().invoke(main, [*args, "--multistart", "8"])
    assert probed.exit_code == 1, probed.output
    (record,) = json.loads(probed.output)
    assert (
        record["verdict"] == "optimal"
        and record["multistart"]["flagged"]
        and record["multistart"]["starts"] == 8
    )
