"""The states a policy visits in closed loop, as points to label: the data of DAgger.

A policy trained on sampled initial states meets, in closed loop, the states its own controls
lead to, which the sampler may rarely draw. Running it from the sampler's initial states (on
the model, with the sampler's references) and writing every visited ``(x_k, r_(k+1..k+N))`` as a
point lets ``harness build-dataset --points`` label them with the exact solver (resumable and
parallel like any dataset), and ``harness train`` imitate them beside the first dataset: one
round of data aggregation (Ross et al., 2011) that targets the closed-loop gate, not only e_N.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from harness.io import strict_json, write_atomic
from harness.policies import Policy
from harness.sampling import make_sampler
from harness.simulation import from_first, model_step, policy_controller, simulate


def visited_points(
    policy: Policy, sampler: Any, states: int, steps: int, horizon: int, seed: int
) -> list[dict[str, Any]]:
    """``id``, ``x0`` and ``ref`` of every finite state visited after step 0, ``states`` closed loops
    of ``steps`` steps each from the sampler's draws (seeded), the policy answering at ``horizon``.
    Each reference window covers ``max(horizon, N_max)`` steps: labels are solved at ``horizon`` or
    less, and a policy trained on them takes N_max steps of reference."""
    problem = policy.problem
    window = max(horizon, problem.N_max)
    draw = make_sampler(problem, sampler, n_ref=steps + window)
    x0, ref = draw.draw(np.random.default_rng(seed), states)
    run = simulate(policy_controller(policy), model_step(problem), x0, from_first(ref), steps, horizon)
    points = []
    for i in range(states):
        for k in range(1, steps + 1):
            x, r = run.x[i, k], ref[i, k : k + window]
            if np.all(np.isfinite(x)):
                points.append({"id": f"visit-{seed}-{i}-{k}", "x0": x.tolist(), "ref": r.tolist()})
    return points


def write_points(points: list[dict[str, Any]], out: Path) -> None:
    """Points as JSON Lines (``build-dataset --points``), written atomically."""
    write_atomic(out, "".join(strict_json(p) + "\n" for p in points).encode())
