"""The closed-loop check on plants that differ from the model (MPC keeps the nominal model).

The paper's HIL plant differs from the training model; ``--plant`` specs reproduce that gap
(:mod:`harness.plants`). Without ``--plant`` the problem's default mismatched plants are used;
when it has none (no continuous-time model, no declared perturbation) the check is skipped: it
passes with the reason as its one row, and the rest of the run goes on.
"""

from __future__ import annotations

from harness.checks.base import Check, Context, Section
from harness.checks.closed_loop import (
    COST_EPS,
    COST_FROM,
    COST_GATE,
    MAX_COST_RATIO,
    closed_loop_description,
    closed_loop_figures,
    closed_loop_section,
    cycles_not_gated,
    validate_closed_loop,
)
from harness.plants import no_default_plant_reason
from harness.stats import GUARANTEE_DELTA


class PlantCheck(Check):
    name = "plant"
    needs = frozenset({"closed_loop", "solver"})
    thresholds = (MAX_COST_RATIO, COST_FROM, COST_GATE, COST_EPS, GUARANTEE_DELTA)
    in_all = True

    def validate(self, ctx: Context) -> None:
        if ctx.plants:
            validate_closed_loop(ctx)

    def run(self, ctx: Context) -> Section:
        if not ctx.plants:
            reason = no_default_plant_reason(ctx.problem)
            return Section(
                passed=True,
                summary=[{"plant": "skipped", "reason": reason, "passed": True}],
                details={"skipped": reason, "plants": {}},
            )
        sections = {
            spec: closed_loop_section(ctx, spec, f"plant{k}") for k, spec in enumerate(ctx.plants, start=1)
        }
        return Section(
            passed=all(s.passed for s in sections.values()),
            summary=[{"plant": spec, **row} for spec, s in sections.items() for row in s.summary],
            details={"skipped": None, "plants": sections},
        )

    def nothing_checked(self, section: Section, ctx: Context) -> str:
        return cycles_not_gated(section)

    def figures(self, section: Section, ctx: Context) -> list[str]:
        figures = []
        for k, sub in enumerate(section.details["plants"].values(), start=1):
            sub.figures = closed_loop_figures(sub, ctx, f"plant{k}")
            sub.description = closed_loop_description(sub)
            figures += sub.figures
        return figures

    def describe(self, section: Section, ctx: Context) -> str:
        if section.details["skipped"]:
            return f"Skipped (passes, nothing was run): {section.details['skipped']}."
        return (
            "Closed loop on plants that differ from the model: "
            + "; ".join(f"plant{k} = {spec!r}" for k, spec in enumerate(section.details["plants"], start=1))
            + ". Same thresholds, intervals (with their n) and certificates as closed_loop."
        )
