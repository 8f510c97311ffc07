"""The fast batch-1 path for RMPC inference: the policy's GRU compiled to native code.

A width-64 network is well under a MFLOP per control, so the cost of a control from
Python is dominated by overheads: torch's per-op dispatch (~0.5 ms for 15 cycles),
numpy's per-call cost, or CasADi's scalar-expanded generated code (one instruction per
weight, which overflows the instruction cache). Here the recurrence is a small C kernel
with the sizes fixed at compile time, so ``cc -O3 -march=native`` vectorises every
matrix-vector product, and the weights are a float32 buffer read from the policy's
own modules. It is called through ctypes with preallocated buffers, single-threaded.

The output is ``mid + half tanh(y)`` for the problem's box ``[u_min, u_max]`` (asymmetric
allowed), computed in double from float32 ``mid`` and ``half`` and then clamped to float32
bounds rounded inward (:func:`output_block`), so a control is never outside the box.

The kernel is generated per architecture, built once into a cache directory
(``$RMPC_NATIVE_CACHE``, default ``native/`` under :func:`harness.io.user_cache_root`), and every
:class:`NativeRMPC` checks itself against the torch policy before it is used: a
kernel that disagrees by more than ``1e-5 max(1, (u_max - u_min) / 2)`` (float32 rounding
grows with the size of the controls) raises :class:`NativeError`.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from harness.policies.base import PolicyError, check_inputs

from harness.io import user_cache_root
from harness.machine import cpu_name

if TYPE_CHECKING:
    from harness.policies.rmpc import RMPCNet

    from harness.problems import Problem

#: compiler flags; -ffast-math lets gcc call glibc's vector expf (libmvec); the kernel's
#: NaN/inf check reads exponent bits, which fast-math cannot optimise away; 512-bit vectors
#: are preferred on x86-64 (gcc defaults to 256 even where AVX-512 is available).
#: Only the compile step gets -ffast-math: linking with it (gcc < 13 does so even for -shared)
#: pulls in crtfastmath.o, which switches the whole process to flush-to-zero on load and
#: silently changes numpy's and CasADi's arithmetic.
CFLAGS = ("-O3", "-march=native", "-ffast-math", "-fPIC", "-c") + (
    ("-mprefer-vector-width=512",) if platform.machine() in ("x86_64", "AMD64") else ()
)
LDFLAGS = ("-shared", "-fPIC")
#: activations of the head the kernel knows, as C expressions of ``v``
ACTIVATIONS_C = {"relu": "(v > 0.f ? v : 0.f)", "tanh": "tanh_f(v)", "elu": "(v > 0.f ? v : expf(v) - 1.f)"}
AGREEMENT_TOL = 1e-5


class NativeError(PolicyError):
    """The native kernel cannot be built for this policy, or disagrees with it."""


def cache_dir() -> Path:
    """``$RMPC_NATIVE_CACHE``, else ``native/`` under :func:`harness.io.user_cache_root`."""
    env = os.environ.get("RMPC_NATIVE_CACHE")
    return Path(env).expanduser() if env else user_cache_root() / "native"


def _layout(sizes: dict[str, int], head: list[tuple[int, int]]) -> dict[str, int]:
    """Offsets of every parameter block in the packed float32 buffer (see :func:`pack_parameters`)."""
    nx, nr, nu, g = sizes["NX"], sizes["NR"], sizes["NU"], 3 * sizes["H"]
    blocks = [("XMID", nx), ("XINV", nx), ("RMID", nr), ("RINV", nr), ("WIX", nx * g), ("WIR", nr * g)]
    blocks += [("BI", g), ("WH", sizes["H"] * g), ("BH", g)]
    for i, (n_in, n_out) in enumerate(head):
        blocks += [(f"L{i}W", n_in * n_out), (f"L{i}B", n_out)]
    blocks += [("UMID", nu), ("UHALF", nu), ("ULO", nu), ("UHI", nu), ("TOTAL", 0)]
    offsets, at = {}, 0
    for name, size in blocks:
        offsets[name] = at
        at += size
    return offsets


def _net_shape(net) -> tuple[dict[str, int], list[tuple[int, int]], str]:
    linears = [m for m in net.head if hasattr(m, "weight")]
    sizes = {
        "NX": net.x_norm.mid.numel(),
        "NR": net.r_norm.mid.numel(),
        "NU": net.u_max.numel(),
        "H": net.gru.hidden_size,
    }
    head = [(m.in_features, m.out_features) for m in linears]
    return sizes, head, net.arch.activation


def _inward(value: np.ndarray, toward: np.ndarray | float) -> np.ndarray:
    """``value`` in float32, moved one ulp toward ``toward`` where rounding moved it away."""
    v = np.asarray(value, dtype=float)
    f = v.astype(np.float32)
    away = np.abs(f.astype(float) - toward) > np.abs(v - toward)
    return np.where(away, np.nextafter(f, np.float32(toward)), f).astype(np.float32)


def output_block(u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """``[mid, half, lo, hi]`` in float32 for the output ``clamp(mid + half tanh(y), lo, hi)``.

    ``lo``/``hi`` are the float32 bounds nearest to the problem's from inside, so the clamp
    keeps every control in ``[u_min, u_max]``. ``half`` is rounded toward zero, so for
    ``u_min = -u_max`` (``mid = 0``) the output is the older kernel's ``u_max_f tanh(y)`` exactly
    (the float32 bound below ``u_max``) and the clamp never acts.
    """
    u_min, u_max = np.asarray(u_min, dtype=float), np.asarray(u_max, dtype=float)
    mid = ((u_max + u_min) / 2).astype(np.float32)
    return np.concatenate(
        [mid, _inward((u_max - u_min) / 2, 0.0), _inward(u_min, u_max), _inward(u_max, u_min)]
    )


def pack_parameters(net: RMPCNet, problem: Problem) -> np.ndarray:
    """The network's parameters in the kernel's layout; matrices transposed to ``(in, out)``, and
    the output block for ``problem``'s control box (:func:`output_block`)."""
    sizes, head, _ = _net_shape(net)
    nx = sizes["NX"]
    g = net.gru
    w_ih = g.weight_ih_l0.detach().double().numpy()
    parts = [
        net.x_norm.mid,
        net.x_norm.inv_half,
        net.r_norm.mid,
        net.r_norm.inv_half,
    ]
    parts = [p.detach().double().numpy().ravel() for p in parts]
    parts += [w_ih[:, :nx].T.ravel(), w_ih[:, nx:].T.ravel(), g.bias_ih_l0.detach().double().numpy()]
    parts += [g.weight_hh_l0.detach().double().numpy().T.ravel(), g.bias_hh_l0.detach().double().numpy()]
    for m in (m for m in net.head if hasattr(m, "weight")):
        parts += [m.weight.detach().double().numpy().T.ravel(), m.bias.detach().double().numpy()]
    parts.append(output_block(problem.u_min, problem.u_max))
    packed = np.ascontiguousarray(np.concatenate(parts), dtype=np.float32)
    assert packed.size == _layout(sizes, head)["TOTAL"]
    return packed


