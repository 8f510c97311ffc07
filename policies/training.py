"""Algorithm 1 of the paper (and a horizon-balanced variant), checkpoints and exact resume.

Paper objective: draw ``x0`` and ``r_1..r_Nmax``; for ``i = 1..Nmax`` apply
``u_{i-1} = pi^{Nmax-i+1}(x_{i-1}, r_{i..Nmax})`` (the policy rerun from ``h_0`` at each new
state with the remaining references), step the differentiable dynamics and add
``l(x_i, r_i, u_{i-1})``; minimise the batch mean of the sum with Adam. Every sub-rollout
is one batched GRU call over the whole batch.

That objective only evaluates ``pi^c`` at ``x_{Nmax-c}``, a state earlier controls have
already regulated, so short horizons rarely see the ``x0`` distribution. ``balanced``
starts a fraction of each batch at a random step ``s`` from its fresh ``x0`` (steps before
``s`` are skipped), so every horizon is trained on fresh states too.

The ``mlp`` baseline trains network N on the N-step cost of its open-loop sequence.
``imitation`` (any kind) instead fits the first optimal controls stored in a dataset. The two
combine: ``imitation_iterations`` steps of imitation first (a warm start from the certified
labels, which puts the policy in the basin of the exact solution), then the rollout objective,
so that the cost, not only the labels, is minimised; ``imitation_weight`` keeps the imitation
loss in the sum after the warm start.

The penalty's inexactness has two remedies, both options. ``constraint_method =
"augmented-lagrangian"`` adds one multiplier per constraint, ``lambda_j E_j`` with ``E_j`` the
row's summed excess, and raises ``lambda_j`` by ``rho / MULTIPLIER_PERIOD`` times each batch's
mean excess: a constraint that stays violated gets an ever larger linear price, which, unlike
the quadratic one, does not vanish as the violation shrinks, so the violations are driven to
zero rather than to ``~lambda / (2 rho)``. ``constraint_margin`` trains on tightened constraints
``h_j + margin max(1, |scale_j|) <= 0``: a policy that keeps clear of its limits has candidates a
safety layer accepts (:mod:`harness.policies.safety`).

The rollout losses are divided by the problem's cost scale (:func:`cost_scale`), so they are
about 1 for an untrained policy on every problem, and every step's gradient norm is clipped at
``grad_clip``. Each log record carries the health fields of :mod:`harness.policies.health`
(gradient norm, saturated outputs, a stall).

The ``stepmlp`` baseline (GOPS FHADP style, :mod:`harness.policies.stepmlp`) is one feed-forward network
``pi(x, r_1..r_k, k)`` with the horizon as an input. It is the closest non-recurrent rival of RMPC:
the same inputs, the same N_max and the same objectives (``paper``, ``balanced`` and ``imitation``
run the very code RMPC runs, since :func:`rollout_terms` only calls ``net.last``), but no
recurrence: ``pi^c`` is one forward pass of the whole network instead of c GRU cycles, so an
equal-budget comparison of the two tests what the recurrence buys.

Every rollout cost is the problem's: the stage costs plus its terminal cost ``V_f(x_N, r_N)``
(every rollout, balanced restarts too, ends at step N). Path constraints ``h(x_i, u_{i-1}) <= 0``,
which a tanh output cannot enforce, enter as a quadratic penalty
``constraint_penalty * sum_i sum_j max(0, h_j(x_i, u_{i-1}))^2`` on the steps a row rolls out
(:func:`constraint_violation`). It is zero on feasible rollouts and smooth, but inexact: at a
minimiser ``2 rho max(0, h_j) ~ lambda_j`` (the constraint's multiplier), so violations shrink
like ``1/rho`` without vanishing, and a rollout that rides a limit stays slightly over it.

The default ``rho = 1e3`` is in cost units per squared constraint unit: a violation of 0.1
costs 10, about one stage cost of a position 3 units off its setpoint, so real violations
dominate the loss without swamping the cost gradient (a far larger ``rho`` ill-conditions the
loss, as in any penalty method); 0 trains on the cost alone. On the double integrator
(``|v| <= 1``, small arch, balanced, ~1.2k iterations) it cut the largest shrinking-horizon
violation from 1.35 to 0.027 and the share of rollouts over by more than 1e-2 from 54% to 10%,
at a mean cost 0.1% above the exact optimum.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from harness.policies.base import Policy, PolicyError
from harness.policies.bridge import BridgedProblem
from harness.policies.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    versions,
)
from harness.policies.health import PROBE_SIZE, Health
from harness.policies.mlp import MLPBank, MLPPolicy
from harness.policies.rmpc import Arch, RMPCPolicy, build_net, default_box, restore
from harness.policies.stepmlp import StepMLPPolicy, build_stepmlp
from torch import Tensor

from harness.metrics import control_range, policy_error
from harness.ops import torch_ops
from harness.problems import ContinuousTimeProblem, Problem, get_problem, problem_from_stored
from harness.progress import bar as progress_bar
from harness.sampling import Sampler, make_sampler

OBJECTIVES = ("paper", "balanced", "imitation")
#: the imitation loss per control, in units of the control range: ``squared``, or ``absolute``
#: (e_N's own measure; where u0* jumps across a switching surface the squared loss's best fit is
#: the midpoint, wrong on both sides, and the absolute loss's is the median, right on one)
IMITATION_LOSSES = ("squared", "absolute")
KINDS = ("rmpc", "mlp", "stepmlp")
#: the kinds trained for one N_max that answer every horizon 1..N_max (checkpoint field ``horizon``)
SINGLE_HORIZON = ("rmpc", "stepmlp")
#: learning-rate schedules (see :func:`learning_rate`)
SCHEDULES = ("constant", "cosine")
#: the cosine schedule ends at this fraction of ``lr``
COSINE_FLOOR = 0.01
#: weight of the path-constraint penalty of a new run (see the module doc)
CONSTRAINT_PENALTY = 1e3
#: the weight of a run stored before the penalty existed: those trained without it
LEGACY_CONSTRAINT_PENALTY = 0.0
#: how path constraints enter the rollout losses (see the module doc)
CONSTRAINT_METHODS = ("penalty", "augmented-lagrangian")
#: the augmented Lagrangian's multipliers move by ``rho / MULTIPLIER_PERIOD`` times each batch's mean
#: excess: on average ``rho`` times the mean excess every MULTIPLIER_PERIOD steps
MULTIPLIER_PERIOD = 50
#: gradient-norm clipping of a new run (the rollout loss is in units of the cost scale, so ~1)
GRAD_CLIP = 1.0
#: fields a run stored before they existed was trained with: no clipping, an unscaled loss
LEGACY = {
    "constraint_penalty": LEGACY_CONSTRAINT_PENALTY,
    "grad_clip": 0.0,
    "loss_scale": 1.0,
    "constraint_method": "penalty",
    "constraint_margin": 0.0,
    "dynamics": "torch",
    "imitation_loss": "squared",
    "imitation_sobolev": 0.0,
}
#: how a training rollout steps the dynamics (see TrainSettings.dynamics)
DYNAMICS = ("auto", "torch", "casadi")


def auto_dynamics(problem: Problem) -> str:
    """``casadi`` for a problem integrated in time (RK4 substeps: thousands of tiny torch ops per
    iteration, 3-9x faster compiled), ``torch`` for a discrete map of a few ops (the bridge's
    call overhead, ~0.5 ms a step, is more than the map costs in torch)."""
    return "casadi" if isinstance(problem, ContinuousTimeProblem) else "torch"


#: the fixed seed of the probe batch every run is measured on (cost scale, health)
PROBE_SEED = 0x5EED


@dataclass(frozen=True)
class TrainSettings:
    """Everything that defines a training run (stored in the checkpoint)."""

    problem: dict[str, Any]
    sampler: dict[str, Any] = field(default_factory=lambda: {"reference": {"family": "sine"}})
    kind: str = "rmpc"
    arch: Arch = Arch()
    #: rmpc, stepmlp: ``[N_max]``; mlp: one network per listed horizon
    horizons: tuple[int, ...] = (15,)
    objective: str = "paper"
    balanced_fraction: float = 0.5
    lr: float = 2e-4
    batch: int = 256
    seed: int = 0
    #: the dataset the ``imitation`` objective fits (a tuple: several, pooled)
    dataset: str | tuple[str, ...] | None = None
    #: ``rho`` of the path-constraint penalty of the rollout objectives (0: constraints ignored;
    #: ``imitation`` fits feasible optima and has none); see the module doc
    constraint_penalty: float = CONSTRAINT_PENALTY
    #: ``constant``, or ``cosine``: from ``lr`` down to ``COSINE_FLOOR * lr`` over ``decay_iterations``
    lr_schedule: str = "constant"
    #: iterations of linear warm-up to ``lr`` (0: none); runs stored before it had none
    warmup: int = 0
    #: the cosine schedule's length (the run's planned iterations; later ones stay at the floor)
    decay_iterations: int = 0
    #: ``penalty`` (the quadratic penalty alone) or ``augmented-lagrangian`` (plus multipliers)
    constraint_method: str = "penalty"
    #: train on constraints tightened by this share of their scale, so the policy keeps clear of them
    constraint_margin: float = 0.0
    #: how the rollouts step the dynamics: ``torch`` (the problem's ops), ``casadi`` (its compiled
    #: CasADi step, :mod:`harness.policies.bridge`) or ``auto`` (casadi for an integrated
    #: continuous-time problem, where it pays; fixed at the first run and stored)
    dynamics: str = "auto"
    #: the largest gradient norm a step uses (0: no clipping)
    grad_clip: float = GRAD_CLIP
    #: the rollout losses are divided by this; None: the problem's :func:`cost_scale`, fixed at the
    #: first run and stored
    loss_scale: float | None = None
    #: paper, balanced: iterations of imitation of ``dataset`` first (a warm start), then the objective
    imitation_iterations: int = 0
    #: paper, balanced: the weight of the imitation loss kept beside the rollout loss after them
    imitation_weight: float = 0.0
    #: imitate the tails of the datasets' optimal trajectories too (:func:`tail_points`)
    imitation_tails: bool = False
    #: one of :data:`IMITATION_LOSSES`
    imitation_loss: str = "absolute"
    #: the weight of the Sobolev term beside the imitation loss: the network's derivative along a
    #: random direction in x0 against the labels' own, ``du0*/dx0`` (:func:`label_jacobians`); 0: none
    imitation_sobolev: float = 0.0
    #: the checkpoint whose weights the run starts from (the same kind, architecture, horizon and
    #: problem), and its file's SHA-256: a fine-tuning or a closed-loop data round; None: fresh weights
    init_from: dict[str, str] | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise PolicyError(f"unknown policy kind {self.kind!r}; train one of {', '.join(KINDS)}")
        if self.objective not in OBJECTIVES:
            raise PolicyError(f"unknown objective {self.objective!r}; use {' or '.join(OBJECTIVES)}")
        if self.kind == "mlp" and self.objective == "balanced":
            raise PolicyError(
                "the mlp baseline trains on its N-step cost; --objective balanced is for rmpc and stepmlp"
            )
        if self.imitates != (self.dataset is not None):
            raise PolicyError(
                "imitation (--objective imitation, --imitation-iterations, --imitation-weight) needs a "
                "dataset (--imitation-dataset), and only it uses one"
            )
        if self.kind in SINGLE_HORIZON and len(self.horizons) != 1:
            raise PolicyError(f"{self.kind} trains one N_max (a single --horizon)")
        if not self.horizons or min(self.horizons) < 1:
            raise PolicyError("horizons must be >= 1")
        if not 0.0 <= self.balanced_fraction <= 1.0:
            raise PolicyError("balanced fraction must be in [0, 1]")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise PolicyError(f"seed must be an integer in 0..2**63-1, got {self.seed!r}")
        if self.batch < 1 or not (self.lr > 0 and math.isfinite(self.lr)):
            raise PolicyError("batch must be >= 1 and lr a positive number")
        rho = self.constraint_penalty
        if isinstance(rho, bool) or not isinstance(rho, int | float) or not (0 <= rho < math.inf):
            raise PolicyError(f"constraint penalty must be a finite number >= 0, got {rho!r}")
        if self.lr_schedule not in SCHEDULES:
            raise PolicyError(f"unknown lr schedule {self.lr_schedule!r}; use {' or '.join(SCHEDULES)}")
        for name in ("warmup", "decay_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise PolicyError(f"{name} must be an integer >= 0, got {value!r}")
        if self.dynamics not in DYNAMICS:
            raise PolicyError(f"unknown dynamics {self.dynamics!r}; use {', '.join(DYNAMICS)}")
        if self.constraint_method not in CONSTRAINT_METHODS:
            raise PolicyError(
                f"unknown constraint method {self.constraint_method!r}; use {' or '.join(CONSTRAINT_METHODS)}"
            )
        for name in ("grad_clip", "imitation_weight", "constraint_margin", "imitation_sobolev"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < math.inf:
                raise PolicyError(f"{name.replace('_', ' ')} must be a finite number >= 0, got {value!r}")
        scale = self.loss_scale
        if scale is not None and (
            isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale < math.inf
        ):
            raise PolicyError(f"loss scale must be a positive finite number, got {scale!r}")
        n = self.imitation_iterations
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise PolicyError(f"imitation iterations must be an integer >= 0, got {n!r}")
        if not isinstance(self.imitation_tails, bool):
            raise PolicyError(f"imitation tails must be true or false, got {self.imitation_tails!r}")
        if self.imitation_loss not in IMITATION_LOSSES:
            raise PolicyError(
                f"unknown imitation loss {self.imitation_loss!r}; use {' or '.join(IMITATION_LOSSES)}"
            )
        init = self.init_from
        if init is not None and not (
            isinstance(init, dict)
            and set(init) == {"path", "sha256"}
            and isinstance(init["path"], str)
            and isinstance(init["sha256"], str)
            and len(init["sha256"]) == 64
        ):
            raise PolicyError(f"init from must name a checkpoint's path and sha256, got {str(init)[:80]}")
        if self.imitation_tails and not self.imitates:
            raise PolicyError("--imitation-tails adds rows to imitation: it needs --imitation-dataset")
        if self.imitation_sobolev and not self.imitates:
            raise PolicyError("--imitation-sobolev adds a term to imitation: it needs --imitation-dataset")
        if self.objective == "imitation" and (n or self.imitation_weight):
            raise PolicyError(
                "--imitation-iterations and --imitation-weight add imitation to paper or balanced"
            )
        if self.lr_schedule == "cosine" and self.decay_iterations < 1:
            raise PolicyError("the cosine lr schedule needs decay_iterations >= 1 (the run's iterations)")

    @property
    def datasets(self) -> tuple[str, ...]:
        """The imitation datasets, none, one or several."""
        d = self.dataset
        return () if d is None else (d,) if isinstance(d, str) else tuple(d)

    @property
    def imitates(self) -> bool:
        """Whether the run fits a dataset's optimal controls at some point."""
        return self.objective == "imitation" or bool(self.imitation_iterations or self.imitation_weight)

    def as_dict(self) -> dict[str, Any]:
        return {
            "problem": self.problem,
            "sampler": self.sampler,
            "kind": self.kind,
            "arch": self.arch.as_dict(),
            "horizons": list(self.horizons),
            "objective": self.objective,
            "balanced_fraction": self.balanced_fraction,
            "lr": self.lr,
            "batch": self.batch,
            "seed": self.seed,
            "dataset": self.dataset if not isinstance(self.dataset, tuple) else list(self.dataset),
            "constraint_penalty": self.constraint_penalty,
            "lr_schedule": self.lr_schedule,
            "warmup": self.warmup,
            "decay_iterations": self.decay_iterations,
            "constraint_method": self.constraint_method,
            "constraint_margin": self.constraint_margin,
            "dynamics": self.dynamics,
            "grad_clip": self.grad_clip,
            "loss_scale": self.loss_scale,
            "imitation_iterations": self.imitation_iterations,
            "imitation_weight": self.imitation_weight,
            "imitation_tails": self.imitation_tails,
            "imitation_loss": self.imitation_loss,
            "imitation_sobolev": self.imitation_sobolev,
            "init_from": self.init_from,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainSettings:
        """Stored settings; a field a run was stored without resumes as it was trained
        (:data:`LEGACY`: no penalty, no clipping, an unscaled loss), the same objective; one
        stored before the schedule fields had a constant ``lr`` (their defaults)."""
        return cls(
            **{
                **LEGACY,
                **d,
                "arch": Arch.from_dict(d["arch"]),
                "horizons": tuple(d["horizons"]),
                "dataset": tuple(d["dataset"]) if isinstance(d.get("dataset"), list) else d.get("dataset"),
            }
        )


def learning_rate(settings: TrainSettings, iteration: int) -> float:
    """The lr of step ``iteration + 1``: a function of the iteration alone, so resume stays exact.

    Linear warm-up over ``warmup`` steps (a high ``lr`` on a fresh GRU otherwise starts with
    oversized Adam steps), then constant or a cosine from ``lr`` to ``COSINE_FLOOR * lr`` at
    ``decay_iterations``. After an imitation warm start the warm-up is run again: the rollout
    loss's gradients are orders of magnitude larger than the imitation loss's, and Adam's fresh
    moments (:meth:`Trainer.step` resets them there) would otherwise take full-size steps at once.
    """
    s = settings
    since = iteration - s.imitation_iterations if 0 < s.imitation_iterations <= iteration else iteration
    scale = min(1.0, (since + 1) / s.warmup) if s.warmup else 1.0
    if s.lr_schedule == "cosine":
        done = min(1.0, iteration / s.decay_iterations)
        scale *= COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * done))
    return s.lr * scale


