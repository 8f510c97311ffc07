"""The fast batch-1 path for the feed-forward baselines, ``mlp`` and ``stepmlp``, as RMPC has one.

Timed in torch, a small MLP costs 0.3-3.6 ms a control in per-op dispatch against RMPC's 21-30 us
native kernel, which compared the kernels, not the networks. Here each network is a C kernel
generated for its sizes, as :mod:`harness.policies.native` does for the GRU, built with the same
compiler, flags and cache, with the weights in one float32 buffer:

- ``stepmlp``: ``pi^k(x, r_1..r_k) = mid + half tanh(head([x_n, r_n(1..k), 0.., k / N_max]))``
  (the references past k are zero once normalised, as the torch network pads them);
- ``mlp``: network N's first control ``u_0`` from ``[x_n, r_n(1..N)]``; only the first ``n_u``
  outputs of its last layer are computed, since the rest of the sequence is not applied.

Every :class:`NativeMLP` checks itself against the torch policy on random inputs before use, to
the same tolerance as RMPC's kernel, and raises :class:`~harness.policies.native.NativeError`
when it disagrees.
"""

from __future__ import annotations

import ctypes
from typing import Any

import numpy as np
from harness.policies.base import PolicyError, check_inputs
from harness.policies.native import (
    ACTIVATIONS_C,
    AGREEMENT_TOL,
    NativeError,
    build_library,
    output_block,
)


def _linears(module: Any) -> list[Any]:
    return [m for m in module if hasattr(m, "weight")]


def kernel_source(nx: int, nr: int, nu: int, slots: int, step_input: bool, layers: list[tuple[int, int]],
                  activation: str, tag: str) -> str:  # fmt: skip
    """C source of one MLP: ``slots`` reference slots, a ``k / slots`` input when ``step_input``,
    ``layers`` as (in, out) with the last one cut to ``nu`` outputs."""
    if activation not in ACTIVATIONS_C:
        raise NativeError(f"no native kernel for activation {activation!r} (have {', '.join(ACTIVATIONS_C)})")
    n_in = nx + slots * nr + int(step_input)
    if layers[0][0] != n_in:
        raise NativeError(f"the network takes {layers[0][0]} inputs, the kernel would give {n_in}")
    widest = max([n_in] + [n for _, n in layers])
    off, at = {}, 0
    for name, size in [("XMID", nx), ("XINV", nx), ("RMID", nr), ("RINV", nr)]:
        off[name], at = at, at + size
    for i, (a, b) in enumerate(layers):
        off[f"L{i}W"], at = at, at + a * b
        off[f"L{i}B"], at = at, at + b
    for name in ("UMID", "UHALF", "ULO", "UHI"):
        off[name], at = at, at + nu
    off["TOTAL"] = at
    code = []
    for i, (a, b) in enumerate(layers):
        act = "v" if i == len(layers) - 1 else ACTIVATIONS_C[activation]
        src, dst = ("x", "y") if i % 2 == 0 else ("y", "x")
        code.append(
            f"""    for (int k = 0; k < {b}; ++k) {dst}[k] = P[{off[f"L{i}B"]} + k];
    for (int j = 0; j < {a}; ++j) {{
        const float aj = {src}[j], *w = P + {off[f"L{i}W"]} + j * {b};
        for (int k = 0; k < {b}; ++k) {dst}[k] += aj * w[k];
    }}
    for (int k = 0; k < {b}; ++k) {{ float v = {dst}[k]; {dst}[k] = {act}; }}"""
        )
    last = "y" if len(layers) % 2 == 1 else "x"
    step = f"    x[{nx + slots * nr}] = (float)c / {slots}.f;\n" if step_input else ""
    return f"""/* {tag}: a feed-forward policy's first control, generated. */
#include <math.h>
#include <stdint.h>
#include <string.h>
static inline int finite_d(double v) {{
    uint64_t bits;
    memcpy(&bits, &v, sizeof bits);
    return ((bits >> 52) & 0x7ff) != 0x7ff;
}}
static inline float tanh_f(float v) {{ return 1.f - 2.f / (1.f + expf(2.f * v)); }}
int mlp_parameter_count(void) {{ return {off["TOTAL"]}; }}
/* u = pi^c(x0, r_1..r_c) for one state; 1 if an input is not finite (nothing computed) */
int mlp_control(const float *P, const double *x0, const double *ref, int c, double *u) {{
    float x[{widest}], y[{widest}];
    const float *RMID = P + {off["RMID"]}, *RINV = P + {off["RINV"]};
    const float *UMID = P + {off["UMID"]}, *UHALF = P + {off["UHALF"]};
    for (int j = 0; j < {nx}; ++j) if (!finite_d(x0[j])) return 1;
    for (int j = 0; j < c * {nr}; ++j) if (!finite_d(ref[j])) return 1;
    for (int j = 0; j < {nx}; ++j) x[j] = ((float)x0[j] - P[{off["XMID"]} + j]) * P[{off["XINV"]} + j];
    for (int s = 0; s < {slots}; ++s)
        for (int j = 0; j < {nr}; ++j)
            x[{nx} + s * {nr} + j] = s < c ? ((float)ref[s * {nr} + j] - RMID[j]) * RINV[j] : 0.f;
{step}{chr(10).join(code)}
    for (int i = 0; i < {nu}; ++i) {{
        const double v = (double)UMID[i] + (double)UHALF[i] * tanh((double){last}[i]);
        const double lo = P[{off["ULO"]} + i], hi = P[{off["UHI"]} + i];
        u[i] = v < lo ? lo : (v > hi ? hi : v);
    }}
    return 0;
}}
"""