def kernel_source(sizes: dict[str, int], head: list[tuple[int, int]], activation: str) -> str:
    """C source of the recurrence for one architecture (sizes are compile-time constants)."""
    if activation not in ACTIVATIONS_C:
        raise NativeError(
            f"no native kernel for head activation {activation!r} (have {', '.join(ACTIVATIONS_C)})"
        )
    off = _layout(sizes, head)
    widest = max([sizes["H"]] + [n for _, n in head])
    defines = "\n".join(f"#define {k} {v}" for k, v in {**sizes, "G": 3 * sizes["H"], "MAXW": widest}.items())
    offsets = "\n".join(f"#define OFF_{k} {v}" for k, v in off.items())
    layers = []
    for i, (n_in, n_out) in enumerate(head):
        act = "v" if i == len(head) - 1 else ACTIVATIONS_C[activation]
        layers.append(
            f"""    for (int k = 0; k < {n_out}; ++k) b[k] = P[OFF_L{i}B + k];
    for (int j = 0; j < {n_in}; ++j) {{
        const float aj = a[j], *w = P + OFF_L{i}W + j * {n_out};
        for (int k = 0; k < {n_out}; ++k) b[k] += aj * w[k];
    }}
    for (int k = 0; k < {n_out}; ++k) {{ float v = b[k]; a[k] = {act}; }}"""
        )
    head_code = "\n".join(layers)
    return f"""/* RMPC recurrence: h_c = GRU([x0, r_c], h_(c-1)),
   u = clamp(mid + half tanh(head(h_c)), lo, hi). Generated. */
#include <math.h>
#include <stdint.h>
#include <string.h>
{defines}
{offsets}
/* workspace (float): gx = W_ix x0n + b_i (G), h (H) */
#define WS_GX 0
#define WS_H G
#define WS_SIZE (G + H)

static inline int finite_d(double v) {{
    uint64_t bits;
    memcpy(&bits, &v, sizeof bits);
    return ((bits >> 52) & 0x7ff) != 0x7ff;
}}
static inline float sigmoid_f(float v) {{ return 1.f / (1.f + expf(-v)); }}
static inline float tanh_f(float v) {{ return 1.f - 2.f / (1.f + expf(2.f * v)); }}

int rmpc_workspace_size(void) {{ return WS_SIZE; }}
int rmpc_parameter_count(void) {{ return OFF_TOTAL; }}

void rmpc_start(const float *P, float *W, const double *x0) {{
    float *gx = W + WS_GX, *h = W + WS_H;
    for (int k = 0; k < G; ++k) gx[k] = P[OFF_BI + k];
    for (int j = 0; j < NX; ++j) {{
        const float xn = ((float)x0[j] - P[OFF_XMID + j]) * P[OFF_XINV + j], *w = P + OFF_WIX + j * G;
        for (int k = 0; k < G; ++k) gx[k] += xn * w[k];
    }}
    for (int k = 0; k < H; ++k) h[k] = 0.f;
}}

void rmpc_cycle(const float *P, float *W, const double *r) {{
    const float *gx = W + WS_GX;
    float *h = W + WS_H, gi[G], gh[G];
    for (int k = 0; k < G; ++k) {{ gi[k] = gx[k]; gh[k] = P[OFF_BH + k]; }}
    for (int j = 0; j < NR; ++j) {{
        const float rn = ((float)r[j] - P[OFF_RMID + j]) * P[OFF_RINV + j], *w = P + OFF_WIR + j * G;
        for (int k = 0; k < G; ++k) gi[k] += rn * w[k];
    }}
    for (int j = 0; j < H; ++j) {{
        const float hj = h[j], *w = P + OFF_WH + j * G;
        for (int k = 0; k < G; ++k) gh[k] += hj * w[k];
    }}
    for (int k = 0; k < H; ++k) {{
        const float rg = sigmoid_f(gi[k] + gh[k]), z = sigmoid_f(gi[H + k] + gh[H + k]);
        const float n = tanh_f(gi[2 * H + k] + rg * gh[2 * H + k]);
        h[k] = (1.f - z) * n + z * h[k];
    }}
}}

void rmpc_output(const float *P, const float *W, double *u) {{
    float a[MAXW], b[MAXW];
    for (int k = 0; k < H; ++k) a[k] = W[WS_H + k];
{head_code}
    for (int i = 0; i < NU; ++i) {{
        const double v = (double)P[OFF_UMID + i] + (double)P[OFF_UHALF + i] * tanh((double)a[i]);
        const double lo = P[OFF_ULO + i], hi = P[OFF_UHI + i];
        u[i] = v < lo ? lo : (v > hi ? hi : v);
    }}
}}

/* pi^c for one state; 1 if an input is not finite (nothing computed). */
int rmpc_control(const float *P, float *W, const double *x0, const double *ref, int c, double *u) {{
    for (int j = 0; j < NX; ++j) if (!finite_d(x0[j])) return 1;
    for (int j = 0; j < c * NR; ++j) if (!finite_d(ref[j])) return 1;
    rmpc_start(P, W, x0);
    for (int i = 0; i < c; ++i) rmpc_cycle(P, W, ref + i * NR);
    rmpc_output(P, W, u);
    return 0;
}}

/* every column pi^1..pi^C for B states: x0 (B, NX), ref (B, C, NR), u (B, C, NU) */
void rmpc_controls(const float *P, float *W, const double *x0, const double *ref, int B, int C, double *u) {{
    for (int b = 0; b < B; ++b) {{
        rmpc_start(P, W, x0 + b * NX);
        for (int c = 0; c < C; ++c) {{
            rmpc_cycle(P, W, ref + (b * C + c) * NR);
            rmpc_output(P, W, u + (b * C + c) * NU);
        }}
    }}
}}
"""


