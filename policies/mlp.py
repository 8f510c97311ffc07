"""The fixed-horizon feed-forward baseline the paper compares against: one network per N.

Network ``N`` maps ``[x0, r_1..r_N]`` to the whole control sequence ``u_0..u_{N-1}`` and is
trained on the N-step cost itself (the classic approximate-MPC set-up). As a policy it
answers only for the horizons it has a network for: the other columns are NaN, so a
check that needs them sees that they are missing instead of a made-up value.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from harness.policies.checkpoint import CheckpointError, config_field, load_checkpoint
from harness.policies.rmpc import (
    Arch,
    Normaliser,
    TorchPolicy,
    arch_of,
    bound_buffers,
    bounded,
    box_of,
    default_box,
    mlp_head,
    problem_of,
    restore,
)
from torch import Tensor, nn

from harness.problems import Problem


class MLPNet(nn.Module):
    """``(x0, r_1..r_N) -> u_0..u_{N-1}`` for one horizon N, in ``[u_min, u_max]`` (:func:`bounded`)."""

    def __init__(
        self,
        n_x: int,
        n_r: int,
        u_max: np.ndarray,
        horizon: int,
        arch: Arch,
        box: dict,
        u_min: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        self.horizon, self.n_u = horizon, len(u_max)
        self.x_norm = Normaliser(box["x_low"], box["x_high"])
        self.r_norm = Normaliser(box["r_low"], box["r_high"])
        self.body = mlp_head(n_x + horizon * n_r, arch.head, arch.activation, horizon * self.n_u)
        bound_buffers(self, u_min, u_max)

    def sequence(self, x0: Tensor, ref: Tensor) -> Tensor:
        """``(B, N, n_u)``: the open-loop controls the N-step objective rolls out."""
        inp = torch.cat([self.x_norm(x0), self.r_norm(ref[:, : self.horizon]).flatten(1)], dim=-1)
        return bounded(self.body(inp).view(-1, self.horizon, self.n_u), self.u_min, self.u_max)


class MLPBank(nn.Module):
    """One :class:`MLPNet` per horizon; ``forward`` fills column N-1 from network N, NaN elsewhere."""

    def __init__(self, problem: Problem, horizons: list[int], arch: Arch, box: dict | None = None) -> None:
        super().__init__()
        self.arch, self.box, self.horizons = arch, box or default_box(problem), sorted(horizons)
        self.nets = nn.ModuleDict(
            {
                str(n): MLPNet(problem.n_x, problem.n_r, problem.u_max, n, arch, self.box, problem.u_min)
                for n in self.horizons
            }
        )

    def forward(self, x0: Tensor, ref: Tensor) -> Tensor:
        cycles = ref.shape[1]
        out = torch.full((x0.shape[0], cycles, self.nets[str(self.horizons[0])].n_u), float("nan"))
        for n in self.horizons:
            if n <= cycles:
                out[:, n - 1] = self.nets[str(n)].sequence(x0, ref)[:, 0]
        return out


class MLPPolicy(TorchPolicy):
    """The ``mlp:PATH`` backend."""

    def __init__(self, net: MLPBank, problem: Problem, name: str = "mlp") -> None:
        self.net = net.eval()
        self.problem = problem
        self.max_cycles = max(net.horizons)
        #: the horizons it answers for (other columns are NaN)
        self.horizons = list(net.horizons)
        self.name = name


def load_mlp(path: str | Path, problem: Problem | None = None) -> MLPPolicy:
    """``mlp:PATH``: a checkpoint written by ``harness train --policy mlp`` (never runs code)."""
    path = Path(path)
    ckpt = load_checkpoint(path, "mlp")
    pb = problem_of(ckpt.config, problem, path)
    arch, box = arch_of(ckpt.config, path), box_of(ckpt.config, pb, path)
    horizons = config_field(ckpt.config, "horizons", list, path)
    if not horizons or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in horizons):
        raise CheckpointError(f"{path}: config field 'horizons' must be a non-empty list of integers >= 1")
    bank = restore(lambda: MLPBank(pb, list(horizons), arch, box), ckpt, path)
    return MLPPolicy(bank, pb, f"mlp:{path}")
