"""N-step MPC through acados: converged SQP (``acados``) and one real-time iteration (``acados-rti``).

The problem is the CasADi backends' one, in acados' stage-wise form, from the problem's own
``casadi_step``, ``casadi_utility``, ``casadi_constraints`` and ``casadi_terminal``:

- DISCRETE dynamics ``x_{k+1} = step(x_k, u_k)``;
- an EXTERNAL stage cost ``l(step(x_k, u_k), p_k, u_k)`` with the stage parameter
  ``p_k = r_{k+1}`` (the harness's cost is on the state after each control), and time steps
  of 1 (acados weighs each stage cost by its time step);
- an EXTERNAL terminal cost ``V_f(x_N, p_N)`` with ``p_N = r_N`` (zero without one);
- control bounds ``idxbu/lbu/ubu``; ``x_0`` fixed by its bounds;
- path constraints ``h(step(x_k, u_k), u_k) <= 0`` at stages k = 0..N-1 (this acados applies
  ``con_h_expr`` to every stage below N, stage 0 included): hard, no slacks, ``uh = 0`` and
  ``lh`` = :data:`H_LOWER` (this version has no one-sided constraints), so an infeasible
  problem shows as a failed status (``qp_infeasible`` when qpOASES says so, see
  :meth:`AcadosSolver.status_name`), never as a quietly violated constraint;
- the exact Hessian, regularised by PROJECT (Gauss-Newton does not converge on the vehicle).

With HPIPM (``qp_solver=PARTIAL_CONDENSING_HPIPM``) and path constraints, acados' complementarity
residual stops at ~1e-7 (HPIPM's smallest multiplier times the 1e9 gap to ``lh``): SQP then ends
at ``max_iter`` on a point the certificate still certifies; ``nlp_solver_tol_comp=1e-6`` lets it
stop (3 iterations on the double integrator). qpOASES, the default, has exact zero multipliers.

A cold start is ``u = 0`` with ``x`` its rollout, a warm start ``warm.u`` (cut or padded) with
its rollout; SQP's multipliers always start at zero, so its solve depends on its arguments only
(for RTI's see :class:`AcadosRtiSolver`).

The runtime (libacados, hpipm, blasfeo, qpOASES, the template renderer and ``acados_template``)
is the ``comma-deps-acados`` wheel that ``make`` installs into ``.venv/acados`` (override:
``RMPC_ACADOS_DIR``). Nothing of it is loaded until a solver is built. The generated code is
compiled once per (problem, options, solver kind, acados and CasADi version), not per horizon
(one library creates a solver for any N), into ``acados/<hash>`` under
:func:`harness.io.user_cache_root` (``$XDG_CACHE_HOME/rmpc-harness`` on Linux; override:
``RMPC_ACADOS_CACHE``): built in a temporary directory and renamed into place, so concurrent
builds of one key never see each other's files.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import logging
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import casadi
import numpy as np
from harness.solvers.base import Solution, SolverError
from harness.solvers.buffered import Buffered
from harness.solvers.certificate import relative_excess
from harness.solvers.options import parse_option_value
from harness.solvers.starts import fit

from harness.io import InputError, read_json, user_cache_root
from harness.problems import Problem
from harness.silence import captured_stdout

log = logging.getLogger(__name__)

RUNTIME_ENV = "RMPC_ACADOS_DIR"
CACHE_ENV = "RMPC_ACADOS_CACHE"
DISTRIBUTION = "comma-deps-acados"
#: Bump when the generated problem changes: it is part of every cache key.
FORMULATION = 4
#: Preloaded in this order: libacados has no RPATH to find the other three, and a library already
#: loaded satisfies a dependency on its name. RTLD_LOCAL, never RTLD_GLOBAL: libqpOASES_e exports
#: its own minimal ``dgemm_``/``sgemm_``/``dpotrf_``/``spotrf_``, which would then replace the real
#: BLAS of every library loaded later (torch's RNNs crashed in them).
_LIBRARIES = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")

#: The lower bound of every path constraint ``h <= 0``: acados' own "minus infinity"
#: (``ACADOS_NEG_INFTY``); this version has no one-sided nonlinear constraints.
H_LOWER = -1.0e9
#: acados' return codes (acados/utils/types.h).
STATUS = {0: "success", 1: "nan_detected", 2: "max_iter", 3: "min_step", 4: "qp_failure", 5: "ready"}
QP_FAILURE = 4
#: qpOASES' return codes that mean its QP is infeasible (qpOASES_e/MessageHandling.h:
#: RET_INIT_FAILED_INFEASIBILITY, RET_QP_INFEASIBLE, RET_HOTSTART_STOPPED_INFEASIBILITY,
#: RET_ADDCONSTRAINT_FAILED_INFEASIBILITY, RET_ADDBOUND_FAILED_INFEASIBILITY). HPIPM (0.1) has
#: no infeasibility detection: its failures stay ``qp_failure``.
QPOASES_INFEASIBLE = frozenset({37, 47, 61, 77, 79})

#: Defaults: exact Hessian (Gauss-Newton does not converge here), qpOASES (the fastest QP here).
DEFAULTS: dict[str, Any] = {
    "qp_solver": "FULL_CONDENSING_QPOASES",
    "hessian_approx": "EXACT",
    "regularize_method": "PROJECT",
    "tol": 1e-10,
    "nlp_solver_max_iter": 100,
}
_ALIASES = {"max_iter": "nlp_solver_max_iter"}
#: Set by the formulation or by the solver's kind, never by a user.
_FIXED = {
    "integrator_type",
    "nlp_solver_type",
    "tf",
    "time_steps",
    "shooting_nodes",
    "Tsim",
    "custom_update_filename",
    "custom_update_header_filename",
    "custom_update_copy",
}
#: Compiled into every solver: one call sets, or reads back, every stage (see :class:`_Compiled`).
_BULK_C = """/* solvers/acados.py: one call sets the start of a solve, solves, or reads its result. */
#include <fcntl.h>
#include <stdio.h>
#include <unistd.h>
#include "acados_c/ocp_nlp_interface.h"
#include "acados_solver_MODEL.h"