def pack(net: Any, body: Any, nu: int, problem: Any) -> np.ndarray:
    """``net``'s normalisers, ``body``'s layers (matrices as (in, out), the last cut to ``nu``
    outputs) and the output block, in the kernel's order."""
    parts = [net.x_norm.mid, net.x_norm.inv_half, net.r_norm.mid, net.r_norm.inv_half]
    parts = [p.detach().double().numpy().ravel() for p in parts]
    linears = _linears(body)
    for i, m in enumerate(linears):
        w, b = m.weight.detach().double().numpy(), m.bias.detach().double().numpy()
        if i == len(linears) - 1:
            w, b = w[:nu], b[:nu]
        parts += [w.T.ravel(), b]
    parts.append(output_block(problem.u_min, problem.u_max))
    return np.ascontiguousarray(np.concatenate(parts), dtype=np.float32)


class _Kernel:
    """One compiled network and its parameters, called through ctypes."""

    def __init__(self, source: str, params: np.ndarray, compiler: str | None) -> None:
        self.lib = ctypes.CDLL(str(build_library(source, compiler)))
        p = ctypes.c_void_p
        self.lib.mlp_control.argtypes = [p, p, p, ctypes.c_int, p]
        self.lib.mlp_control.restype = self.lib.mlp_parameter_count.restype = ctypes.c_int
        if self.lib.mlp_parameter_count() != params.size:
            raise NativeError("kernel and parameter layout disagree")
        self.params = params


class NativeMLP:
    """An ``mlp`` or ``stepmlp`` policy on native kernels: a :class:`~harness.policies.base.Policy`
    and a batch-1 fast path :meth:`control`, as :class:`~harness.policies.native.NativeRMPC`."""

    def __init__(self, policy: Any, compiler: str | None = None, check_points: int = 16) -> None:
        from harness.policies.mlp import MLPPolicy
        from harness.policies.stepmlp import StepMLPPolicy

        pb = policy.problem
        self.policy, self.problem, self.max_cycles = policy, pb, policy.max_cycles
        self.name = f"native:{policy.name}"
        self.kernels: dict[int, _Kernel] = {}
        if isinstance(policy, StepMLPPolicy):
            net = policy.net
            layers = [(m.in_features, m.out_features) for m in _linears(net.head)]
            layers[-1] = (layers[-1][0], pb.n_u)
            src = kernel_source(
                pb.n_x, pb.n_r, pb.n_u, net.n_max, True, layers, net.arch.activation, "stepmlp"
            )
            shared = _Kernel(src, pack(net, net.head, pb.n_u, pb), compiler)
            self.kernels = {c: shared for c in range(1, net.n_max + 1)}
        elif isinstance(policy, MLPPolicy):
            for n in policy.horizons:
                net = policy.net.nets[str(n)]
                layers = [(m.in_features, m.out_features) for m in _linears(net.body)]
                layers[-1] = (layers[-1][0], pb.n_u)
                src = kernel_source(
                    pb.n_x, pb.n_r, pb.n_u, n, False, layers, policy.net.arch.activation, f"mlp N={n}"
                )
                self.kernels[n] = _Kernel(src, pack(net, net.body, pb.n_u, pb), compiler)
        else:
            raise NativeError(f"no native MLP kernel for {type(policy).__name__}")
        #: the horizons it answers for (mlp: its bank's; other columns are NaN)
        self.horizons = sorted(self.kernels)
        self._x0, self._ref, self._u = np.zeros(pb.n_x), np.zeros(self.max_cycles * pb.n_r), np.zeros(pb.n_u)
        self._agree(check_points)

    def _agree(self, points: int) -> None:
        pb, rng = self.problem, np.random.default_rng(0)
        x0 = rng.uniform(pb.x0_low, pb.x0_high, size=(points, pb.n_x))
        ref = rng.uniform(pb.ref_low, pb.ref_high, size=(points, self.max_cycles, pb.n_r))
        scale = np.maximum(1.0, (pb.u_max - pb.u_min) / 2)
        ours, theirs = self.controls(x0, ref), self.policy.controls(x0, ref)
        cols = [c - 1 for c in self.horizons]
        gap = float(np.max(np.abs(ours[:, cols] - theirs[:, cols]) / scale))
        if not gap <= AGREEMENT_TOL:
            raise NativeError(f"native kernel disagrees with {self.policy.name} by {gap:.2e} (relative)")

    def control(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """``pi^c(x0, r_1..r_c)`` for one state, ``c = len(ref)``."""
        c = len(ref)
        kernel = self.kernels.get(c)
        if kernel is None:
            raise PolicyError(f"{self.name} answers for {self.horizons}, asked for {c} cycles")
        self._x0[:] = x0
        self._ref[: c * self.problem.n_r] = np.ravel(ref)
        p = [a.ctypes.data for a in (kernel.params, self._x0, self._ref)]
        if kernel.lib.mlp_control(p[0], p[1], p[2], c, self._u.ctypes.data):
            raise PolicyError("x0 and ref must be finite (got NaN or inf)")
        return self._u.copy()

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        out = np.full((x0.shape[0], ref.shape[1], self.problem.n_u), np.nan)
        for b in range(x0.shape[0]):
            for c in self.horizons:
                if c <= ref.shape[1]:
                    out[b, c - 1] = self.control(x0[b], ref[b, :c])
        return out
