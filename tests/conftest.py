import numpy as np
import pytest

from harness.problems import get_problem


@pytest.fixture(scope="session")
def vehicle():
    return get_problem("vehicle")


@pytest.fixture(scope="session")
def lq():
    return get_problem("lq")


def sample_points(problem, n, horizon=15, seed=0):
    """Points from the problem's x0 box with references in its reference range."""
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(problem.x0_low, problem.x0_high, size=(n, problem.n_x))
    ref = rng.uniform(-1.5, 1.5, size=(n, horizon, problem.n_r))
    return x0, ref


@pytest.fixture(autouse=True)
def _own_mpc_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own empty exact-MPC closed-loop cache: no test reuses another's (or the
    user's ~/.cache) closed loops, so each solves what it claims to solve."""
    monkeypatch.setenv("RMPC_HARNESS_CACHE", str(tmp_path_factory.mktemp("mpc-cache")))


@pytest.fixture
def solved(monkeypatch):
    """The cycle counts each batch of exact-MPC closed loops was solved for, in this test."""
    import harness.checks.closed_loop as closed_loop_module

    calls, real = [], closed_loop_module.mpc_runs

    def counted(*args, **kwargs):
        calls.append(sorted(args[5]))
        return real(*args, **kwargs)

    monkeypatch.setattr(closed_loop_module, "mpc_runs", counted)
    return calls