def imitation_objective(
    net: Any, x0: Tensor, ref: Tensor, targets: dict[int, Tensor], span: Tensor, loss: str = "squared"
) -> Tensor:
    """Mean over the horizons labelled in the batch of the squared or absolute error to ``u0*^N``,
    in units of the control range (:data:`IMITATION_LOSSES`)."""
    u = net(x0, ref)
    total = torch.zeros(())
    used = 0
    for n, target in targets.items():
        ok = torch.isfinite(target).all(dim=-1)
        if ok.any():  # a batch of tails may hold no label of a long horizon
            err = (u[ok, n - 1] - target[ok]) / span
            total = total + (err.abs() if loss == "absolute" else err.square()).mean()
            used += 1
    return total / max(used, 1)


def sobolev_objective(
    net: Any, x0: Tensor, ref: Tensor, horizon: Tensor, jac: Tensor, v: Tensor, span: Tensor, loss: str
) -> Tensor:
    """Mean error of the network's derivative along ``v (B, n_x)`` at ``x0``, column ``horizon - 1``
    of each row, against the label's ``jac (B, n_u, n_x) @ v`` (forward mode, :func:`torch.func.jvp`),
    in units of the control range, squared or absolute like the imitation loss."""
    _, du = torch.func.jvp(lambda x: net(x, ref), (x0,), (v,))
    pred = du[torch.arange(len(x0)), horizon - 1]
    err = (pred - torch.einsum("bij,bj->bi", jac, v)) / span
    return (err.abs() if loss == "absolute" else err.square()).mean()


