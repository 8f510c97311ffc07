"""The dataset build's fast paths give what the plain ones gave: NLPs evaluated in place, problems
built once per process."""

import numpy as np
import pytest
from harness.solvers.casadi_nlp import CasadiSolver

import harness.parallel as parallel
from tests.conftest import sample_points


@pytest.mark.parametrize("options", [{}, {"max_iter": 1}])
def test_nlp_in_place_gives_the_plain_call_s_solution_and_stats(vehicle, options):
    solver = CasadiSolver(vehicle, "ipopt", options)
    x0, ref = sample_points(vehicle, 2, seed=3)
    for n in (1, 6, 15):
        sol = solver.solve(x0[1], ref[1], n)
        fn, bounds = solver._nlp(n)
        start = solver.initial_guess(x0[1], np.zeros((n, vehicle.n_u)))
        out = fn(x0=start, p=np.concatenate([x0[1], ref[1, :n].reshape(-1)]), **bounds)
        u = np.clip(np.asarray(out["x"]).reshape(n, -1)[:, : vehicle.n_u], vehicle.u_min, vehicle.u_max)
        np.testing.assert_array_equal(sol.u, u)  # bit for bit
        stats = fn.stats()
        assert (sol.status, sol.success, sol.iterations) == (
            stats["return_status"],
            stats["success"],
            stats["iter_count"],
        )
    assert sol.success == (not options)


def test_a_problem_is_built_once_per_spec(monkeypatch):
    built = []
    monkeypatch.setattr(parallel, "_PROBLEMS", {})
    monkeypatch.setattr(parallel, "get_problem", lambda spec: built.append(spec) or object())
    first = parallel.cached_problem({"name": "lq", "params": {"dt": 0.1}})
    assert parallel.cached_problem({"params": {"dt": 0.1}, "name": "lq"}) is first
    assert parallel.cached_problem("lq") is not first and len(built) == 2