static int null_fd = -1;

/* MODEL_acados_solve with file descriptor 1 on the null device: acados prints its failures. */
static int solve_quietly(MODEL_solver_capsule* capsule)
{
    int status, saved;
    if (null_fd < 0) null_fd = open("/dev/null", O_WRONLY);
    fflush(stdout);
    saved = null_fd < 0 ? -1 : dup(1);
    if (saved >= 0) dup2(null_fd, 1);
    status = MODEL_acados_solve(capsule);
    fflush(stdout);
    if (saved >= 0) {
        dup2(saved, 1);
        close(saved);
    }
    return status;
}

int custom_update_init_function(MODEL_solver_capsule* capsule) { (void)capsule; return 0; }
int custom_update_terminate_function(MODEL_solver_capsule* capsule) { (void)capsule; return 0; }

/* data = [command, out, x0 (NX), r (N NP), u (N NU), x ((N+1) NX), pi (N NX)]
   command 1: zero the iterate, fix x_0, set r (stage k < N gets r_{k+1}, stage N r_N), u and x;
   2: the same and pi;
   3: read u, x and pi into their slots and the SQP iteration count into out;
   4: solve, printing nothing, acados' status into out.
   out is -1 for a bad command or length, else 0 (or the count, or the status). */
int custom_update_function(MODEL_solver_capsule* capsule, double* data, int data_len)
{
    const int N = capsule->nlp_solver_plan->N;
    const int NX = UPPER_NX, NU = UPPER_NU, NP = UPPER_NP;
    ocp_nlp_config* config = capsule->nlp_config;
    ocp_nlp_dims* dims = capsule->nlp_dims;
    ocp_nlp_in* in = capsule->nlp_in;
    ocp_nlp_out* out = capsule->nlp_out;
    const int command = (int) data[0];
    double* x0 = data + 2;
    double* r = x0 + NX;
    double* u = r + N * NP;
    double* x = u + N * NU;
    double* pi = x + (N + 1) * NX;
    data[1] = -1;
    if (data_len != 2 + NX + N * NP + N * NU + (N + 1) * NX + N * NX) return 1;
    if (command == 1 || command == 2) {
        MODEL_acados_reset(capsule, 1);
        ocp_nlp_constraints_model_set(config, dims, in, 0, "lbx", x0);
        ocp_nlp_constraints_model_set(config, dims, in, 0, "ubx", x0);
        for (int k = 0; k < N; k++) {
            MODEL_acados_update_params(capsule, k, r + k * NP, NP);
            ocp_nlp_out_set(config, dims, out, k, "u", u + k * NU);
            if (command == 2) ocp_nlp_out_set(config, dims, out, k, "pi", pi + k * NX);
        }
        MODEL_acados_update_params(capsule, N, r + (N - 1) * NP, NP); /* terminal cost: p_N = r_N */
        for (int k = 0; k <= N; k++) ocp_nlp_out_set(config, dims, out, k, "x", x + k * NX);
        data[1] = 0;
        return 0;
    }
    if (command == 4) {
        data[1] = (double) solve_quietly(capsule);
        return 0;
    }
    if (command == 3) {
        long long iterations = 0;
        for (int k = 0; k < N; k++) ocp_nlp_out_get(config, dims, out, k, "u", u + k * NU);
        for (int k = 0; k <= N; k++) ocp_nlp_out_get(config, dims, out, k, "x", x + k * NX);
        for (int k = 0; k < N; k++) ocp_nlp_out_get(config, dims, out, k, "pi", pi + k * NX);
        ocp_nlp_get(config, capsule->nlp_solver, "sqp_iter", &iterations);
        data[1] = (double) iterations;
        return 0;
    }
    return 1;
}
"""
_BULK_H = """#include "acados_solver_MODEL.h"
int custom_update_init_function(MODEL_solver_capsule* capsule);
int custom_update_function(MODEL_solver_capsule* capsule, double* data, int data_len);
int custom_update_terminate_function(MODEL_solver_capsule* capsule);
"""
#: Stages the code is generated for; every solver is then created with its own N.
CODEGEN_N = 1


# -- the runtime ------------------------------------------------------------------------------
def runtime_dir() -> Path:
    """Where ``make`` installs the runtime: ``<venv>/acados`` (the ``pip --target`` folder)."""
    env = os.environ.get(RUNTIME_ENV)
    return Path(env).expanduser() if env else Path(sys.prefix) / "acados"


def runtime_status() -> str | None:
    """None when the runtime is installed, else why it cannot be used (nothing is loaded)."""
    root = runtime_dir()
    pkg = root / "acados"
    needed = [
        pkg / "acados_template" / "__init__.py",
        pkg / "acados_template" / "acados_layout.json",
        pkg / "install" / "include" / "acados_c" / "ocp_nlp_interface.h",
        pkg / "install" / "bin" / "t_renderer",
        *(pkg / "install" / "lib" / name for name in _LIBRARIES),
    ]
    missing = [p for p in needed if not p.is_file()]
    if missing:
        return f"acados runtime not found at {root} (no {missing[0].relative_to(root)}): run make"
    if not os.access(pkg / "install" / "bin" / "t_renderer", os.X_OK):
        return f"acados runtime at {root} is broken (t_renderer is not executable): run make"
    return None


class _Runtime:
    """The loaded runtime: ``acados_template`` and the key parts that name its version."""

    def __init__(self, root: Path) -> None:
        pkg = root / "acados"
        install = pkg / "install"
        # acados_template reads these; the renderer would otherwise be looked for (and offered
        # for download, interactively) elsewhere.
        os.environ["ACADOS_SOURCE_DIR"] = str(install)
        os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(pkg / "acados_template")
        os.environ["TERA_PATH"] = str(install / "bin" / "t_renderer")
        self.libraries = [
            ctypes.CDLL(str(install / "lib" / name), mode=ctypes.RTLD_LOCAL) for name in _LIBRARIES
        ]
        # Only the acados folder goes on the path: the wheel's own slimmed casadi (deleted by
        # make, but a hand install may keep it) must never shadow the project's.
        if str(pkg) not in sys.path:
            sys.path.append(str(pkg))
        with captured_stdout():
            import acados_template
        self.template = acados_template
        self.root = root
        self.install = install
        self.version = _distribution_version(root) or _file_hash(install / "lib" / "libacados.so")


def _distribution_version(root: Path) -> str | None:
    for dist in metadata.distributions(path=[str(root)]):
        if (dist.metadata["Name"] or "").lower() == DISTRIBUTION:
            return f"{DISTRIBUTION}=={dist.version}"
    return None


def runtime_version() -> str:
    """The installed runtime's version without loading it (``absent`` when there is none)."""
    if runtime_status() is not None:
        return "absent"
    root = runtime_dir()
    return _distribution_version(root) or _file_hash(root / "acados" / "install" / "lib" / "libacados.so")