def constraint_excess(problem: Problem, x_next: Tensor, u: Tensor, margin: float = 0.0) -> Tensor:
    """``max(0, h_j(x_i, u_{i-1}) + margin_j)`` per row and constraint ``(B, n_h)`` (torch), with
    ``margin_j = margin * max(1, |scale_j|)`` (a tightened constraint: the policy keeps clear of it)."""
    if not problem.n_h:
        return torch.zeros((*x_next.shape[:-1], 0), dtype=x_next.dtype)
    h = problem.constraints(x_next, u, torch_ops())
    if margin:
        h = h + margin * torch.as_tensor(np.maximum(1.0, np.abs(problem.constraint_scale)), dtype=h.dtype)
    return torch.relu(h)


def constraint_violation(problem: Problem, x_next: Tensor, u: Tensor, margin: float = 0.0) -> Tensor:
    """``sum_j max(0, h_j(x_i, u_{i-1}) + margin_j)^2`` per row (torch): 0 where feasible, differentiable."""
    return constraint_excess(problem, x_next, u, margin).square().sum(dim=-1)


def terminal_cost(problem: Problem, x_last: Tensor, r_last: Tensor) -> Tensor | None:
    """``V_f(x_N, r_N)`` per row (torch), or None for a problem without a terminal cost."""
    return problem.terminal_cost(x_last, r_last, torch_ops()) if problem.has_terminal_cost else None


