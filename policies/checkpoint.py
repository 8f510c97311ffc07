"""Checkpoints that never unpickle code: tensors plus a JSON config, sealed by a digest.

A checkpoint is one ``torch.save`` file read back with ``torch.load(weights_only=True)``
(only tensors, dicts, lists and strings). It holds the network weights, a JSON config
(problem, architecture, training settings, iteration, versions), and for ``--resume`` the
optimizer state and the RNG states. A SHA-256 digest over the config and the weights is
checked on load, so a truncated or edited file is refused instead of giving wrong controls.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from harness.io import versions as versions  # re-exported: the versions a checkpoint records
from harness.io import write_atomic
from policies.base import PolicyError

FORMAT = "rmpc-harness-checkpoint/1"


class CheckpointError(PolicyError):
    """A checkpoint that is missing, truncated, tampered with, or for another problem/architecture."""


@dataclass
class Checkpoint:
    config: dict[str, Any]
    weights: dict[str, torch.Tensor]
    #: optimizer state and RNG states for ``--resume`` (empty for a deployable policy)
    resume: dict[str, Any] = field(default_factory=dict)


def _digest(config_text: str, weights: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256(config_text.encode())
    for name in sorted(weights):
        t = weights[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: Path, ckpt: Checkpoint) -> Path:
    """Write atomically (a crash mid-write never leaves a half file under ``path``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config_text = json.dumps({**ckpt.config, "format": FORMAT}, sort_keys=True)
    weights = {k: v.detach().cpu().clone() for k, v in ckpt.weights.items()}
    payload = {
        "config": config_text,
        "digest": _digest(config_text, weights),
        "weights": weights,
        "resume": ckpt.resume,
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomic(path, buffer.getvalue())
    return path


def load_checkpoint(path: Path, kind: str | None = None) -> Checkpoint:
    """Read and verify a checkpoint; ``kind`` (``rmpc``/``mlp``) must match when given."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
        config_text, digest, weights = payload["config"], payload["digest"], payload["weights"]
        config = json.loads(config_text)
    except Exception as err:  # truncated zip, foreign pickle, missing keys: all mean "not ours"
        raise CheckpointError(
            f"{path} is not a readable harness checkpoint (truncated or foreign file): {err}".splitlines()[0]
        ) from None
    if config.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {config.get('format')!r}, expected {FORMAT!r}")
    if _digest(config_text, weights) != digest:
        raise CheckpointError(f"{path} failed its integrity check (the file was modified after saving)")
    if kind is not None and config.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {config.get('kind')!r} policy, not {kind!r}")
    return Checkpoint(config, weights, payload.get("resume") or {})


def check_problem(config: dict[str, Any], problem: Any, path: Path) -> None:
    """Refuse a checkpoint trained on another problem (name or any parameter)."""
    if problem is not None and config["problem"] != problem.spec:
        raise CheckpointError(
            f"{path} was trained for problem {json.dumps(config['problem'])}, not {json.dumps(problem.spec)}"
        )