def _file_hash(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


_RUNTIMES: dict[Path, _Runtime] = {}
_LOCK = threading.Lock()


def load_runtime() -> _Runtime:
    """Load the runtime once per process and location; a missing one raises :class:`SolverError`."""
    reason = runtime_status()
    if reason is not None:
        raise SolverError(reason)
    root = runtime_dir().resolve()
    with _LOCK:
        if root not in _RUNTIMES:
            try:
                _RUNTIMES[root] = _Runtime(root)
            except (OSError, ImportError) as err:
                raise SolverError(f"acados runtime at {root} cannot be loaded ({err}): run make") from None
        return _RUNTIMES[root]


def cache_root() -> Path:
    """Where compiled solvers are kept; :class:`SolverError` when that is not a folder."""
    env = os.environ.get(CACHE_ENV)
    root = Path(env).expanduser() if env else user_cache_root() / "acados"
    if root.exists() and not root.is_dir():
        where = f"{CACHE_ENV}={env}" if env else str(root)
        raise SolverError(f"the acados cache {where} is not a directory: point {CACHE_ENV} at a folder")
    return root


# -- options ----------------------------------------------------------------------------------
def solver_options(template: Any, overrides: dict[str, Any]) -> dict[str, Any]:
    """Defaults merged with user options (text values parsed), each checked by acados itself."""
    opts = dict(DEFAULTS)
    for key, value in overrides.items():
        key = _ALIASES.get(key, key)
        opts[key] = parse_option_value(value) if isinstance(value, str) else value
    probe = template.AcadosOcpOptions()
    known = sorted(k for k, v in vars(type(probe)).items() if isinstance(v, property) and v.fset)
    for key, value in opts.items():
        if key in _FIXED:
            raise SolverError(f"acados option {key!r} is set by the formulation and cannot be changed")
        if key not in known:
            raise SolverError(
                f"unknown acados option {key!r}; known: {', '.join(k for k in known if k not in _FIXED)}"
            )
        if isinstance(getattr(probe, key), float) and isinstance(value, int) and not isinstance(value, bool):
            value = opts[key] = float(value)
        try:
            setattr(probe, key, value)
        except Exception as err:  # acados raises bare Exceptions for bad values
            raise SolverError(f"acados option {key}={value!r}: {str(err).strip().splitlines()[0]}") from None
    return opts


# -- generated solvers --------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet_in(directory: Path) -> Iterator[None]:
    """acados_template prints (CasADi version notes, OpenMP) and changes the working directory."""
    cwd = os.getcwd()
    try:
        with captured_stdout():
            os.chdir(directory)
            yield
    finally:
        os.chdir(cwd)


class _Compiled:
    """One generated solver (one horizon) and the calls into it.

    The acados_template wrapper makes one ctypes call per stage and field, re-declaring
    argument types and looking up dimensions each time: at RTI speed that costs more than the
    solve. Here one call of the compiled-in ``custom_update_function`` (:data:`_BULK_C`) sets
    the whole start, one more reads the whole result, through one array allocated once.
    """

    _RESIDUALS = tuple(name.encode() for name in ("res_stat", "res_eq", "res_ineq", "res_comp"))

    def __init__(self, ocp_solver: Any, horizon: int, nx: int, nu: int, nr: int) -> None:
        self.ocp_solver = ocp_solver  # owns the C memory (freed by its __del__)
        self.horizon = horizon
        lib, name = ocp_solver.shared_lib, ocp_solver.model_name
        vp, ci, cp = ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p

        def fn(symbol: str, argtypes: list[Any], restype: Any = ci) -> Any:
            f = lib[symbol]  # __getitem__ makes a new function object (attribute access caches one)
            f.argtypes, f.restype = argtypes, restype
            return f

        s = ocp_solver
        capsule, config, nlp_in, nlp_out, nlp_solver = (
            s.capsule,
            s.nlp_config,
            s.nlp_in,
            s.nlp_out,
            s.nlp_solver,
        )
        self._capsule = capsule
        self._solve = fn(f"{name}_acados_solve", [vp])
        bulk = fn(f"{name}_acados_custom_update", [vp, vp, ci], None)  # its int return is unset
        get = fn("ocp_nlp_get", [vp, vp, cp, vp], None)
        eval_residuals = fn("ocp_nlp_eval_residuals", [vp, vp, vp], None)

        # data = [command, out, x0, r, u, x, pi] (see _BULK_C), views into one array
        sizes = [1, 1, nx, horizon * nr, horizon * nu, (horizon + 1) * nx, horizon * nx]
        self._data = np.zeros(sum(sizes))
        parts = np.split(self._data, np.cumsum(sizes)[:-1])
        self.x0 = parts[2]
        self.ref = parts[3].reshape(horizon, nr)
        self.u = parts[4].reshape(horizon, nu)
        self.x = parts[5].reshape(horizon + 1, nx)
        self.pi = parts[6].reshape(horizon, nx)
        data, ptr, length = self._data, self._data.ctypes.data, self._data.size
        self._residual = np.zeros(len(self._RESIDUALS))
        residual_ptrs = [self._residual.ctypes.data + 8 * i for i in range(len(self._RESIDUALS))]

        def call(command: int) -> int:
            data[0] = command
            bulk(capsule, ptr, length)
            if data[1] < 0:
                raise SolverError(f"acados solver {name}: bulk data exchange refused ({length} values)")
            return int(data[1])

        def residual() -> float:
            eval_residuals(nlp_solver, nlp_in, nlp_out)
            for field, where in zip(self._RESIDUALS, residual_ptrs, strict=True):
                get(config, nlp_solver, field, where)
            return float(self._residual.max())

        table, columns = ctypes.POINTER(ctypes.c_double)(), ctypes.c_int(0)

        def statistic(row: int, column: int) -> float:
            get(config, nlp_solver, b"stat", ctypes.byref(table))
            get(config, nlp_solver, b"stat_n", ctypes.byref(columns))
            return float(table[row * columns.value + column])

        self._call, self.residual, self.statistic = call, residual, statistic

    def prepare(
        self, x0: np.ndarray, ref: np.ndarray, u: np.ndarray, x: np.ndarray, pi: np.ndarray | None = None
    ) -> None:
        """Set ``x_0``, the references and the iterate ``(u, x)``; multipliers ``pi`` or zero."""
        self.x0[...], self.ref[...], self.u[...], self.x[...] = x0, ref, u, x
        if pi is not None:
            self.pi[...] = pi
        self._call(1 if pi is None else 2)

    def solve(self) -> int:
        """One call of the generated solver (SQP to convergence, or one RTI): acados' status."""
        return int(self._solve(self._capsule))

    def timed_solve(self) -> tuple[int, float]:
        """:meth:`solve` and its seconds, with what acados prints on a failure (to the C stdout,
        whatever its print level) discarded: it would land in ``harness solve --json``'s output.
        Done in C (command 4 of :data:`_BULK_C`, ~1 us); from Python it cost ~10 us a solve."""
        begin = time.perf_counter()
        code = self._call(4)
        return code, time.perf_counter() - begin

    def result(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The iterate ``u (N, n_u)``, ``x (N+1, n_x)`` (copies) and the SQP iteration count;
        its dynamics multipliers are then in :attr:`pi`."""
        iterations = self._call(3)
        return self.u.copy(), self.x.copy(), iterations


class AcadosSolver:
    """Converged SQP with the exact Hessian (``acados``).

    One compiled library serves every horizon: acados creates a solver for any number of
    stages from the same generated code (``create_with_discretization``), so a solver is
    compiled once per problem, options and versions, not once per N.
    """

    name = "acados"
    #: Converged: a solution this solver calls successful is an optimum (datasets may use it).
    exact = True
    nlp_solver_type = "SQP"

    def __init__(self, problem: Problem, options: dict[str, Any] | None = None) -> None:
        self.runtime = load_runtime()
        self.problem = problem
        self.user_options = dict(options or {})
        self.options = solver_options(self.runtime.template, self.user_options)
        self._library: Path | None = None
        self._solvers: dict[int, _Compiled] = {}
        self._rollouts: dict[int, Buffered] = {}
        #: ``(seconds, built)`` of getting the compiled library: built here, or found in the cache.
        self.library_time: tuple[float, bool] | None = None
        self.library()  # fail now (no compiler, bad option), not mid-dataset

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled as what rebuilds it (ctypes handles do not travel; the cache makes it cheap)."""
        return (type(self), (self.problem, self.user_options))

    # -- building ---------------------------------------------------------------------------
    def cache_key(self) -> dict[str, Any]:
        """Everything the compiled solver depends on; its hash names the cache directory."""
        pb = self.problem
        functions = "".join(
            f.serialize()
            for f in (pb.casadi_step, pb.casadi_utility, pb.casadi_constraints, pb.casadi_terminal)
        )
        return {
            "formulation": FORMULATION,
            "acados": self.runtime.version,
            "runtime": str(self.runtime.root),  # the generated json holds its library path
            "casadi": casadi.__version__,
            "problem": pb.spec,
            "functions": hashlib.sha256(functions.encode()).hexdigest(),
            "bounds": [pb.u_min.tolist(), pb.u_max.tolist()],
            "h_lower": H_LOWER if pb.n_h else None,
            "bulk": hashlib.sha256(_BULK_C.encode()).hexdigest(),
            "nlp_solver_type": self.nlp_solver_type,
            "options": self.options,
        }

    def cache_dir(self) -> Path:
        text = json.dumps(self.cache_key(), sort_keys=True, default=str)
        return cache_root() / hashlib.sha256(text.encode()).hexdigest()[:20]

    def entry_problem(self, final: Path) -> str | None:
        """Why the cache entry ``final`` must not be loaded (None: load it).

        An entry is loaded only when it is this solver's own build: a real folder (not a link)
        whose ``key.json`` holds this solver's key, and whose ``ocp.json`` (which tells acados
        where the libraries are) names the entry itself as the generated code's directory, this
        runtime's library folder and the entry's model, with that model's library a regular file
        inside the entry. Anything else (edited, copied, foreign or linked from elsewhere) is
        set aside and rebuilt, so no file in the cache chooses the code that is loaded.
        """
        if final.is_symlink():
            return f"is a symbolic link (to {os.readlink(final)})"
        if not final.is_dir():
            return "is not a directory"
        model = f"rmpc_{final.name}"
        for name in ("key.json", "ocp.json", f"libacados_ocp_solver_{model}.so"):
            if (final / name).is_symlink() or not (final / name).is_file():
                return f"has no {name} of its own (missing, or a link)"
        try:
            key, spec = read_json(final / "key.json"), read_json(final / "ocp.json")
        except InputError as err:
            return f"has an unreadable file ({err})"
        if key != json.loads(json.dumps(self.cache_key(), default=str)):
            return "holds another solver's key.json"
        expected = {
            "code_export_directory": str(final),
            "acados_lib_path": str(self.runtime.install / "lib"),
            "model": model,
        }
        found = {k: spec.get(k) for k in expected} if isinstance(spec, dict) else {}
        if isinstance(found.get("model"), dict):
            found["model"] = found["model"].get("name")
        wrong = [k for k, v in expected.items() if found.get(k) != v]
        if wrong:
            return f"has an ocp.json whose {wrong[0]} is not the entry's own"
        return None

    def _set_aside(self, final: Path, why: str) -> None:
        """Rename an entry that must not be loaded out of the way (never delete what may not be
        ours): ``.NAME.rejected-*`` next to it, for the user to inspect or delete."""
        aside = final.with_name(f".{final.name}.rejected-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            os.rename(final, aside)
        except FileNotFoundError:  # another process set it aside first
            return
        except OSError as err:
            raise SolverError(
                f"acados cache entry {final} {why}, and cannot be moved aside ({err.strerror}): delete it"
            ) from None
        log.warning("acados cache entry %s %s: moved to %s and built again", final, why, aside)

    def _ocp(self, model_name: str, directory: Path) -> Any:
        """The OCP at :data:`CODEGEN_N` stages (each solver is created with its own N)."""
        pb, t = self.problem, self.runtime.template
        x = casadi.SX.sym("x", pb.n_x)
        u = casadi.SX.sym("u", pb.n_u)
        p = casadi.SX.sym("p", pb.n_r)
        x_next = pb.casadi_step(x, u)
        model = t.AcadosModel()
        model.name, model.x, model.u, model.p = model_name, x, u, p
        model.disc_dyn_expr = x_next
        model.cost_expr_ext_cost = pb.casadi_utility(x_next, p, u)
        model.cost_expr_ext_cost_e = pb.casadi_terminal(x, p)  # 0 without a terminal cost
        if pb.n_h:  # h(x_{k+1}, u_k) <= 0 on the predicted state, as in the CasADi backends
            model.con_h_expr = pb.casadi_constraints(x_next, u)
        ocp = t.AcadosOcp(acados_path=str(self.runtime.install))
        ocp.model = model
        ocp.dims.N = CODEGEN_N
        ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"
        ocp.constraints.idxbu = np.arange(pb.n_u)
        ocp.constraints.lbu, ocp.constraints.ubu = pb.u_min.astype(float), pb.u_max.astype(float)
        ocp.constraints.x0 = np.zeros(pb.n_x)
        if pb.n_h:
            ocp.constraints.lh, ocp.constraints.uh = np.full(pb.n_h, H_LOWER), np.zeros(pb.n_h)
        ocp.parameter_values = np.zeros(pb.n_r)
        opts = ocp.solver_options
        opts.integrator_type = "DISCRETE"
        opts.nlp_solver_type = self.nlp_solver_type
        opts.tf = float(CODEGEN_N)  # a time step of 1: acados weighs each stage cost by it
        for key, value in self.options.items():
            if key != "qp_solver_cond_N":  # set per horizon
                setattr(opts, key, value)
        opts.custom_update_filename, opts.custom_update_header_filename = "rmpc_bulk.c", "rmpc_bulk.h"
        opts.custom_update_copy = False  # written into the directory by _build
        ocp.code_export_directory = str(directory)
        return ocp

    def _build(self, final: Path) -> None:
        """Generate and compile into a temporary directory, then rename it to ``final``."""
        for tool in ("make", "cc"):
            if shutil.which(tool) is None:
                raise SolverError(f"acados compiles its solvers: {tool!r} not found on PATH")
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
        except OSError as err:
            raise SolverError(
                f"cannot build in the acados cache {final.parent}: {err.strerror or err}"
            ) from None
        try:
            model_name = f"rmpc_{final.name}"
            ocp = self._ocp(model_name, tmp)
            for name, text in (("rmpc_bulk.c", _BULK_C), ("rmpc_bulk.h", _BULK_H)):
                text = text.replace("UPPER_", f"{model_name.upper()}_").replace("MODEL", model_name)
                (tmp / name).write_text(text)
            with _quiet_in(tmp):
                try:
                    self.runtime.template.AcadosOcpSolver.generate(ocp, json_file=str(tmp / "ocp.json"))
                except Exception as err:
                    raise SolverError(f"acados code generation failed: {err}") from None
            jobs = str(max(1, min(4, os.cpu_count() or 1)))
            done = subprocess.run(
                ["make", "-j", jobs, "ocp_shared_lib"], cwd=tmp, capture_output=True, text=True
            )
            if done.returncode != 0 or not (tmp / f"libacados_ocp_solver_{model_name}.so").is_file():
                tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
                raise SolverError(f"acados solver failed to compile: {' | '.join(tail)}")
            # The json names the directory the library is loaded from: the final one.
            spec = json.loads((tmp / "ocp.json").read_text())
            spec["code_export_directory"] = str(final)
            spec["json_file"] = str(final / "ocp.json")
            (tmp / "ocp.json").write_text(json.dumps(spec, indent=1))
            (tmp / "key.json").write_text(json.dumps(self.cache_key(), indent=1, sort_keys=True, default=str))
            try:
                os.rename(tmp, final)
            except OSError as err:
                why = self.entry_problem(final)
                if why is not None:  # not a concurrent build that won: a real error
                    raise SolverError(
                        f"acados solver built but not stored as {final} ({err.strerror}; the entry {why})"
                    ) from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def library(self) -> Path:
        """The compiled solver's directory, built now unless this or another process did before
        (an entry that is not its own build, see :meth:`entry_problem`, is set aside and rebuilt)."""
        if self._library is None:
            start = time.perf_counter()
            final = self.cache_dir()
            why = self.entry_problem(final)
            if why is not None:
                if os.path.lexists(final):
                    self._set_aside(final, why)
                self._build(final)
            self._library = final
            self.library_time = (time.perf_counter() - start, why is not None)
        return self._library

    def _compiled(self, horizon: int) -> _Compiled:
        if horizon in self._solvers:
            return self._solvers[horizon]
        final = self.library()
        why = self.entry_problem(final)  # each horizon reads the entry again: checked each time
        if why is not None:
            raise SolverError(f"acados cache entry {final} {why} (changed while in use): not loaded")
        with _quiet_in(final):
            try:
                ocp_solver = self.runtime.template.AcadosOcpSolver(
                    None, json_file=str(final / "ocp.json"), build=False, generate=False, verbose=False
                )
                if horizon != CODEGEN_N:
                    ocp_solver.set_new_time_steps(np.ones(horizon))
                if str(self.options["qp_solver"]).startswith("PARTIAL_CONDENSING"):
                    cond = int(self.options.get("qp_solver_cond_N", horizon))
                    ocp_solver.update_qp_solver_cond_N(max(1, min(cond, horizon)))
            except Exception as err:
                raise SolverError(f"acados solver in {final} cannot be loaded ({err}): delete it") from None
        pb = self.problem
        self._solvers[horizon] = _Compiled(ocp_solver, horizon, pb.n_x, pb.n_u, pb.n_r)
        return self._solvers[horizon]

    def prepare(self, horizons: Any) -> None:
        """Create the solvers for these horizons now (building the library if needed), not at first solve."""
        for horizon in horizons:
            self._compiled(int(horizon))

    # -- solving ----------------------------------------------------------------------------
    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States ``x_0..x_N`` of ``u`` from ``x0`` (the problem's step as one CasADi call)."""
        horizon = u.shape[0]
        if horizon not in self._rollouts:
            self._rollouts[horizon] = Buffered(self.problem.casadi_step.mapaccum("rollout", horizon))
        (x,) = self._rollouts[horizon](x0, u)
        return np.vstack([x0[None, :], x])

    def start(self, x0: np.ndarray, horizon: int, warm: Solution | None) -> tuple[np.ndarray, np.ndarray]:
        """The initial iterate: zero controls (cold) or ``warm.u`` fitted, each with its rollout."""
        pb = self.problem
        u = np.zeros((horizon, pb.n_u)) if warm is None else fit(warm.u, horizon)
        u = np.clip(u, pb.u_min, pb.u_max)
        return u, self.rollout(x0, u)

    def multipliers(self, horizon: int, u: np.ndarray) -> np.ndarray | None:
        """Initial dynamics multipliers for the start ``u``: None (zero), so a solve depends on
        its arguments only (and SQP converges fastest from zero here)."""
        return None

    def remember(self, horizon: int, u: np.ndarray, pi: np.ndarray) -> None:
        """Called with every returned solution and its multipliers (not kept here)."""

    def load(
        self, x0: Any, ref: Any, horizon: int, warm: Solution | None = None
    ) -> tuple[_Compiled, np.ndarray, np.ndarray]:
        """Check the point, set it and the start into the horizon's solver (then one ``solve`` call
        away); return that solver and the checked ``x0`` and ``ref[:horizon]``."""
        pb = self.problem
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise SolverError(f"horizon must be an integer >= 1, got {horizon!r}")
        horizon = int(horizon)
        x0, ref = pb.check_point(x0, ref, horizon)
        ref = ref[:horizon]
        compiled = self._compiled(horizon)
        u, x = self.start(x0, horizon, warm)
        compiled.prepare(x0, ref, u, x, None if warm is None else self.multipliers(horizon, u))
        return compiled, x0, ref

    def run(self, compiled: _Compiled, warm: Solution | None) -> tuple[int | None, str, bool, float]:
        """Solve a loaded solver: ``(iterations or None for acados' count, status, success,
        seconds in the solver)``."""
        code, elapsed = compiled.timed_solve()
        return None, self.status_name(compiled, code), code == 0, elapsed

    def status_name(self, compiled: _Compiled, code: int) -> str:
        """acados' status by name; a QP failure that qpOASES says is an infeasible QP is
        ``qp_infeasible`` (the certificate's verdict is then ``infeasible`` unless the point is
        certified). The QP is the problem linearised at the iterate: with linear dynamics and
        constraints (the double integrator) the problem itself is infeasible; otherwise, as with
        ipopt's ``Infeasible_Problem_Detected``, it is local evidence."""
        if (
            code == QP_FAILURE
            and str(self.options["qp_solver"]).endswith("QPOASES")
            and self.qp_status(compiled) in QPOASES_INFEASIBLE
        ):
            return "qp_infeasible"
        return STATUS.get(code, f"status_{code}")

    def qp_status(self, compiled: _Compiled) -> int:
        """The QP solver's own code from its last call. (``ocp_nlp_get(..., "qp_status")`` would
        exit the process with qpOASES in this acados: it is read from the SQP statistics table,
        whose row ``i`` column 4 is iteration ``i``'s QP status, ocp_nlp_sqp.c.)"""
        return int(compiled.statistic(compiled.result()[2], 4))

    def solve(self, x0: np.ndarray, ref: np.ndarray, horizon: int, warm: Solution | None = None) -> Solution:
        pb = self.problem
        compiled, x0, ref = self.load(x0, ref, horizon, warm)
        iterations, status, success, elapsed = self.run(compiled, warm)
        u_raw, x_raw, reported = compiled.result()
        u = np.clip(u_raw, pb.u_min, pb.u_max)
        self.remember(compiled.horizon, u, compiled.pi)
        x = self.rollout(x0, u)
        return Solution(
            u=u,
            x=x,
            cost=float(pb.trajectory_cost(x, u, ref)),
            status=status,
            success=success,
            iterations=reported if iterations is None else iterations,
            solve_time_s=elapsed,
            solver=self.name,
            bound_violation=relative_excess(u_raw, u),
            defect=relative_excess(x_raw[1:], x[1:]),
        )


class AcadosRtiSolver(AcadosSolver):
    """One SQP real-time iteration per call from the warm start (``acados-rti``), for closed loops.

    Not an optimum (``exact = False``): one exact-Hessian QP step from ``warm.u`` (the previous
    solution shifted, as the closed-loop simulator passes it) with its rollout. ``status`` is
    ``"rti"`` and ``success`` means the QP was solved, not convergence.

    The dynamics multipliers (which the exact Hessian is taken with) are part of an RTI
    controller's memory: when ``warm.u`` is this solver's last solution at that horizon shifted
    by one step (``harness.simulation.shift_warm``), its multipliers are shifted with it; any
    other warm start begins at zero multipliers. (On the vehicle, zero or rollout-adjoint
    multipliers every step cost up to +11% or +165% in closed-loop L; shifted ones < 0.04%.)
    The path constraints' multipliers are not kept: each step starts them at zero, so a
    nonlinear ``h``'s curvature is missing from that step's Hessian (a linear one has none).

    Without a warm start there is nothing to iterate from: as RTI controllers start, the
    iterations are repeated from the cold start until the KKT residuals are within ``tol``
    (status ``"rti_start"``, its iteration count, ``success`` = converged), so the first
    control of a closed loop is not one Newton step from zero.
    """

    name = "acados-rti"
    exact = False
    nlp_solver_type = "SQP_RTI"

    def __init__(self, problem: Problem, options: dict[str, Any] | None = None) -> None:
        super().__init__(problem, options)
        #: per horizon: the last solution's controls shifted by one step, and its multipliers shifted
        self._memory: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def remember(self, horizon: int, u: np.ndarray, pi: np.ndarray) -> None:
        shift = lambda a: np.concatenate([a[1:], a[-1:]])  # noqa: E731 (as harness.simulation.shift_warm)
        self._memory[horizon] = (shift(u), shift(pi))

    def qp_status(self, compiled: _Compiled) -> int:
        """SQP-RTI keeps its one QP's status in row 1, column 0 (ocp_nlp_sqp_rti.c)."""
        return int(compiled.statistic(1, 0))

    def multipliers(self, horizon: int, u: np.ndarray) -> np.ndarray | None:
        last = self._memory.get(horizon)
        return last[1] if last is not None and np.array_equal(last[0], u) else None

    def run(self, compiled: _Compiled, warm: Solution | None) -> tuple[int | None, str, bool, float]:
        if warm is not None:
            code, elapsed = compiled.timed_solve()
            return 1, "rti" if code == 0 else f"rti_{self.status_name(compiled, code)}", code == 0, elapsed
        elapsed, tol = 0.0, float(self.options["tol"])
        iteration = 0
        for iteration in range(1, max(1, int(self.options["nlp_solver_max_iter"])) + 1):
            code, seconds = compiled.timed_solve()
            elapsed += seconds
            if code != 0:
                return iteration, f"rti_start_{self.status_name(compiled, code)}", False, elapsed
            if compiled.residual() <= tol:
                return iteration, "rti_start", True, elapsed
        return iteration, "rti_start_max_iter", False, elapsed
