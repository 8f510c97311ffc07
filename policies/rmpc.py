"""The recurrent RMPC policy: one GRU cycle per horizon step, every horizon in one pass.

``h_0 = 0``, ``h_c = GRU([x0, r_c], h_{c-1})``, ``u^c = mid + half tanh(head(h_c))`` with
``mid = (u_max + u_min) / 2`` and ``half = (u_max - u_min) / 2`` (:func:`bounded`, any box,
asymmetric ones too): column ``c-1`` approximates the first optimal control of the c-step
problem, and because the recurrence is causal, the first c columns of a C-cycle call equal a
c-cycle call (the anytime property). Inputs are normalised to [-1, 1] by the sampling box the
policy was trained on, which is stored with the weights, as are both control bounds.

Checkpoints written before asymmetric bounds store only the ``u_max`` buffer (their output
was ``u_max tanh``); :func:`restore` fills the missing ``u_min`` from the problem's bounds
(see :func:`fill_lower_bounds`), which gives bit-identical controls.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from harness.policies.base import PolicyError, check_inputs, to_bounds
from harness.policies.checkpoint import (
    Checkpoint,
    CheckpointError,
    check_problem,
    config_field,
    load_checkpoint,
)
from torch import Tensor, nn

from harness.problems import Problem, ProblemError, parse_overrides, problem_from_stored

ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh, "gelu": nn.GELU}


@dataclass(frozen=True)
class Arch:
    """Network shape: GRU width, hidden layers of the head, their activation."""

    hidden: int = 128
    head: tuple[int, ...] = (128, 128, 128, 128)
    activation: str = "relu"

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "head": list(self.head)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Arch:
        return cls(int(d["hidden"]), tuple(int(w) for w in d["head"]), str(d["activation"]))


#: named architectures; ``paper`` is the paper's (4 x 128 ReLU head), ``small`` trains fast
PRESETS = {
    "paper": Arch(),
    "small": Arch(hidden=64, head=(64, 64)),
}


def parse_arch(text: str) -> Arch:
    """``paper``, ``small`` or ``gru=64,head=64x2,act=relu`` (``head=128/64`` lists widths)."""
    if text in PRESETS:
        return PRESETS[text]
    fields = dict(PRESETS["small"].as_dict())
    try:
        for key, value in parse_overrides(text).items():  # a key given twice is an error
            if key == "gru":
                fields["hidden"] = int(value)
            elif key == "head":
                width, x, depth = value.partition("x")
                fields["head"] = [int(width)] * int(depth) if x else [int(w) for w in value.split("/")]
            elif key == "act":
                fields["activation"] = value
            else:
                raise ValueError(f"unknown key {key!r}")
    except ValueError as err:
        raise PolicyError(
            f"bad architecture {text!r} ({err}); use {', '.join(PRESETS)} or gru=64,head=64x2,act=relu"
        ) from None
    arch = Arch.from_dict(fields)
    if arch.activation not in ACTIVATIONS or arch.hidden < 1 or any(w < 1 for w in arch.head):
        raise PolicyError(
            f"bad architecture {text!r}: activation one of {', '.join(ACTIVATIONS)}, widths >= 1"
        )
    return arch


def default_box(problem: Problem) -> dict[str, list[float]]:
    """The normalisation box: the problem's x0 sampling box and reference range."""
    return {
        "x_low": list(map(float, problem.x0_low)),
        "x_high": list(map(float, problem.x0_high)),
        "r_low": [float(problem.ref_low)] * problem.n_r,
        "r_high": [float(problem.ref_high)] * problem.n_r,
    }


def mlp_head(n_in: int, widths: tuple[int, ...], activation: str, n_out: int) -> nn.Sequential:
    """Hidden layers with ``activation``, then a linear output (tanh scaling is the caller's)."""
    layers: list[nn.Module] = []
    for w in widths:
        layers += [nn.Linear(n_in, w), ACTIVATIONS[activation]()]
        n_in = w
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class Normaliser(nn.Module):
    """Maps a box to [-1, 1]; stored as buffers so exports carry it."""

    def __init__(self, low: list[float], high: list[float]) -> None:
        super().__init__()
        low_t, high_t = torch.tensor(low), torch.tensor(high)
        half = (high_t - low_t) / 2
        self.register_buffer("mid", (high_t + low_t) / 2)
        self.register_buffer("inv_half", 1.0 / torch.where(half > 0, half, torch.ones_like(half)))

    def forward(self, v: Tensor) -> Tensor:
        return (v - self.mid) * self.inv_half