class Rollout(NamedTuple):
    """Per row: the cost ``V``, the squared violation ``P`` and the excess per constraint ``E (B, n_h)``."""

    cost: Tensor
    violation: Tensor
    excess: Tensor


def rollout_terms(
    net: Any, problem: Problem, x0: Tensor, ref: Tensor, starts: Tensor | None, margin: float = 0.0
) -> Rollout:
    """Per row ``(V, P, E)`` of the shrinking-horizon rollout ``u_{i-1} = pi^{N-i+1}(x_{i-1}, r_{i..N})``:
    ``V = sum_i l(x_i, r_i, u_{i-1}) + V_f(x_N, r_N)``, ``P = sum_i sum_j e_ij^2`` and
    ``E_j = sum_i e_ij`` with ``e_ij = max(0, h_j(x_i, u_{i-1}) + margin_j)`` (:func:`constraint_excess`).

    ``V`` is the differentiable twin of :func:`harness.simulation.shrinking_horizon_rollout`'s
    cost (a test proves they agree). ``starts`` (B,) gives each row's first step (1 = the paper's
    rollout); before it the row holds its ``x0`` and adds no cost or penalty, so ``pi^{N-s+1}``
    meets a fresh state. Every row ends at step N, where ``V_f`` is added.

    Rows that have not started are not evaluated at all: sorted by ``starts``, the rows active at
    step i are a prefix, so step i runs the policy and the dynamics on that prefix only (the
    balanced objective's default restarts skip ~30% of the GRU cycles this way; the rows, costs
    and gradients are the same as masking, up to float summation order).
    """
    ops = torch_ops()
    n_rows, n_steps = x0.shape[0], ref.shape[1]
    if starts is None:
        order, active = None, [n_rows] * n_steps
    else:
        order = torch.argsort(starts, stable=True)
        x0, ref = x0[order], ref[order]
        steps = torch.arange(1, n_steps + 1, dtype=starts.dtype)
        active = torch.searchsorted(starts[order].contiguous(), steps, right=True).tolist()
    x = x0
    total = torch.zeros(n_rows, dtype=x0.dtype)
    excess = torch.zeros((n_rows, problem.n_h), dtype=x0.dtype)
    violation = torch.zeros(n_rows, dtype=x0.dtype)
    for i, m in enumerate(active, start=1):
        if m == 0:
            continue
        xa = x[:m]
        u = net.last(xa, ref[:m, i - 1 :])
        x_next = problem.step(xa, u, ops)
        total = total + pad_rows(problem.utility(x_next, ref[:m, i - 1], u, ops), n_rows)
        if problem.n_h:
            e = constraint_excess(problem, x_next, u, margin)
            violation = violation + pad_rows(e.square().sum(dim=-1), n_rows)
            excess = excess + pad_rows(e, n_rows)
        x = x_next if m == n_rows else torch.cat([x_next, x[m:]])
    final = terminal_cost(problem, x, ref[:, -1])
    if final is not None:
        total = total + final
    if order is None:
        return Rollout(total, violation, excess)
    inverse = torch.argsort(order)
    return Rollout(total[inverse], violation[inverse], excess[inverse])


def masked_rollout_terms(
    net: Any, problem: Problem, x0: Tensor, ref: Tensor, starts: Tensor | None, margin: float = 0.0
) -> Rollout:
    """:func:`rollout_terms` as it was first written: every row at every step, the unstarted
    ones masked out. Kept as the reference the prefix evaluation is tested against, and as the
    baseline code path of the time-to-accuracy benchmark."""
    ops = torch_ops()
    x = x0
    total = torch.zeros(x0.shape[0], dtype=x0.dtype)
    violation = torch.zeros(x0.shape[0], dtype=x0.dtype)
    excess = torch.zeros((x0.shape[0], problem.n_h), dtype=x0.dtype)
    for i in range(1, ref.shape[1] + 1):
        u = net.last(x, ref[:, i - 1 :])
        x_next = problem.step(x, u, ops)
        cost = problem.utility(x_next, ref[:, i - 1], u, ops)
        e = constraint_excess(problem, x_next, u, margin)
        if starts is None:
            x, total = x_next, total + cost
        else:
            active = starts <= i
            x = torch.where(active[:, None], x_next, x)
            total = total + torch.where(active, cost, torch.zeros_like(cost))
            e = torch.where(active[:, None], e, torch.zeros_like(e))
        excess, violation = excess + e, violation + e.square().sum(dim=-1)
    final = terminal_cost(problem, x, ref[:, -1])
    return Rollout(total if final is None else total + final, violation, excess)


def pad_rows(v: Tensor, n_rows: int) -> Tensor:
    """``v`` (m, ...) extended with zero rows to ``n_rows``: the rows that have not started add nothing."""
    return v if v.shape[0] == n_rows else torch.cat([v, v.new_zeros((n_rows - v.shape[0], *v.shape[1:]))])


def constraint_loss(rollout: Rollout, penalty: float = 0.0, multipliers: Tensor | None = None) -> Tensor:
    """Per row ``penalty * P + sum_j lambda_j E_j``: the quadratic penalty, plus the multipliers'
    linear term of the augmented Lagrangian."""
    loss = penalty * rollout.violation if penalty else torch.zeros_like(rollout.cost)
    return loss if multipliers is None else loss + rollout.excess @ multipliers


def rollout_cost(
    net: Any,
    problem: Problem,
    x0: Tensor,
    ref: Tensor,
    starts: Tensor | None,
    penalty: float = 0.0,
    margin: float = 0.0,
    multipliers: Tensor | None = None,
) -> Tensor:
    """Per row ``V`` of :func:`rollout_terms` plus its :func:`constraint_loss` (``penalty = 0`` and
    no multipliers: the MPC cost ``V``)."""
    rollout = rollout_terms(net, problem, x0, ref, starts, margin)
    return rollout.cost + constraint_loss(rollout, penalty, multipliers)


def rmpc_objective(
    net: Any, problem: Problem, x0: Tensor, ref: Tensor, starts: Tensor | None, penalty: float = 0.0
) -> Tensor:
    """The batch mean of :func:`rollout_cost`: Algorithm 1's loss (or the balanced variant's)."""
    return rollout_cost(net, problem, x0, ref, starts, penalty).mean()


