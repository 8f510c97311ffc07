"""Every control a policy returns lies in ``[u_min, u_max]``; one violation fails.

:class:`~harness.checks.monitor.BoundsMonitor` wraps the policy for the whole verify run, so the
controls of every other check (dataset inputs, Bellman rollouts, closed loops) are checked too,
not a sample.

For a network that squashes its output (``squashed = True``: the torch, ONNX and CasADi
backends compute ``u = mid + half tanh(y)`` inside the network, and :func:`harness.policies.base.to_bounds`
then clips only float32 rounding), the bounds hold by construction and the pass says nothing
about the network. The section then also reports the pre-saturation excursion, recovered
exactly from each output as ``y = atanh((u - mid) / half)``: how often the network's linear
output ``mid + half y`` would leave the box (``|y| > 1``), how often it is pressed into the
flat of the tanh (``|y| > 3``: within 0.5% of a bound), how far (the largest finite ``|y|``,
and ``half (|y| - 1)`` in control units), and how many outputs sit on a bound to float
precision (``y`` infinite). These are reported, not gated.
"""

from __future__ import annotations

from harness.checks.base import Check, Context, Section, Threshold
from harness.checks.monitor import BoundsMonitor
from harness.sampling import make_sampler

BOUND_TOL = Threshold("bound_tol", 1e-9, "Tolerance on [u_min, u_max].", low=0)


class BoundsCheck(Check):
    name = "bounds"
    thresholds = (BOUND_TOL,)
    in_all = True

    def run(self, ctx: Context) -> Section:
        """The section for everything the run's monitor saw (run last, after every other check)."""
        monitor = ctx.policy
        if "policy_error" not in ctx.checks:  # no dataset pass: look at the dataset's (or sampled) inputs
            if ctx.data is not None:
                monitor.controls(ctx.data.x0, ctx.data.ref[:, : max(ctx.horizons or ctx.cycles)])
            else:
                x0, ref = make_sampler(ctx.problem, n_ref=max(ctx.cycles)).sample(
                    ctx.settings.seed, range(len(ctx.x0))
                )
                monitor.controls(x0, ref)
        return bounds_section(monitor)

    def describe(self, section: Section, ctx: Context) -> str:
        tol, pre = section.details["tol"], section.details.get("pre_saturation")
        text = (
            "Every control returned by the policy during this run (all checks) must satisfy "
            f"u_min - {tol:g} <= u <= u_max + {tol:g}; inf is a violation, NaN a missing "
            "answer (counted; the check that needed it fails)."
        )
        if pre is None:
            return text + " The policy does not squash its output: the pass is evidence about its answers."
        return text + (
            " This policy squashes its output (u = mid + half tanh(y) inside the network; a float64 clip "
            "removes float32 rounding only), so the pass holds by construction. Pre-saturation, "
            f"recovered from each of the {pre['outputs']:,} outputs: the linear output mid + half y "
            f"leaves the box for {pre['share_linear_outside']:.2%} of them (|y| > 1), "
            f"{pre['share_deep_saturation']:.2%} are in deep saturation (|y| > 3), "
            f"{pre['at_bound_to_float_precision']:,} sit on a bound to float precision; the largest finite "
            f"|y| is {pre['max_abs_preactivation']:.3g} (not gated)."
        )


def bounds_section(monitor: BoundsMonitor) -> Section:
    """The section for everything ``monitor`` saw: passes when something was seen and nothing violated."""
    pb = monitor.problem
    passed = monitor.controls_checked > 0 and monitor.violations == 0
    row = {
        "controls_checked": monitor.controls_checked,
        "violations": monitor.violations,
        "missing": monitor.missing,
        "worst_excess": max(monitor.worst_excess, 0.0),
        "u_min": pb.u_min.tolist(),
        "u_max": pb.u_max.tolist(),
        "u_seen_min": monitor.u_seen_min.tolist(),
        "u_seen_max": monitor.u_seen_max.tolist(),
        "passed": passed,
    }
    details = {"tol": monitor.tol, **{k: v for k, v in row.items() if k != "passed"}}
    details["squashed"] = monitor.squashed
    details["pre_saturation"] = monitor.pre_saturation()
    if details["pre_saturation"] is not None:
        pre = details["pre_saturation"]
        row["pre-saturation |y|>1"] = pre["share_linear_outside"]
        row["at bound"] = pre["at_bound_to_float_precision"]
    return Section(passed=passed, summary=[row], details=details)