def bounded(y: Tensor, u_min: Tensor, u_max: Tensor) -> Tensor:
    """``mid + half tanh(y)``: a pre-activation mapped into ``[u_min, u_max]`` (asymmetric allowed).

    For ``u_min = -u_max`` this is bit for bit the older ``u_max tanh(y)`` in float32: ``mid`` is
    exactly 0 and ``half`` exactly ``u_max``, and ``0 + v = v``.
    """
    return (u_max + u_min) / 2 + (u_max - u_min) / 2 * torch.tanh(y)


def bound_buffers(module: nn.Module, u_min: np.ndarray | None, u_max: np.ndarray) -> None:
    """Register the control box as float32 buffers ``u_min``, ``u_max`` (``u_min`` default ``-u_max``)."""
    u_max = np.asarray(u_max, dtype=np.float32)
    u_min = -u_max if u_min is None else np.asarray(u_min, dtype=np.float32)
    if u_min.shape != u_max.shape or not (np.all(np.isfinite(u_min + u_max)) and np.all(u_min < u_max)):
        raise PolicyError(
            f"a learned policy needs finite bounds u_min < u_max, got {u_min.tolist()} and {u_max.tolist()}"
        )
    module.register_buffer("u_min", torch.tensor(u_min))
    module.register_buffer("u_max", torch.tensor(u_max))


class RMPCNet(nn.Module):
    """``(x0 (B, n_x), ref (B, C, n_r)) -> (B, C, n_u)``; column c-1 answers the c-step problem."""

    def __init__(
        self,
        n_x: int,
        n_r: int,
        u_max: np.ndarray,
        arch: Arch,
        box: dict[str, list[float]],
        u_min: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        self.arch, self.box = arch, box
        self.x_norm = Normaliser(box["x_low"], box["x_high"])
        self.r_norm = Normaliser(box["r_low"], box["r_high"])
        self.gru = nn.GRU(n_x + n_r, arch.hidden, batch_first=True)
        self.head = mlp_head(arch.hidden, arch.head, arch.activation, len(u_max))
        bound_buffers(self, u_min, u_max)

    def hidden_states(self, x0: Tensor, ref: Tensor) -> Tensor:
        """``h_1..h_C``, shape ``(B, C, hidden)``."""
        xn = self.x_norm(x0).unsqueeze(1).expand(-1, ref.shape[1], -1)
        out, _ = self.gru(torch.cat([xn, self.r_norm(ref)], dim=-1))
        return out

    def output(self, h: Tensor) -> Tensor:
        return bounded(self.head(h), self.u_min, self.u_max)

    def forward(self, x0: Tensor, ref: Tensor) -> Tensor:
        return self.output(self.hidden_states(x0, ref))

    def last(self, x0: Tensor, ref: Tensor) -> Tensor:
        """Only the final column ``pi^C`` (what training needs), ``(B, n_u)``."""
        return self.output(self.hidden_states(x0, ref)[:, -1])


def build_net(problem: Problem, arch: Arch, box: dict[str, list[float]] | None = None) -> RMPCNet:
    return RMPCNet(problem.n_x, problem.n_r, problem.u_max, arch, box or default_box(problem), problem.u_min)


class TorchPolicy:
    """numpy in, numpy out around a torch module; shared by the RMPC and MLP backends."""

    name: str
    problem: Problem
    max_cycles: int
    net: nn.Module
    #: the output is ``mid + half tanh(y)`` inside the network (the bounds check reports how hard
    #: it saturates, since the bounds themselves hold by construction)
    squashed = True

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        with torch.no_grad():
            u = self.net(torch.tensor(x0, dtype=torch.float32), torch.tensor(ref, dtype=torch.float32))
        return to_bounds(self, u.double().numpy())


class RMPCPolicy(TorchPolicy):
    """The ``rmpc:PATH`` backend; ``max_cycles`` is the N_max it was trained for."""

    def __init__(self, net: RMPCNet, problem: Problem, max_cycles: int, name: str = "rmpc") -> None:
        self.net = net.eval()
        self.problem = problem
        self.max_cycles = int(max_cycles)
        self.name = name


def problem_of(config: dict[str, Any], problem: Problem | None, path: Path) -> Problem:
    """The checkpoint's problem, or ``problem`` after checking it is the same one."""
    check_problem(config, problem, path)
    try:
        return problem or problem_from_stored(config["problem"])  # a checkpoint never picks code
    except ProblemError as err:
        raise CheckpointError(f"{path}: {err}") from None
    except (KeyError, TypeError, AttributeError, ValueError) as err:  # a spec of the wrong shape
        raise CheckpointError(f"{path}: config field 'problem' is not a problem spec ({err!r})") from None


def arch_of(config: dict[str, Any], path: Path) -> Arch:
    """The stored architecture, checked like :func:`parse_arch` checks a typed one."""
    d = config_field(config, "arch", dict, path)
    try:
        arch = Arch.from_dict(d)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: config field 'arch' is not an architecture ({err!r})") from None
    if arch.activation not in ACTIVATIONS or arch.hidden < 1 or any(w < 1 for w in arch.head):
        raise CheckpointError(
            f"{path}: config field 'arch' is not an architecture (activation one of "
            f"{', '.join(ACTIVATIONS)}, widths >= 1)"
        )
    return arch


def box_of(config: dict[str, Any], problem: Problem, path: Path) -> dict[str, list[float]]:
    """The stored normalisation box: four lists of finite numbers of the problem's sizes."""
    box = config_field(config, "box", dict, path)
    sizes = {"x_low": problem.n_x, "x_high": problem.n_x, "r_low": problem.n_r, "r_high": problem.n_r}
    for key, n in sizes.items():
        v = box.get(key)
        if not (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(e, int | float) and not isinstance(e, bool) and np.isfinite(e) for e in v)
        ):
            raise CheckpointError(f"{path}: config field 'box' needs {key!r}: {n} finite numbers")
    return {key: [float(e) for e in box[key]] for key in sizes}