def build_library(source: str, compiler: str | None = None) -> Path:
    """Compile ``source`` once into the cache (keyed by source, flags and CPU: ``-march=native``)."""
    cc = compiler or os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        raise NativeError(f"no C compiler {cc!r} found (set CC)")
    key = hashlib.sha256("\n".join([source, cc, *CFLAGS, *LDFLAGS, cpu_name()]).encode()).hexdigest()[:20]
    target = cache_dir() / f"rmpc_{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        src, obj, lib = Path(tmp) / "rmpc.c", Path(tmp) / "rmpc.o", Path(tmp) / "rmpc.so"
        src.write_text(source)
        for cmd in ([cc, *CFLAGS, str(src), "-o", str(obj)], [cc, *LDFLAGS, str(obj), "-o", str(lib), "-lm"]):
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                raise NativeError(f"{cc} failed: {done.stderr.strip().splitlines()[-1:]}")
        os.replace(lib, target)  # atomic: concurrent builds of the same kernel are harmless
    return target


_P = ctypes.c_void_p


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    signatures = {
        "rmpc_start": [_P, _P, _P],
        "rmpc_cycle": [_P, _P, _P],
        "rmpc_output": [_P, _P, _P],
        "rmpc_control": [_P, _P, _P, _P, ctypes.c_int, _P],
        "rmpc_controls": [_P, _P, _P, _P, ctypes.c_int, ctypes.c_int, _P],
    }
    for name, args in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, (ctypes.c_int if name == "rmpc_control" else None)
    lib.rmpc_workspace_size.restype = lib.rmpc_parameter_count.restype = ctypes.c_int
    return lib


