"""A check of your own: how hard does the policy move the actuator in closed loop?

A check is one class: a ``name``, what it ``needs``, its thresholds and ``run(ctx) -> Section``
(``figures`` and ``describe`` are optional). Run it by import path::

    harness verify --policy rmpc:policies/pretrained/vehicle-rmpc.pt --problem vehicle \\
        --checks policy_error,examples.my_check:ControlRate --threshold max_control_rate=0.2

or ship it in a package under the ``harness.checks`` entry point group
(``control_rate = "mypkg.checks:ControlRate"``), then ``--checks control_rate`` works and its
thresholds become options (``--max-control-rate``).
"""

from __future__ import annotations

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold
from harness.report import plot_series
from harness.simulation import PolicyController, model_step, reference_values, simulate

MAX_RATE = Threshold("max_control_rate", 0.5, "Largest |u_k - u_{k-1}| / (u_max - u_min) in closed loop.")


class ControlRate(Check):
    name = "control_rate"
    needs = frozenset({"closed_loop"})  # validated like the built-in closed-loop checks: --cycles
    thresholds = (MAX_RATE,)

    def run(self, ctx: Context) -> Section:
        """The largest control step per cycle count, on the nominal model from every initial state."""
        pb, steps, limit = ctx.problem, ctx.settings.steps, ctx.thresholds["max_control_rate"]
        r = reference_values(ctx.reference, pb.dt, steps + max(ctx.cycles) + 1)
        span = pb.u_max - pb.u_min
        rows = []
        for c in ctx.cycles:
            run = simulate(PolicyController(ctx.policy), model_step(pb), ctx.x0, r, steps, c)
            rate = float(np.max(np.abs(np.diff(run.u, axis=1)) / span)) if steps > 1 else 0.0
            rows.append({"c": c, "max_rate": rate, "passed": bool(np.isfinite(rate) and rate <= limit)})
        return Section(
            passed=all(row["passed"] for row in rows),
            summary=rows,
            details={"max_control_rate": limit, "cycles": rows},
        )

    def figures(self, section: Section, ctx: Context) -> list[str]:
        rows = section.details["cycles"]
        series = [{"label": ctx.policy.name, "y": [row["max_rate"] for row in rows]}]
        return [
            plot_series(
                ctx.out / "control_rate.png", [row["c"] for row in rows], series, "cycles c",
                "max |du| / (u_max - u_min)", "Largest control step in closed loop",
                threshold=section.details["max_control_rate"],
            )
        ]  # fmt: skip

    def describe(self, section: Section, ctx: Context) -> str:
        return (
            f"{len(ctx.x0)} initial states, {ctx.settings.steps} steps on the model; passes when every "
            f"|u_k - u_(k-1)| <= {section.details['max_control_rate']:g} of the control range."
        )