def mlp_objective(
    bank: MLPBank,
    problem: Problem,
    x0: Tensor,
    ref: Tensor,
    penalty: float = 0.0,
    margin: float = 0.0,
    multipliers: Tensor | None = None,
    excess: list[Tensor] | None = None,
) -> Tensor:
    """Sum over the bank's horizons of the mean N-step cost of network N's sequence (stage costs,
    terminal cost, and the :func:`constraint_loss` of its open-loop states); the batch mean of
    each horizon's excess per constraint is appended to ``excess`` when given."""
    ops = torch_ops()
    total = torch.zeros(())
    for n in bank.horizons:
        u = bank.nets[str(n)].sequence(x0, ref)
        x = x0
        sums = torch.zeros((x0.shape[0], problem.n_h), dtype=x0.dtype)
        for i in range(n):
            x = problem.step(x, u[:, i], ops)
            total = total + problem.utility(x, ref[:, i], u[:, i], ops).mean()
            if problem.n_h and (penalty or multipliers is not None):
                e = constraint_excess(problem, x, u[:, i], margin)
                sums = sums + e
                if penalty:
                    total = total + penalty * e.square().sum(dim=-1).mean()
        if multipliers is not None:
            total = total + (sums @ multipliers).mean()
        if excess is not None:
            excess.append(sums.mean(dim=0).detach())
        final = terminal_cost(problem, x, ref[:, n - 1])
        if final is not None:
            total = total + final.mean()
    return total


def cost_scale(problem: Problem, x0: np.ndarray, ref: np.ndarray) -> float:
    """The rollout losses' unit: the mean cost of holding the controls at the centre of their box
    over the references' horizon from ``x0`` (what an untrained policy roughly pays), so one lr,
    one clipping norm and one penalty weight mean the same on every problem. 1 if not positive."""
    mid = (problem.u_min + problem.u_max) / 2
    u = np.broadcast_to(mid, (*ref.shape[:2], problem.n_u))
    with np.errstate(all="ignore"):
        scale = float(np.mean(problem.cost(x0, u, ref)))
    return scale if 0 < scale < math.inf else 1.0


@dataclass
class Evaluator:
    """``e_N`` of a policy on fixed points with known first optimal controls ``u0[N] (S, n_u)``."""

    x0: np.ndarray
    ref: np.ndarray
    u0: dict[int, np.ndarray]
    #: which rows are the sampled points (the others are tails, :func:`tail_points`); None: all
    base: np.ndarray | None = None

    def __call__(self, policy: Policy) -> dict[int, float]:
        cycles = min(policy.max_cycles, self.ref.shape[1], max(self.u0))
        answered = set(getattr(policy, "horizons", range(1, cycles + 1)))  # mlp: only its own N
        wanted = {n: u for n, u in self.u0.items() if n <= cycles and n in answered}
        u = policy.controls(self.x0, self.ref[:, :cycles])
        return policy_error(wanted, u)

    @classmethod
    def from_dataset(cls, path: Path, problem: Problem, tails: bool = False) -> Evaluator:
        """A dataset's points and first optimal controls; with ``tails``, also every later state of
        each optimal trajectory (:func:`tail_points`)."""
        from harness.dataset import load_dataset

        return cls.from_data(load_dataset(path, problem=problem), problem, tails, str(path))

    @classmethod
    def from_data(cls, data: Any, problem: Problem, tails: bool = False, path: str = "") -> Evaluator:
        """:meth:`from_dataset` of a dataset already loaded (``path`` names it in errors)."""
        if data.problem.spec != problem.spec:
            raise PolicyError(
                f"eval dataset {path} is for {json.dumps(data.problem.spec)}, not {json.dumps(problem.spec)}"
            )
        points = cls(np.asarray(data.x0), np.asarray(data.ref), data.u0())
        return tail_points(points, data.x, data.u) if tails else points


