"""Shared fixtures for the timing benchmarks, and the machine facts every JSON report carries.

The benchmark set is fixed (the same sampled points every run) so that runs on different
machines, or before and after a change, compare like with like.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest

from harness.machine import cpu_name, load_average, package_versions, versions
from harness.problems import Problem, get_problem
from harness.sampling import make_sampler

#: Horizons N (and cycle counts c) every table compares at.
HORIZONS = (1, 3, 5, 7, 10, 15)
#: Points per benchmark: the timed calls cycle through them.
POINTS = 5
#: The load when the suite was collected, before any benchmark ran (pytest-benchmark asks for
#: the machine info only when it saves the JSON, at the end of the session).
LOAD_AT_START = load_average()
#: benchmarks that could not run here (a solver or kernel that cannot be built), each with its
#: reason: saved in the JSON as ``"unavailable"`` so that a report lists them, never drops them
UNAVAILABLE: list[dict[str, Any]] = []


def pytest_benchmark_update_machine_info(config, machine_info):
    """Load and versions: a timing is only comparable with the conditions it was taken under.

    ``load_average`` is the load at the start of the run (``harness bench`` replaces it with the
    load it measured before starting pytest), ``load_average_end`` the load at its end.
    """
    machine_info["cpu_model"] = cpu_name()
    machine_info["cpu_count"] = os.cpu_count()
    machine_info["load_average"] = LOAD_AT_START
    machine_info["load_average_end"] = load_average()
    machine_info["versions"] = {**versions(), **package_versions(["pytest-benchmark"])}


def pytest_benchmark_update_json(config, benchmarks, output_json):
    """What could not be timed, and why (:data:`UNAVAILABLE`): a skip alone leaves no trace in the JSON."""
    output_json["unavailable"] = list(UNAVAILABLE)


def sample_points(problem: Problem, n_ref: int) -> tuple[np.ndarray, np.ndarray]:
    """``POINTS`` points of the problem's default sampler (seed 0), references for ``n_ref`` steps."""
    return make_sampler(problem, n_ref=n_ref).sample(0, range(POINTS))


@pytest.fixture(scope="session")
def bench_problem() -> Problem:
    return get_problem("vehicle")


@pytest.fixture(scope="session")
def bench_points(bench_problem) -> tuple[np.ndarray, np.ndarray]:
    """``POINTS`` points of the default sampler (seed 0), references for ``max(HORIZONS) + 1`` steps."""
    return sample_points(bench_problem, max(HORIZONS) + 1)
