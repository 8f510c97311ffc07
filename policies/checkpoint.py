"""Checkpoints that never unpickle code: tensors plus a JSON config, sealed by digests.

A checkpoint is one ``torch.save`` file read back with ``torch.load(weights_only=True)``
(only tensors, dicts, lists, tuples, strings and numbers). It holds the network weights, a
JSON config (problem, architecture, training settings, iteration, versions), and for
``--resume`` the optimizer state and the RNG states. Everything that is loaded is sealed:

* ``digest``: SHA-256 over the config text and the weights (sorted by name; name, dtype,
  shape and bytes of each tensor). Checked on every load, so a truncated or edited file is
  refused instead of giving wrong controls.
* ``resume_digest`` (only when there is resume state): SHA-256 over the resume dict in a
  canonical form (:func:`resume_digest`): dict keys sorted, tensors by dtype, shape and
  bytes, other values as canonical JSON. Checked on every load when present. A checkpoint
  written before this digest existed still loads as a deployable policy, but its resume
  state is unsealed and ``train --resume`` refuses it (:attr:`Checkpoint.resume_sealed`).

The config must be a JSON object; the loaders of each kind then check the fields they
read (:func:`config_field`), so a malformed but sealed file is a :class:`CheckpointError`.

Older files stay usable, explicitly: weights without the ``u_min`` buffer (written before
asymmetric control bounds) get it from the problem when that is exactly ``-u_max``
(:func:`harness.policies.rmpc.fill_lower_bounds`, after the digest check), and training settings
without ``constraint_penalty`` resume with 0, the objective they were trained on
(:meth:`harness.policies.training.TrainSettings.from_dict`).
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from harness.policies.base import PolicyError

from harness.io import loads, write_atomic
from harness.machine import versions as versions  # re-exported: the versions a checkpoint records

FORMAT = "rmpc-harness-checkpoint/1"


class CheckpointError(PolicyError):
    """A checkpoint that is missing, truncated, tampered with, or for another problem/architecture."""


@dataclass
class Checkpoint:
    config: dict[str, Any]
    weights: dict[str, torch.Tensor]
    #: optimizer state and RNG states for ``--resume`` (empty for a deployable policy)
    resume: dict[str, Any] = field(default_factory=dict)
    #: whether ``resume`` was covered by a ``resume_digest`` (older files have none)
    resume_sealed: bool = True


def _digest(config_text: str, weights: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256(config_text.encode())
    for name in sorted(weights):
        t = weights[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _tensor_bytes(t: torch.Tensor) -> bytes:
    """The raw bytes of any dtype (bfloat16 and bool have no direct numpy view)."""
    flat = t.detach().cpu().contiguous().reshape(-1)
    return flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b""


def _feed(h: Any, tag: bytes, payload: bytes) -> None:
    h.update(tag + struct.pack("<Q", len(payload)) + payload)


def _canonical(h: Any, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        _feed(h, b"T", f"{value.dtype}:{tuple(value.shape)}".encode())
        _feed(h, b"B", _tensor_bytes(value))
    elif isinstance(value, dict):
        keys = {json.dumps(k): k for k in value}  # int and str keys stay distinct: 0 vs "0"
        if len(keys) != len(value):
            raise TypeError("dict keys that are not JSON scalars")
        _feed(h, b"{", str(len(value)).encode())
        for text in sorted(keys):
            _feed(h, b"K", text.encode())
            _canonical(h, value[keys[text]])
    elif isinstance(value, list | tuple):
        _feed(h, b"[", str(len(value)).encode())
        for item in value:
            _canonical(h, item)
    elif value is None or isinstance(value, str | int | float | bool):
        _feed(h, b"J", json.dumps(value).encode())
    else:
        raise TypeError(f"a {type(value).__name__} value")


def resume_digest(resume: dict[str, Any]) -> str:
    """SHA-256 of the resume state in a canonical, deterministic form (see the module doc)."""
    h = hashlib.sha256(b"rmpc-harness-resume/1")
    _canonical(h, resume)
    return h.hexdigest()


def save_checkpoint(path: Path, ckpt: Checkpoint) -> Path:
    """Write atomically (a crash mid-write never leaves a half file under ``path``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config_text = json.dumps({**ckpt.config, "format": FORMAT}, sort_keys=True)
    weights = {k: v.detach().cpu().clone() for k, v in ckpt.weights.items()}
    payload: dict[str, Any] = {
        "config": config_text,
        "digest": _digest(config_text, weights),
        "weights": weights,
        "resume": ckpt.resume,
    }
    if ckpt.resume:
        payload["resume_digest"] = resume_digest(ckpt.resume)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomic(path, buffer.getvalue())
    return path


def _unreadable(path: Path, why: str) -> CheckpointError:
    return CheckpointError(f"{path} is not a readable harness checkpoint ({why})".splitlines()[0])


def load_checkpoint(path: Path, kind: str | None = None) -> Checkpoint:
    """Read and verify a checkpoint; ``kind`` (``rmpc``/``mlp``) must match when given."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist or is not a file")
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # truncated zip, foreign pickle: all mean "not ours"
        why = str(err).split(". ")[0].strip() or type(err).__name__  # never torch's advice to unpickle
        raise _unreadable(path, f"truncated or foreign file: {why}") from None
    if not isinstance(payload, dict) or not {"config", "digest", "weights"} <= payload.keys():
        raise _unreadable(path, "no config, digest and weights")
    config_text, digest, weights = payload["config"], payload["digest"], payload["weights"]
    if not isinstance(config_text, str) or not isinstance(digest, str):
        raise _unreadable(path, "its config and digest are not text")
    if not isinstance(weights, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in weights.items()
    ):
        raise _unreadable(path, "its weights are not named tensors")
    try:
        config = loads(config_text)
    except ValueError as err:
        raise _unreadable(path, f"its config is not JSON: {getattr(err, 'msg', err)}") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: its config is a JSON {type(config).__name__}, not an object")
    if config.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {config.get('format')!r}, expected {FORMAT!r}")
    try:
        intact = _digest(config_text, weights) == digest
    except (TypeError, RuntimeError) as err:  # a dtype numpy cannot view was never written by us
        raise _unreadable(path, f"weights of an unsupported type: {err}") from None
    if not intact:
        raise CheckpointError(f"{path} failed its integrity check (the file was modified after saving)")
    resume = payload.get("resume") or {}
    if not isinstance(resume, dict):
        raise _unreadable(path, "its resume state is not a dict")
    sealed = True
    if resume:
        if "resume_digest" not in payload:
            sealed = False  # written before resume states were sealed: usable only as a policy
        else:
            try:
                intact = resume_digest(resume) == payload["resume_digest"]
            except (TypeError, RuntimeError) as err:
                raise _unreadable(path, f"its resume state holds {err}") from None
            if not intact:
                raise CheckpointError(
                    f"{path} failed its integrity check (the optimizer/RNG state was modified after saving)"
                )
    if kind is not None and config.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {config.get('kind')!r} policy, not {kind!r}")
    return Checkpoint(config, weights, resume, sealed)


_TYPE_NAMES = {dict: "an object", list: "a list", str: "a string", int: "an integer"}


def config_field(config: dict[str, Any], key: str, kind: type | tuple[type, ...], path: Path) -> Any:
    """``config[key]`` if present and of type ``kind`` (bool is not an int), else a CheckpointError."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    value = config.get(key)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        expected = " or ".join(_TYPE_NAMES.get(k, k.__name__) for k in kinds)
        got = "missing" if key not in config else f"a {type(value).__name__}"
        raise CheckpointError(f"{path}: config field {key!r} must be {expected} ({got})")
    return value


def check_problem(config: dict[str, Any], problem: Any, path: Path) -> None:
    """Refuse a checkpoint trained on another problem (name or any parameter)."""
    spec = config_field(config, "problem", dict, path)
    if problem is not None and spec != problem.spec:
        raise CheckpointError(
            f"{path} was trained for problem {json.dumps(spec)}, not {json.dumps(problem.spec)}"
        )
