"""Every control a policy returns lies in ``[u_min, u_max]``; one violation fails.

:class:`BoundsMonitor` wraps the policy for the whole verify run, so the controls of every
other check (dataset inputs, Bellman rollouts, closed loops) are checked too, not a sample.

For a network that squashes its output (``squashed = True``: the torch, ONNX and CasADi
backends compute ``u = mid + half tanh(y)`` inside the network, and :func:`policies.base.to_bounds`
then clips only float32 rounding), the bounds hold by construction and the pass says nothing
about the network. The section then also reports the pre-saturation excursion, recovered
exactly from each output as ``y = atanh((u - mid) / half)``: how often the network's linear
output ``mid + half y`` would leave the box (``|y| > 1``), how often it is pressed into the
flat of the tanh (``|y| > 3``: within 0.5% of a bound), how far (the largest finite ``|y|``,
and ``half (|y| - 1)`` in control units), and how many outputs sit on a bound to float
precision (``y`` infinite). These are reported, not gated.
"""

from __future__ import annotations

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold
from harness.sampling import make_sampler
from policies.base import Policy, checked_controls

BOUND_TOL = Threshold("bound_tol", 1e-9, "Tolerance on [u_min, u_max].", low=0)


class BoundsMonitor:
    """A :class:`~policies.base.Policy` that forwards to ``policy``, holds every answer to the
    output contract (:func:`~policies.base.checked_controls`) and records bound violations.

    ``inf`` is a violation; NaN is a missing answer (a fixed-horizon backend leaves the columns it
    has no network for NaN), counted as ``missing``: the check that needed the column fails there.
    """

    def __init__(self, policy: Policy, tol: float = 1e-9) -> None:
        self.policy = policy
        self.name = policy.name
        self.problem = policy.problem
        self.max_cycles = policy.max_cycles
        self.tol = tol
        self.controls_checked = 0
        self.violations = 0
        self.missing = 0
        self.worst_excess = 0.0
        self.u_seen_min = np.full(policy.problem.n_u, np.inf)
        self.u_seen_max = np.full(policy.problem.n_u, -np.inf)
        #: the output is ``mid + half tanh(y)`` (then clipped for float rounding only)
        self.squashed = bool(getattr(policy, "squashed", False))
        self.pre = {"outside": 0, "deep": 0, "at_bound": 0, "max_y": 0.0}

    #: forwards ``cycles`` to the policy; every column it answered is recorded (a column-selective
    #: policy answers only those asked: its NaN columns are not missing answers)
    column_selective = True

    def controls(self, x0: np.ndarray, ref: np.ndarray, cycles: list[int] | None = None) -> np.ndarray:
        u = checked_controls(self.policy, x0, ref, cycles)
        selected = cycles is not None and getattr(self.policy, "column_selective", False)
        self.record(u[:, [c - 1 for c in sorted(set(cycles))]] if selected else u)
        return u

    def record(self, u: np.ndarray) -> None:
        pb = self.problem
        flat = np.asarray(u, dtype=float).reshape(-1, pb.n_u)
        nan = np.isnan(flat)
        excess = np.where(nan, -np.inf, np.maximum(flat - pb.u_max, pb.u_min - flat))
        self.controls_checked += int(np.sum(~nan))
        self.missing += int(np.sum(nan))
        self.violations += int(np.sum(excess > self.tol))
        if flat.size:
            self.worst_excess = max(self.worst_excess, float(np.max(excess)))
            finite = np.isfinite(flat)
            self.u_seen_min = np.minimum(self.u_seen_min, np.where(finite, flat, np.inf).min(axis=0))
            self.u_seen_max = np.maximum(self.u_seen_max, np.where(finite, flat, -np.inf).max(axis=0))
        if self.squashed and flat.size:
            self._record_pre_saturation(flat[~nan.any(axis=1)])

    def _record_pre_saturation(self, u: np.ndarray) -> None:
        pb = self.problem
        mid, half = (pb.u_max + pb.u_min) / 2, (pb.u_max - pb.u_min) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.abs(np.arctanh(np.clip((u - mid) / half, -1.0, 1.0)))
        finite = y[np.isfinite(y)]
        self.pre["outside"] += int(np.sum(y > 1.0))
        self.pre["deep"] += int(np.sum(y > 3.0))
        self.pre["at_bound"] += int(np.sum(~np.isfinite(y)))
        if finite.size:
            self.pre["max_y"] = max(self.pre["max_y"], float(finite.max()))

    def pre_saturation(self) -> dict[str, object] | None:
        """The excursion summary (see the module docstring); None for a policy that is not squashed."""
        if not self.squashed:
            return None
        n = max(self.controls_checked, 1)
        half = (self.problem.u_max - self.problem.u_min) / 2
        return {
            "outputs": self.controls_checked,
            "share_linear_outside": self.pre["outside"] / n,
            "share_deep_saturation": self.pre["deep"] / n,
            "at_bound_to_float_precision": self.pre["at_bound"],
            "max_abs_preactivation": self.pre["max_y"],
            "max_linear_excess": (half * max(self.pre["max_y"] - 1.0, 0.0)).tolist(),
        }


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
