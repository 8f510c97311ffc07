"""Deployable forms of an RMPC policy: ONNX, a CasADi Function, C source, TorchScript.

Every form computes all columns ``c = 1..cycles`` like :meth:`RMPCNet.forward` and is
checked against it by the tests (1e-5). Next to each file a ``FILE.json`` records the
problem, the cycles and the shapes, so the ``onnx:`` and ``casadi:`` backends know what
they control. The CasADi form rebuilds the GRU from the weights (float64, input part of
the gates computed once since ``x0`` is the same every cycle); the C form is CasADi's code
generation of it: one ``.c`` and one ``.h``, no Python, no CasADi needed at run time.

Every file is written with :func:`harness.io.write_atomic` (a temporary file renamed over
the target), and the output path is checked before the policy is even loaded: a folder,
a path ending in a separator or a place that cannot be written is a :class:`PolicyError`.
For ``c`` the model is ``OUT`` if it ends in ``.c``, else ``OUT.c``; its stem (a C
identifier) names the function and the ``.h``. :func:`export_policy` returns exactly the
files written.
"""

from __future__ import annotations

import io
import json
import os
import re
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi
import numpy as np
from harness.policies.base import PolicyError

from harness.io import InputError, read_json, writable_file, write_atomic, write_text_atomic
from harness.problems import Problem, ProblemError, problem_from_stored

if TYPE_CHECKING:
    from harness.policies.rmpc import RMPCPolicy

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
    write_text_atomic(out, json.dumps(meta, indent=2) + "\n")
    return out


def read_meta(path: Path, problem: Problem | None) -> tuple[dict[str, Any], Problem]:
    """The sidecar of an exported policy, and its problem (``problem`` must be the same one).

    Every way the sidecar can be unusable (missing, not UTF-8 JSON, not an object, a field
    missing or of the wrong type, sizes that are not the problem's) is a :class:`PolicyError`.
    """
    side = meta_path(path)
    if not Path(path).is_file():
        raise PolicyError(f"exported policy {path} does not exist or is not a file")
    if not side.exists():
        raise PolicyError(f"{side} (written by harness export next to the model) is missing")
    try:
        meta = read_json(side)
    except InputError as err:
        raise PolicyError(str(err)) from None
    if not isinstance(meta, dict) or meta.get("format") != META_FORMAT:
        raise PolicyError(f"{side} is not a harness export description")
    cycles = meta.get("cycles")
    if not isinstance(cycles, int) or isinstance(cycles, bool) or cycles < 1:
        raise PolicyError(f"{side}: 'cycles' must be an integer >= 1")
    spec = meta.get("problem")
    if problem is not None and problem.spec != spec:
        raise PolicyError(f"{path} controls {json.dumps(spec)}, not {json.dumps(problem.spec)}")
    try:
        pb = problem or problem_from_stored(spec, source=str(side))  # a sidecar never picks code
    except ProblemError as err:
        raise PolicyError(str(err)) from None
    sizes = {"n_x": pb.n_x, "n_r": pb.n_r, "n_u": pb.n_u}
    wrong = [k for k, n in sizes.items() if k in meta and meta[k] != n]
    if wrong:
        raise PolicyError(f"{side}: {', '.join(wrong)} do not match problem {pb.name!r} ({sizes})")
    return meta, pb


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
    mid, half = (w["u_max"] + w["u_min"]) / 2, (w["u_max"] - w["u_min"]) / 2  # as rmpc.bounded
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
        outputs.append(mid + half * casadi.tanh(y))
    return casadi.Function(name, [x0, ref], [casadi.vertcat(*outputs)], ["x0", "ref"], ["u"])


def _c_identifier(path: Path) -> str:
    name = path.name[: -len(".c")]
    if not path.name.endswith(".c") or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise PolicyError(f"C output {path.name!r} must be a C identifier plus .c (e.g. rmpc_policy.c)")
    return name