class NativeRMPC:
    """An RMPC policy on the native kernel: a :class:`~harness.policies.base.Policy`, a batch-1 fast
    path :meth:`control`, and a :class:`~harness.policies.anytime.RecurrentStepper` (one cycle a call).

    Not thread-safe: one instance owns one workspace.
    """

    def __init__(self, policy, compiler: str | None = None, check_points: int = 16) -> None:
        net = policy.net
        sizes, head, activation = _net_shape(net)
        self.lib = _load(build_library(kernel_source(sizes, head, activation), compiler))
        self.policy = policy
        self.name = f"native:{policy.name}"
        self.problem = policy.problem
        self.max_cycles = policy.max_cycles
        self.params = pack_parameters(net, policy.problem)
        if self.lib.rmpc_parameter_count() != self.params.size:
            raise NativeError("kernel and parameter layout disagree")
        self.work = np.zeros(self.lib.rmpc_workspace_size(), dtype=np.float32)
        pb = self.problem
        self._x0 = np.zeros(pb.n_x)
        self._ref = np.zeros(self.max_cycles * pb.n_r)
        self._r = np.zeros(pb.n_r)
        self._u = np.zeros(pb.n_u)
        self._p = [a.ctypes.data for a in (self.params, self.work, self._x0, self._ref, self._r, self._u)]
        self._agree(check_points)

    def _agree(self, points: int) -> None:
        """Refuse to run unless the kernel reproduces the torch policy on random inputs."""
        pb, rng = self.problem, np.random.default_rng(0)
        x0 = rng.uniform(pb.x0_low, pb.x0_high, size=(points, pb.n_x))
        ref = rng.uniform(pb.ref_low, pb.ref_high, size=(points, self.max_cycles, pb.n_r))
        scale = np.maximum(1.0, (pb.u_max - pb.u_min) / 2)  # float32 errors grow with the controls
        gap = float(np.max(np.abs(self.controls(x0, ref) - self.policy.controls(x0, ref)) / scale))
        if not gap <= AGREEMENT_TOL:
            raise NativeError(f"native kernel disagrees with {self.policy.name} by {gap:.2e} (relative)")

    # -- Policy ---------------------------------------------------------------------
    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        x0, ref = np.ascontiguousarray(x0), np.ascontiguousarray(ref)
        out = np.empty((x0.shape[0], ref.shape[1], self.problem.n_u))
        self.lib.rmpc_controls(
            self._p[0],
            self._p[1],
            x0.ctypes.data,
            ref.ctypes.data,
            x0.shape[0],
            ref.shape[1],
            out.ctypes.data,
        )
        return out

    # -- batch-1 fast path ----------------------------------------------------------
    def control(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """``pi^c(x0, r_1..r_c)`` for one state, ``c = len(ref)``: only the last column is computed."""
        c = len(ref)
        if not 1 <= c <= self.max_cycles:
            raise PolicyError(f"{self.name} answers for 1..{self.max_cycles} cycles, asked for {c}")
        self._x0[:] = x0
        self._ref[: c * self.problem.n_r] = np.ravel(ref)
        p = self._p
        if self.lib.rmpc_control(p[0], p[1], p[2], p[3], c, p[5]):
            raise PolicyError("x0 and ref must be finite (got NaN or inf)")
        return self._u.copy()

    # -- RecurrentStepper -----------------------------------------------------------
    def start(self, x0: np.ndarray) -> None:
        self._x0[:] = x0
        self.lib.rmpc_start(self._p[0], self._p[1], self._p[2])

    def cycle(self, r: np.ndarray) -> None:
        self._r[:] = r
        self.lib.rmpc_cycle(self._p[0], self._p[1], self._p[4])

    def output(self) -> np.ndarray:
        self.lib.rmpc_output(self._p[0], self._p[1], self._p[5])
        return self._u.copy()


class CompiledCasadi:
    """A CasADi Function's generated C, compiled like the kernel and called through ctypes.

    The alternative fast path the kernel was measured against (``casadi-c`` in the
    benchmarks): dense inputs and outputs only, in the Function's own argument order.
    """

    def __init__(self, fn, compiler: str | None = None) -> None:
        import casadi

        name = fn.name()
        with tempfile.TemporaryDirectory() as tmp:
            gen = casadi.CodeGenerator(f"{name}.c", {"with_header": False})
            gen.add(fn)
            gen.generate(tmp + "/")
            source = (Path(tmp) / f"{name}.c").read_text()
        self.lib = ctypes.CDLL(str(build_library(source, compiler)))
        self.call = getattr(self.lib, name)
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(self.lib, f"{name}_work")(*(ctypes.byref(s) for s in sizes))
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        self._arg = (ctypes.c_void_p * max(n_arg, 1))(*(a.ctypes.data for a in self.inputs))
        self._res = (ctypes.c_void_p * max(n_res, 1))(*(r.ctypes.data for r in self.outputs))
        self.call.argtypes = [_P, _P, _P, _P, ctypes.c_int]
        self.call.restype = ctypes.c_int
        self._ptrs = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            self._iw.ctypes.data,
            self._w.ctypes.data,
        )

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        for buf, value in zip(self.inputs, inputs, strict=True):
            buf[:] = np.ravel(value)
        if self.call(*self._ptrs, 0):
            raise NativeError("generated CasADi code failed")
        return [out.copy() for out in self.outputs]