def tails(
    ref: np.ndarray, x: dict[int, np.ndarray], u: dict[int, np.ndarray]
) -> Iterator[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Every tail of the optimal trajectories ``x[N], u[N]`` from points with references ``ref``:
    ``(N, k, ok, x_k, r, u_k..u_(N-1))`` for ``k = 1..N-1``, over the points ``ok`` whose solve
    gave one (a failed solve, NaN, gives none); ``r`` is ``r_(k+1..)`` padded with the last
    reference to ``ref``'s length. By the principle of optimality the tail is optimal for the
    (N-k)-step problem from ``x_k``."""
    n_ref = ref.shape[1]
    for n in sorted(u):
        for k in range(1, n):
            ok = np.all(np.isfinite(x[n][:, k]), axis=-1) & np.all(np.isfinite(u[n][:, k]), axis=-1)
            if not ok.any():
                continue
            tail = ref[ok, k:]
            pad = np.repeat(tail[:, -1:], k, axis=1)  # beyond r_N: the last reference held
            yield n, k, ok, x[n][ok, k], np.concatenate([tail, pad], axis=1)[:, :n_ref], u[n][ok, k:]


def tail_points(points: Evaluator, x: dict[int, np.ndarray], u: dict[int, np.ndarray]) -> Evaluator:
    """``points`` plus the tails of every optimal trajectory (:func:`tails`), by the principle of
    optimality: each N-step label gives N-1 more, one horizon each (``u0[N-k]`` at ``x_k``; the
    other horizons NaN there, skipped by the loss). They are states the optimal closed loop
    visits, which sampling rarely draws."""
    n_u = next(iter(points.u0.values())).shape[-1]
    # every horizon a tail gives, also those the dataset was not labelled at (N = 5, 10, ... give
    # the ones between): NaN for the sampled points there
    horizons = sorted({*points.u0, *(n - k for n in u for k in range(1, n))})
    rows_x, rows_ref = [points.x0], [points.ref]
    rows_u = {m: [points.u0.get(m, np.full((len(points.x0), n_u), np.nan))] for m in horizons}
    for n, k, ok, x_k, r, u_k in tails(points.ref, x, u):
        rows_x.append(x_k)
        rows_ref.append(r)
        for m in rows_u:
            rows_u[m].append(u_k[:, 0] if m == n - k else np.full((int(ok.sum()), n_u), np.nan))
    base = np.zeros(sum(len(r) for r in rows_x), dtype=bool)
    base[: len(points.x0)] = True
    u0 = {m: np.concatenate(v) for m, v in rows_u.items()}
    return Evaluator(np.concatenate(rows_x), np.concatenate(rows_ref), u0, base)


@dataclass
class Jacobians:
    """Labels' first-control sensitivities: per row its state, references, horizon and ``du0*/dx0``."""

    x0: np.ndarray
    ref: np.ndarray
    horizon: np.ndarray
    jac: np.ndarray


def label_jacobians(
    problem: Problem,
    data: Any,
    with_tails: bool = False,
    progress: bool = False,
    horizons: Any = None,
    n_ref: int | None = None,
) -> Jacobians:
    """``du0*/dx0`` of every certified label of a loaded dataset (and of their :func:`tails`) at
    ``horizons`` (default: all), by :class:`~harness.solvers.sensitivity.Sensitivity`, with
    references cut to ``n_ref`` steps; degenerate points (no derivative) are left out."""
    from harness.solvers.sensitivity import Sensitivity

    sens = Sensitivity(problem)
    n_ref = n_ref or data.ref.shape[1]
    groups = [(n, np.asarray(data.x0), np.asarray(data.ref), data.u[n]) for n in sorted(data.u)]
    if with_tails:
        groups += [
            (n - k, x_k, r, u_k) for n, k, _, x_k, r, u_k in tails(np.asarray(data.ref), data.x, data.u)
        ]
    if horizons is not None:
        wanted = set(horizons)
        groups = [g for g in groups if g[0] in wanted]
    rows: list[tuple[np.ndarray, np.ndarray, int, np.ndarray]] = []
    total = sum(len(g[1]) for g in groups)
    with progress_bar(total=total, desc="label sensitivities", unit="label", progress=progress) as done:
        for n, x0, ref, u in groups:
            for i in range(len(x0)):
                jac = sens.first_control(x0[i], ref[i], u[i][:n])
                if np.all(np.isfinite(jac)):
                    rows.append((x0[i], ref[i][:n_ref], n, jac))
            done.update(len(x0))
    if not rows:
        raise PolicyError(
            "no label has a sensitivity (every point degenerate or failed): drop --imitation-sobolev"
        )
    x0s, refs, ns, jacs = zip(*rows, strict=True)
    return Jacobians(np.stack(x0s), np.stack(refs), np.asarray(ns), np.stack(jacs))


@dataclass
class RunResult:
    iterations: int
    it_per_s: float
    stopped: str  # "done", "time-limit" or "interrupted"
    last_eval: dict[int, float] | None
    #: :meth:`Health.verdict` at the end: ``ok``, ``saturated`` (a warning) or ``stalled``
    health: str = "ok"
    #: one line on a health that is not ``ok``
    health_note: str = ""


class Trainer:
    """One training run; ``Trainer.resume(path)`` continues one exactly."""

    def __init__(self, settings: TrainSettings, progress: bool = False) -> None:
        self.problem = get_problem(settings.problem)
        if settings.dynamics == "auto":
            settings = dataclasses.replace(settings, dynamics=auto_dynamics(self.problem))
        #: the problem the rollouts step: its CasADi step through :mod:`harness.policies.bridge`, or itself
        self.dynamics = (
            BridgedProblem(self.problem, settings.batch) if settings.dynamics == "casadi" else self.problem
        )
        self.sampler: Sampler = make_sampler(self.problem, settings.sampler, n_ref=max(settings.horizons))
        self.probe = self.sampler.draw(np.random.default_rng(PROBE_SEED), PROBE_SIZE)
        if settings.loss_scale is None:
            settings = dataclasses.replace(settings, loss_scale=cost_scale(self.problem, *self.probe))
        self.settings = settings
        low, high = self.sampler.x0_box
        self.box = {**default_box(self.problem), "x_low": low.tolist(), "x_high": high.tolist()}
        torch.manual_seed(settings.seed)
        self.net = self._build()
        if settings.init_from is not None:
            self.net = self._initial_weights(settings.init_from)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=settings.lr)
        self.rng = np.random.default_rng(settings.seed)
        self.iteration = 0
        self.wall_s = 0.0
        self.data = self._imitation_data(progress) if settings.imitates else None
        self.health = Health(self.problem.u_min, self.problem.u_max)
        al = settings.constraint_method == "augmented-lagrangian" and self.problem.n_h
        #: the augmented Lagrangian's multipliers, one per path constraint (None: the penalty alone)
        self.multipliers: Tensor | None = torch.zeros(self.problem.n_h) if al else None
        #: the last rollout batch's mean excess per constraint (what the multipliers follow)
        self.excess: Tensor | None = None
        #: the pre-clipping gradient norms since the last record
        self.grad_norms: list[float] = []

    def _initial_weights(self, init: dict[str, str]) -> torch.nn.Module:
        """The network of ``init``'s checkpoint, refused unless it is the file named (by its SHA-256)
        and was trained as this run would be: the same kind, problem, horizons and architecture."""
        path = Path(init["path"])
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
        if digest != init["sha256"]:
            raise PolicyError(f"--init-from {path}: {'missing' if digest is None else 'changed since'}")
        ckpt = load_checkpoint(path, self.settings.kind)
        training = ckpt.config.get("training") or {}
        theirs = {
            **{k: ckpt.config.get(k) for k in ("kind", "problem", "arch")},
            "horizons": training.get("horizons"),
        }
        mine = {**self.settings.as_dict(), "problem": self.problem.spec}
        for key in ("kind", "problem", "horizons", "arch"):
            if theirs.get(key) != mine[key]:
                raise PolicyError(
                    f"--init-from {path} was trained with other {key} ({json.dumps(theirs.get(key))}, "
                    f"not {json.dumps(mine[key])})"
                )
        return restore(self._build, ckpt, path)

    def _imitation_data(self, progress: bool = False) -> Evaluator:
        """The datasets' points and targets (pooled), restricted to the horizons this policy learns;
        a horizon one dataset lacks has NaN targets there (skipped by the loss)."""
        from harness.dataset import load_dataset

        n_max = max(self.settings.horizons)
        wanted = self.settings.horizons if self.settings.kind == "mlp" else range(1, n_max + 1)
        parts, jacobians, loadeds = [], [], []
        for path in self.settings.datasets:
            loaded = load_dataset(Path(path), problem=self.problem)
            loadeds.append(loaded)
            data = Evaluator.from_data(loaded, self.problem, self.settings.imitation_tails, str(path))
            if data.ref.shape[1] < n_max:
                raise PolicyError(
                    f"dataset {path}: references cover {data.ref.shape[1]} steps, fewer than N = {n_max}"
                )
            missing = sorted(set(wanted) - set(data.u0))
            if self.settings.kind == "mlp" and missing:
                raise PolicyError(f"dataset {path} has no optimal controls for horizon(s) {missing}")
            parts.append(data)
        for loaded in loadeds:  # after the cheap checks
            if self.settings.imitation_sobolev:
                tails_too = self.settings.imitation_tails
                jacobians.append(label_jacobians(self.problem, loaded, tails_too, progress, wanted, n_max))
        x0 = np.concatenate([d.x0 for d in parts])
        ref = np.concatenate([d.ref[:, :n_max] for d in parts])
        n_u = self.problem.n_u
        u0 = {
            n: np.concatenate([d.u0.get(n, np.full((len(d.x0), n_u), np.nan)) for d in parts])
            for n in wanted
            if any(n in d.u0 for d in parts)
        }
        self.span = torch.tensor(control_range(u0), dtype=torch.float32)
        base = np.concatenate(
            [d.base if d.base is not None else np.ones(len(d.x0), dtype=bool) for d in parts]
        )
        #: row numbers of the sampled points and of the tails (an imitation batch draws half from each)
        self.base_rows, self.tail_rows = np.flatnonzero(base), np.flatnonzero(~base)
        #: the labels' sensitivities, pooled (None: no Sobolev term)
        self.jacobians = (
            Jacobians(
                *(np.concatenate([getattr(j, f) for j in jacobians]) for f in ("x0", "ref", "horizon", "jac"))
            )
            if jacobians
            else None
        )
        return Evaluator(x0, ref, u0, base)

    def _build(self) -> torch.nn.Module:
        s = self.settings
        if s.kind == "mlp":
            return MLPBank(self.problem, list(s.horizons), s.arch, self.box)
        if s.kind == "stepmlp":
            return build_stepmlp(self.problem, s.arch, s.horizons[0], self.box)
        return build_net(self.problem, s.arch, self.box)

    # -- one step ------------------------------------------------------------------------
    def batch(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """``x0, ref`` and the per-row extra of this step's loss: dataset rows while imitating,
        else restart steps (balanced) or None."""
        return self.imitation_batch() if self.imitating() else self.rollout_batch()

    def imitation_batch(self) -> tuple[Tensor, Tensor, Tensor]:
        """Dataset rows: their ``x0, ref`` and row numbers; with tails, half the batch from the sampled
        points (every horizon's label) and half from the tails (one each), so long horizons, which
        have few tails, keep their share."""
        b = self.settings.batch
        if self.tail_rows.size:
            half = b // 2
            rows = np.concatenate(
                [
                    self.base_rows[self.rng.integers(self.base_rows.size, size=b - half)],
                    self.tail_rows[self.rng.integers(self.tail_rows.size, size=half)],
                ]
            )
        else:
            rows = self.rng.integers(len(self.data.x0), size=b)
        x0, ref = self.data.x0[rows], self.data.ref[rows]
        as_float = torch.float32
        return torch.tensor(x0, dtype=as_float), torch.tensor(ref, dtype=as_float), torch.tensor(rows)

    def rollout_batch(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """Sampled ``x0, ref`` and, for the balanced objective, the restart steps."""
        s = self.settings
        x0, ref = self.sampler.draw(self.rng, s.batch)
        starts = None
        if s.objective == "balanced":
            n_max = s.horizons[0]
            restart = self.rng.random(s.batch) < s.balanced_fraction
            starts = torch.as_tensor(np.where(restart, self.rng.integers(1, n_max + 1, s.batch), 1))
        return torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(ref, dtype=torch.float32), starts

    def imitating(self) -> bool:
        """Whether this step fits the dataset's controls only (imitation, or a warm start's steps)."""
        s = self.settings
        return s.objective == "imitation" or self.iteration < s.imitation_iterations

    def loss(self, x0: Tensor, ref: Tensor, extra: Tensor | None) -> Tensor:
        """The imitation loss (control-range units) or the rollout loss over the cost scale."""
        if self.imitating():
            return self.imitation_loss(x0, ref, extra)
        s = self.settings
        penalty, margin, multipliers = s.constraint_penalty, s.constraint_margin, self.multipliers
        if s.kind == "mlp":
            seen: list[Tensor] = []
            cost = mlp_objective(self.net, self.dynamics, x0, ref, penalty, margin, multipliers, seen)
            self.excess = torch.stack(seen).mean(dim=0) if seen else None
        else:
            rollout = rollout_terms(self.net, self.dynamics, x0, ref, extra, margin)
            cost = (rollout.cost + constraint_loss(rollout, penalty, multipliers)).mean()
            self.excess = rollout.excess.mean(dim=0).detach()
        return cost / s.loss_scale

    def imitation_loss(self, x0: Tensor, ref: Tensor, rows: Tensor) -> Tensor:
        """The imitation loss of a batch of rows; with a Sobolev weight, plus the weighted Sobolev
        term on a batch of the labels' sensitivities (drawn here, after the rows)."""
        s = self.settings
        targets = {n: torch.tensor(u[rows.numpy()], dtype=torch.float32) for n, u in self.data.u0.items()}
        loss = imitation_objective(self.net, x0, ref, targets, self.span, s.imitation_loss)
        if not s.imitation_sobolev:
            return loss
        j = self.jacobians
        pick = self.rng.integers(len(j.x0), size=s.batch)
        low, high = (np.asarray(self.box[k]) for k in ("x_low", "x_high"))
        # a direction of a box-sized step in every coordinate, so each state moves on its own scale
        v = self.rng.standard_normal((s.batch, len(low))) * (high - low) / 2
        as_float = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
        term = sobolev_objective(
            self.net, as_float(j.x0[pick]), as_float(j.ref[pick]), torch.tensor(j.horizon[pick]),
            as_float(j.jac[pick]), as_float(v), self.span, s.imitation_loss,
        )  # fmt: skip
        return loss + s.imitation_sobolev * term

    def objective(self) -> Tensor:
        """This step's loss on fresh batches; after a warm start, plus the weighted imitation loss."""
        s = self.settings
        if self.imitating():
            return self.loss(*self.imitation_batch())
        loss = self.loss(*self.rollout_batch())
        if s.imitation_weight:
            loss = loss + s.imitation_weight * self.imitation_loss(*self.imitation_batch())
        return loss

    def step(self) -> float:
        """One Adam step; a non-finite loss or gradient raises before the weights are touched.

        At the end of an imitation warm start Adam's moments are reset: those of the imitation
        loss say nothing about the rollout loss's scale."""
        if self.iteration == self.settings.imitation_iterations > 0:
            self.optimizer.state.clear()
        loss = self.objective()
        if not torch.isfinite(loss):
            raise PolicyError(f"training diverged at iteration {self.iteration + 1} (loss {float(loss)})")
        self.optimizer.zero_grad()
        loss.backward()
        clip = self.settings.grad_clip or math.inf
        norm = float(torch.nn.utils.clip_grad_norm_(self.net.parameters(), clip))
        if not math.isfinite(norm):
            raise PolicyError(f"training diverged at iteration {self.iteration + 1} (gradient norm {norm})")
        self.grad_norms.append(norm)
        lr = learning_rate(self.settings, self.iteration)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        if self.multipliers is not None and self.excess is not None and not self.imitating():
            step = self.settings.constraint_penalty / MULTIPLIER_PERIOD
            self.multipliers = self.multipliers + step * self.excess
        self.iteration += 1
        return float(loss.detach())

    def measure(self) -> dict[str, Any]:
        """The health fields of a record: gradient norms since the last one, probe saturation and
        movement (:class:`~harness.policies.health.Health`)."""
        rec: dict[str, Any] = {}
        if self.grad_norms:
            norms = np.asarray(self.grad_norms)
            rec["grad_norm"] = float(norms.mean())
            if self.settings.grad_clip:
                rec["clipped"] = float(np.mean(norms > self.settings.grad_clip))
            self.grad_norms.clear()
        if self.multipliers is not None:
            rec["multipliers"] = [float(v) for v in self.multipliers]
        x0, ref = self.probe
        return {**rec, **self.health.measure(self.policy().controls(x0, ref))}

    def policy(self) -> Policy:
        if self.settings.kind == "mlp":
            return MLPPolicy(self.net, self.problem)
        if self.settings.kind == "stepmlp":
            return StepMLPPolicy(self.net, self.problem)
        return RMPCPolicy(self.net, self.problem, self.settings.horizons[0])

    # -- checkpoints ----------------------------------------------------------------------
    def checkpoint(self) -> Checkpoint:
        s = self.settings
        config = {
            "kind": s.kind,
            "problem": self.problem.spec,
            "arch": s.arch.as_dict(),
            "box": self.box,
            "training": {**s.as_dict(), "iteration": self.iteration, "wall_s": self.wall_s},
            "versions": versions(),
        }
        single = s.kind in SINGLE_HORIZON
        config["horizon" if single else "horizons"] = s.horizons[0] if single else list(s.horizons)
        resume = {
            **({"multipliers": self.multipliers.tolist()} if self.multipliers is not None else {}),
            "optimizer": self.optimizer.state_dict(),
            "numpy_rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
        }
        return Checkpoint(config, self.net.state_dict(), resume)

    @classmethod
    def resume(cls, path: Path, problem: str | Problem | None = None) -> Trainer:
        """Continue a run from its checkpoint; only a resume state sealed by its digest is used."""
        path = Path(path)
        ckpt = load_checkpoint(path)
        if not ckpt.resume:
            raise CheckpointError(f"{path} has no optimizer/RNG state to resume from")
        if not ckpt.resume_sealed:
            raise CheckpointError(
                f"{path} has an optimizer/RNG state without a resume digest (written by an older "
                "harness), so it cannot be checked: it loads as a policy, but --resume refuses it"
            )
        training = ckpt.config.get("training")
        try:
            settings = TrainSettings.from_dict(
                {k: v for k, v in training.items() if k not in ("iteration", "wall_s")}
            )
            iteration, wall_s = int(training["iteration"]), float(training["wall_s"])
        except (AttributeError, KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: no usable training settings ({err})".splitlines()[0]) from None
        problem_from_stored(settings.problem, problem, source=str(path))  # a checkpoint never picks code
        trainer = cls(dataclasses.replace(settings, init_from=None))
        trainer.settings = settings
        trainer.net = restore(trainer._build, ckpt, path)
        trainer.optimizer = torch.optim.Adam(trainer.net.parameters(), lr=settings.lr)
        resume = ckpt.resume
        try:
            trainer.optimizer.load_state_dict(resume["optimizer"])
            trainer.rng.bit_generator.state = json.loads(resume["numpy_rng"])
            torch.set_rng_state(resume["torch_rng"])
            if trainer.multipliers is not None:
                trainer.multipliers = torch.tensor(resume["multipliers"], dtype=torch.float32)
                if trainer.multipliers.shape != (trainer.problem.n_h,):
                    raise ValueError(f"{trainer.problem.n_h} multipliers expected")
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise CheckpointError(f"{path}: unusable optimizer/RNG state ({err})".splitlines()[0]) from None
        trainer.iteration, trainer.wall_s = iteration, wall_s
        return trainer

    # -- the loop -------------------------------------------------------------------------
    def run(
        self,
        iterations: int,
        *,
        time_limit: float | None = None,
        evaluator: Callable[[Policy], dict[int, float]] | None = None,
        eval_every: int = 250,
        log: Callable[[dict[str, Any]], None] | None = None,
        checkpoint_path: Path | None = None,
        checkpoint_every: int | None = None,
        quiet: bool = False,
        label: str = "",
    ) -> RunResult:
        """Train until ``iterations`` in total (resumed runs count what they had), or the time limit.

        Every ``eval_every`` iterations (and at the end) logs the mean loss since the last
        record and, with an ``evaluator``, ``e_N`` per horizon. The checkpoint is written
        every ``checkpoint_every`` iterations and always on the way out, even on Ctrl-C.
        """
        start_it, session_t0 = self.iteration, time.perf_counter()
        losses: list[float] = []
        last_eval, stopped = None, "done"
        bar = progress_bar(
            total=iterations, initial=self.iteration, progress=not quiet, desc=label or "train", unit="it"
        )

        def record() -> None:
            nonlocal last_eval
            rec: dict[str, Any] = {"iteration": self.iteration, "wall_s": round(self.wall_s, 3)}
            if losses:
                rec["loss"] = float(np.mean(losses))
            rec.update(self.measure())
            if evaluator is not None:
                last_eval = evaluator(self.policy())
                rec["e_N"] = {str(n): e for n, e in last_eval.items()}
                bar.set_postfix(
                    loss=f"{rec.get('loss', float('nan')):.4g}", e_max=f"{max(last_eval.values()):.2%}"
                )
            losses.clear()
            if log is not None:
                log(rec)

        try:
            while self.iteration < iterations:
                if time_limit is not None and time.perf_counter() - session_t0 >= time_limit:
                    stopped = "time-limit"
                    break
                t0 = time.perf_counter()
                loss = self.step()
                self.wall_s += time.perf_counter() - t0
                losses.append(loss)
                bar.update(1)
                if evaluator is None:
                    bar.set_postfix(loss=f"{loss:.4g}")
                if self.iteration % eval_every == 0:
                    record()
                if checkpoint_path and checkpoint_every and self.iteration % checkpoint_every == 0:
                    save_checkpoint(checkpoint_path, self.checkpoint())
        except KeyboardInterrupt:
            stopped = "interrupted"
        finally:
            bar.close()
            if losses or (evaluator is not None and last_eval is None):
                record()
            if checkpoint_path is not None:
                save_checkpoint(checkpoint_path, self.checkpoint())
        elapsed = time.perf_counter() - session_t0
        done = self.iteration - start_it
        rate = done / elapsed if elapsed > 0 else 0.0
        return RunResult(done, rate, stopped, last_eval, self.health.verdict(), self.health.explain())
