"""The step-indexed MLP baseline (GOPS FHADP style): one feed-forward network, the horizon an input.

``u^k = pi(x, r_1..r_k, k) = mid + half tanh(head([x_norm(x), r_norm(r_1..r_k), 0.., k / N_max]))``:
the k references are normalised like RMPC's, zero-padded to ``N_max`` steps and flattened, and
``k / N_max`` tells the network which horizon it answers. It is the closest non-recurrent rival of
:class:`harness.policies.rmpc.RMPCNet`: the same inputs, the same bounded output, trained by the same
objectives (:func:`harness.policies.training.rollout_terms` calls :meth:`StepMLPNet.last` exactly as it
calls the GRU's), but every horizon is one forward pass of the whole network instead of c GRU
cycles. Column c sees only ``r_1..r_c`` (the rest of its input is zeros), so the anytime property
(the first c columns of a C-column call equal a c-column call) holds by construction.

The architecture's ``head`` is the network's hidden layers; its ``hidden`` (the GRU width of an
RMPC network) is stored but unused, so ``--arch small`` means the same head for both kinds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from harness.policies.base import PolicyError
from harness.policies.checkpoint import load_checkpoint
from harness.policies.rmpc import (
    Arch,
    Normaliser,
    TorchPolicy,
    arch_of,
    bound_buffers,
    bounded,
    box_of,
    default_box,
    horizon_of,
    mlp_head,
    problem_of,
    restore,
)
from torch import Tensor, nn

from harness.problems import Problem


class StepMLPNet(nn.Module):
    """``(x0 (B, n_x), ref (B, C, n_r)) -> (B, C, n_u)`` for ``C <= n_max``; column c-1 is ``pi^c``."""

    def __init__(
        self,
        n_x: int,
        n_r: int,
        u_max: np.ndarray,
        n_max: int,
        arch: Arch,
        box: dict[str, list[float]],
        u_min: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        if n_max < 1:
            raise PolicyError(f"a step-indexed MLP needs N_max >= 1, got {n_max}")
        self.arch, self.box, self.n_max = arch, box, int(n_max)
        self.x_norm = Normaliser(box["x_low"], box["x_high"])
        self.r_norm = Normaliser(box["r_low"], box["r_high"])
        self.head = mlp_head(n_x + self.n_max * n_r + 1, arch.head, arch.activation, len(u_max))
        bound_buffers(self, u_min, u_max)

    def _padded(self, ref: Tensor) -> Tensor:
        """``r_norm(ref)`` zero-padded to ``(B, n_max, n_r)``; a ``ref`` of 0 or > n_max steps is refused."""
        steps = ref.shape[1]
        if not 1 <= steps <= self.n_max:
            raise PolicyError(
                f"a step-indexed MLP for N_max = {self.n_max} answers 1..{self.n_max} steps, got {steps}"
            )
        return F.pad(self.r_norm(ref), (0, 0, 0, self.n_max - steps))

    def _pi(self, x: Tensor, rn: Tensor, k: Tensor) -> Tensor:
        """``pi`` on rows: ``x (M, n_x)``, ``rn (M, n_max, n_r)`` zero past step ``k (M,)``."""
        inp = torch.cat([self.x_norm(x), rn.flatten(1), (k.to(x.dtype) / self.n_max).unsqueeze(-1)], dim=-1)
        return bounded(self.head(inp), self.u_min, self.u_max)

    def last(self, x0: Tensor, ref: Tensor) -> Tensor:
        """``pi^k(x0, r_1..r_k)`` for ``k = ref.shape[1]``, ``(B, n_u)`` (what training rolls out)."""
        k = torch.full((x0.shape[0],), ref.shape[1])
        return self._pi(x0, self._padded(ref), k)

    def forward(self, x0: Tensor, ref: Tensor) -> Tensor:
        """Every column at once: ``B * C`` rows through the network in one call."""
        batch, cycles = ref.shape[:2]
        rn = self._padded(ref)
        steps = torch.arange(1, cycles + 1)
        seen = torch.arange(self.n_max)[None, :] < steps[:, None]  # (C, n_max): column c sees r_1..r_c
        rows = torch.where(seen[None, :, :, None], rn[:, None], rn.new_zeros(()))  # (B, C, n_max, n_r)
        u = self._pi(x0.repeat_interleave(cycles, dim=0), rows.flatten(0, 1), steps.repeat(batch))
        return u.view(batch, cycles, -1)


def build_stepmlp(
    problem: Problem, arch: Arch, n_max: int, box: dict[str, list[float]] | None = None
) -> StepMLPNet:
    return StepMLPNet(
        problem.n_x, problem.n_r, problem.u_max, n_max, arch, box or default_box(problem), problem.u_min
    )


class StepMLPPolicy(TorchPolicy):
    """The ``stepmlp:PATH`` backend; ``max_cycles`` is the N_max it was trained for."""

    def __init__(self, net: StepMLPNet, problem: Problem, name: str = "stepmlp") -> None:
        self.net = net.eval()
        self.problem = problem
        self.max_cycles = net.n_max
        self.name = name


def load_stepmlp(path: str | Path, problem: Problem | None = None) -> StepMLPPolicy:
    """``stepmlp:PATH``: a checkpoint written by ``harness train --policy stepmlp``.

    Never runs code from the file (read with ``weights_only``, :mod:`harness.policies.checkpoint`), and
    every config field is checked before use, as :func:`harness.policies.rmpc.load_rmpc` does.
    """
    path = Path(path)
    ckpt = load_checkpoint(path, "stepmlp")
    pb = problem_of(ckpt.config, problem, path)
    arch, box = arch_of(ckpt.config, path), box_of(ckpt.config, pb, path)
    horizon = horizon_of(ckpt.config, "horizon", path)
    net = restore(lambda: build_stepmlp(pb, arch, horizon, box), ckpt, path)
    return StepMLPPolicy(net, pb, f"stepmlp:{path}")