def _export_c(policy: RMPCPolicy, out: Path, cycles: int) -> list[Path]:
    name = _c_identifier(out)
    gen = casadi.CodeGenerator(f"{name}.c", {"with_header": True})
    gen.add(to_casadi_function(policy, cycles, name))
    files = [out, out.with_name(f"{name}.h")]
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".export-") as tmp:
        gen.generate(tmp + os.sep)  # CasADi writes NAME.c and NAME.h; they are then moved in atomically
        for f in files:
            write_atomic(f, (Path(tmp) / f.name).read_bytes())
    return files


def _export_casadi(policy: RMPCPolicy, out: Path, cycles: int) -> list[Path]:
    stream = casadi.StringSerializer()  # the bytes Function.save writes, without writing through out
    stream.pack(to_casadi_function(policy, cycles))
    write_text_atomic(out, stream.encode())
    return [out]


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
        buffer = io.BytesIO()
        torch.onnx.export(
            policy.net,
            _example_inputs(policy, cycles),
            buffer,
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
    write_atomic(out, buffer.getvalue())
    return [out]


def _export_torchscript(policy: RMPCPolicy, out: Path, cycles: int) -> list[Path]:
    import torch

    buffer = io.BytesIO()
    torch.jit.save(torch.jit.script(policy.net), buffer)
    write_atomic(out, buffer.getvalue())
    return [out]


EXPORTERS = {
    "onnx": _export_onnx,
    "casadi": _export_casadi,
    "c": _export_c,
    "torchscript": _export_torchscript,
}


def output_files(fmt: str, out: str | Path) -> list[Path]:
    """The files an export to ``out`` writes (model, header for ``c``, ``.json``), checked first.

    ``out`` must name a file: not an existing folder, not a path ending in a separator, in a
    folder that exists or can be created and is writable, with no target that is a folder.
    """
    text = os.fspath(out)
    if fmt not in FORMATS:
        raise PolicyError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    if not text or text.endswith(("/", os.sep)) or Path(text).is_dir():
        example = os.path.join(text or ".", f"policy.{fmt}")
        raise PolicyError(f"--out {text!r} names a folder; give a file name, e.g. {example}")
    model = Path(text)
    if fmt == "c" and model.suffix != ".c":
        model = model.with_name(model.name + ".c")
    files = [model]
    if fmt == "c":
        files.append(model.with_name(f"{_c_identifier(model)}.h"))
    files.append(meta_path(model))
    earlier = lambda _: _is_export(meta_path(model))  # noqa: E731 - an earlier export may be replaced
    for f in files:
        writable_file(f, "cannot write", ours=earlier)
    return files


def _is_export(side: Path) -> bool:
    """``side`` is the description ``harness export`` writes (so its model is one of ours)."""
    try:
        meta = read_json(side)
    except InputError:
        return False
    return isinstance(meta, dict) and meta.get("format") == META_FORMAT


def export_policy(
    policy_spec: str, fmt: str, out: str | Path, cycles: int | None = None, problem: str | None = None
) -> list[Path]:
    """Export ``rmpc:PATH`` as ``fmt``; returns exactly the files written (model, header, ``.json``).

    The output is checked (:func:`output_files`) before the policy is loaded; ``problem`` names
    the checkpoint's problem when it is an import path (a stored name never imports code).
    """
    from harness.policies import load_policy
    from harness.policies.rmpc import RMPCPolicy

    files = output_files(fmt, out)
    model = files[0]
    policy = load_policy(policy_spec, problem)
    if not isinstance(policy, RMPCPolicy):
        raise PolicyError(f"export takes an rmpc:PATH policy, got {policy_spec!r}")
    cycles = policy.max_cycles if cycles is None else int(cycles)
    if not 1 <= cycles <= policy.max_cycles:
        raise PolicyError(f"--cycles must be in 1..{policy.max_cycles} (the policy's N_max), got {cycles}")
    try:
        model.parent.mkdir(parents=True, exist_ok=True)
        written = EXPORTERS[fmt](policy, model, cycles)
        written.append(write_meta(model, policy, fmt, cycles))
    except OSError as err:
        raise PolicyError(f"cannot write {model}: {err.strerror or err}") from None
    assert written == files, (written, files)
    return written