def horizon_of(config: dict[str, Any], key: str, path: Path) -> int:
    value = config_field(config, key, int, path)
    if value < 1:
        raise CheckpointError(f"{path}: config field {key!r} must be >= 1, got {value}")
    return value


def fill_lower_bounds(net: nn.Module, weights: dict[str, Tensor], path: Path) -> dict[str, Tensor]:
    """``weights`` with every ``u_min`` buffer an older checkpoint lacks taken from ``net``.

    ``net`` was built from the problem, so the fill is the problem's lower bound. Such a
    checkpoint was trained as ``u_max tanh``, i.e. for ``[-u_max, u_max]``: the fill is accepted
    only when the problem's ``u_min`` is exactly ``-u_max`` (then the controls are bit-identical),
    and refused otherwise, since the weights were never trained for that box.
    """
    own, filled = net.state_dict(), dict(weights)
    for key, lower in own.items():
        if key.rpartition(".")[2] != "u_min" or key in weights:
            continue
        upper = weights.get(key[: -len("u_min")] + "u_max")
        if upper is None or upper.shape != lower.shape:
            continue  # the strict load names what is missing or mismatched
        if not torch.equal(lower, -upper.to(lower.dtype)):
            raise CheckpointError(
                f"{path} predates asymmetric control bounds: it was trained for [-u_max, u_max] with "
                f"u_max = {upper.tolist()}, but the problem's u_min is {lower.tolist()}; retrain it"
            )
        filled[key] = lower.clone()
    return filled


def restore(build: Callable[[], nn.Module], ckpt: Checkpoint, path: Path) -> nn.Module:
    """Build the network a checkpoint's config describes and load its weights (shapes must match;
    an older checkpoint's missing ``u_min`` comes from the problem, see :func:`fill_lower_bounds`)."""
    try:
        net = build()
        net.load_state_dict(fill_lower_bounds(net, ckpt.weights, path), strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(
            f"{path}: weights do not match the stored architecture: {err}".splitlines()[0]
        ) from None
    return net


def load_rmpc(path: str | Path, problem: Problem | None = None) -> RMPCPolicy:
    """``rmpc:PATH``: a checkpoint written by ``harness train``.

    Never runs code from the file: the checkpoint is read with ``weights_only`` (see
    :mod:`harness.policies.checkpoint`) and every config field is checked before use.
    """
    path = Path(path)
    ckpt = load_checkpoint(path, "rmpc")
    pb = problem_of(ckpt.config, problem, path)
    arch, box = arch_of(ckpt.config, path), box_of(ckpt.config, pb, path)
    horizon = horizon_of(ckpt.config, "horizon", path)
    net = restore(lambda: build_net(pb, arch, box), ckpt, path)
    return RMPCPolicy(net, pb, horizon, f"rmpc:{path}")
