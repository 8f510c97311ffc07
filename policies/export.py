"""Deployable forms of an RMPC policy: ONNX, a CasADi Function, C source, TorchScript.

Every form computes all columns ``c = 1..cycles`` like :meth:`RMPCNet.forward` and is
checked against it by the tests (1e-5). Next to each file a ``FILE.json`` records the
problem, the cycles and the shapes, so the ``onnx:`` and ``casadi:`` backends know what
they control. The CasADi form rebuilds the GRU from the weights (float64, input part of
the gates computed once since ``x0`` is the same every cycle); the C form is CasADi's code
generation of it: one ``.c`` and one ``.h``, no Python, no CasADi needed at run time.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi
import numpy as np

from harness.problems import Problem, ProblemError, get_problem
from policies.base import PolicyError

if TYPE_CHECKING:
    from policies.rmpc import RMPCPolicy

FORMATS = ("onnx", "casadi", "c", "torchscript")
META_FORMAT = "rmpc-harness-export/1"


def meta_path(path: Path) -> Path:
    return Path(path).with_name(Path(path).name + ".json")


def write_meta(path: Path, policy: RMPCPolicy, fmt: str, cycles: int) -> Path:
    pb = policy.problem
    meta = {
        "format": META_FORMAT,
        "export": fmt,
        "source": policy.name,
        "problem": pb.spec,
        "cycles": cycles,
        "n_x": pb.n_x,
        "n_r": pb.n_r,
        "n_u": pb.n_u,
        "inputs": {"x0": [pb.n_x], "ref": [cycles, pb.n_r]},
        "output": {"u": [cycles, pb.n_u], "column c-1": "first control of the c-step problem"},
    }
    out = meta_path(path)
    out.write_text(json.dumps(meta, indent=2) + "\n")
    return out


def read_meta(path: Path, problem: Problem | None) -> tuple[dict[str, Any], Problem]:
    """The sidecar of an exported policy, and its problem (``problem`` must be the same one)."""
    side = meta_path(path)
    if not Path(path).is_file():
        raise PolicyError(f"exported policy {path} does not exist")
    try:
        meta = json.loads(side.read_text())
    except OSError:
        raise PolicyError(f"{side} (written by harness export next to the model) is missing") from None
    except json.JSONDecodeError as err:
        raise PolicyError(f"{side} is not valid JSON: {err.msg}") from None
    if meta.get("format") != META_FORMAT:
        raise PolicyError(f"{side} is not a harness export description")
    if problem is not None and problem.spec != meta["problem"]:
        raise PolicyError(f"{path} controls {json.dumps(meta['problem'])}, not {json.dumps(problem.spec)}")
    try:
        return meta, problem or get_problem(meta["problem"])
    except ProblemError as err:
        raise PolicyError(f"{side}: {err}") from None


def pad_cycles(ref: np.ndarray, cycles: int) -> np.ndarray:
    """Extend ``ref (B, C, n_r)`` to ``cycles`` by repeating its last value.

    The recurrence is causal, so columns ``< C`` do not depend on the padding.
    """
    if ref.shape[1] == cycles:
        return ref
    return np.concatenate([ref, np.repeat(ref[:, -1:], cycles - ref.shape[1], axis=1)], axis=1)


# -- CasADi ------------------------------------------------------------------------------


def _activation(name: str, v: casadi.MX) -> casadi.MX:
    if name == "relu":
        return casadi.fmax(v, 0)
    if name == "tanh":
        return casadi.tanh(v)
    if name == "elu":
        return casadi.if_else(v > 0, v, casadi.exp(v) - 1)
    if name == "gelu":
        return 0.5 * v * (1 + casadi.erf(v / np.sqrt(2)))
    raise PolicyError(f"activation {name!r} has no CasADi form")


def _sigmoid(v: casadi.MX) -> casadi.MX:
    return 1 / (1 + casadi.exp(-v))


def to_casadi_function(policy: RMPCPolicy, cycles: int, name: str = "rmpc_policy") -> casadi.Function:
    """``f(x0 (n_x,1), ref (cycles*n_r,1)) -> u (cycles*n_u,1)``: the controls for c = 1..cycles."""
    net, pb = policy.net, policy.problem
    if not 1 <= cycles <= policy.max_cycles:
        raise PolicyError(f"cycles must be in 1..{policy.max_cycles}, got {cycles}")
    w = {k: casadi.DM(v.detach().double().numpy()) for k, v in net.state_dict().items()}
    hidden = net.arch.hidden
    x0 = casadi.MX.sym("x0", pb.n_x)
    ref = casadi.MX.sym("ref", cycles * pb.n_r)
    xn = (x0 - w["x_norm.mid"]) * w["x_norm.inv_half"]
    w_ih, w_hh = w["gru.weight_ih_l0"], w["gru.weight_hh_l0"]
    gates_x = casadi.mtimes(w_ih[:, : pb.n_x], xn) + w["gru.bias_ih_l0"]  # the same every cycle
    w_ir = w_ih[:, pb.n_x :]
    linears = sorted({int(k.split(".")[1]) for k in w if k.startswith("head.") and k.endswith("weight")})
    h = casadi.MX.zeros(hidden)
    outputs = []
    for c in range(cycles):
        rn = (ref[c * pb.n_r : (c + 1) * pb.n_r] - w["r_norm.mid"]) * w["r_norm.inv_half"]
        gi = gates_x + casadi.mtimes(w_ir, rn)
        gh = casadi.mtimes(w_hh, h) + w["gru.bias_hh_l0"]
        r = _sigmoid(gi[:hidden] + gh[:hidden])
        z = _sigmoid(gi[hidden : 2 * hidden] + gh[hidden : 2 * hidden])
        n = casadi.tanh(gi[2 * hidden :] + r * gh[2 * hidden :])
        h = (1 - z) * n + z * h
        y = h
        for i, idx in enumerate(linears):
            y = casadi.mtimes(w[f"head.{idx}.weight"], y) + w[f"head.{idx}.bias"]
            if i < len(linears) - 1:
                y = _activation(net.arch.activation, y)
        outputs.append(w["u_max"] * casadi.tanh(y))
    return casadi.Function(name, [x0, ref], [casadi.vertcat(*outputs)], ["x0", "ref"], ["u"])


def _c_identifier(path: Path) -> str:
    name = path.stem
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise PolicyError(f"C output {path.name!r} must be a C identifier plus .c (e.g. rmpc_policy.c)")
    return name


def _export_c(policy: RMPCPolicy, out: Path, cycles: int) -> list[Path]:
    name = _c_identifier(out)
    gen = casadi.CodeGenerator(f"{name}.c", {"with_header": True})
    gen.add(to_casadi_function(policy, cycles, name))
    gen.generate(str(out.parent) + "/")
    return [out, out.with_suffix(".h")]


# -- torch-based ---------------------------------------------------------------------------


def _example_inputs(policy: RMPCPolicy, cycles: int) -> tuple[Any, Any]:
    import torch

    pb = policy.problem
    return torch.zeros(1, pb.n_x), torch.zeros(1, cycles, pb.n_r)


def _export_onnx(policy: RMPCPolicy, out: Path, cycles: int) -> list[Path]:
    import torch

    with warnings.catch_warnings():
        # The exporter warns that a GRU without an explicit h0 input may misbehave at other batch
        # sizes; h_0 = 0 is built from the input's shape, and the tests run batch 1 and 32.
        warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size other than 1")
        torch.onnx.export(
            policy.net,
            _example_inputs(policy, cycles),
            str(out),
            input_names=["x0", "ref"],
            output_names=["u"],
            dynamic_axes={
                "x0": {0: "batch"},
                "ref": {0: "batch", 1: "cycles"},
                "u": {0: "batch", 1: "cycles"},
            },
            dynamo=False,
            opset_version=17,
        )
    return [out]


def _export_torchscript(policy: RMPCPolicy, out: Path, cycles: int) -> list[Path]:
    import torch

    torch.jit.script(policy.net).save(str(out))
    return [out]


EXPORTERS = {"onnx": _export_onnx, "c": _export_c, "torchscript": _export_torchscript}


def export_policy(policy_spec: str, fmt: str, out: Path, cycles: int | None = None) -> list[Path]:
    """Export ``rmpc:PATH`` as ``fmt``; returns the files written (model, header, ``.json``)."""
    from policies import load_policy
    from policies.rmpc import RMPCPolicy

    if fmt not in FORMATS:
        raise PolicyError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    policy = load_policy(policy_spec)
    if not isinstance(policy, RMPCPolicy):
        raise PolicyError(f"export takes an rmpc:PATH policy, got {policy_spec!r}")
    cycles = policy.max_cycles if cycles is None else int(cycles)
    if not 1 <= cycles <= policy.max_cycles:
        raise PolicyError(f"--cycles must be in 1..{policy.max_cycles} (the policy's N_max), got {cycles}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "casadi":
        to_casadi_function(policy, cycles).save(str(out))
        files = [out]
    else:
        files = EXPORTERS[fmt](policy, out, cycles)
    return [*files, write_meta(out, policy, fmt, cycles)]
