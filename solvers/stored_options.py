"""Which solver options a stored file may set: options in a file are data, never a choice of code.

A dataset manifest records the options its rows were solved with (``spec.solvers[].options``)
and ``verify --dataset D --bellman`` re-solves with them. A file must not make a solver load a
library (ipopt's ``hsllib``, ``linear_solver=ma27``), write or read a file of its choosing
(``output_file``, ``option_file_name``, ``dump_dir``), compile code (``jit``, ``compiler``,
acados' ``ext_fun_compile_flags``) or call back into anything. So a stored option must be on
its solver's allow-list below: tolerances, iteration limits, algorithmic strategies and print
levels (to the terminal), each with the values it takes: a :class:`Range` from the solver's
documentation (so a value the solver would refuse is refused when the file is checked, not in the
middle of a re-solve), a boolean or one of a few names. Anything else is refused by name, including
every option of a solver that is not built in (its options cannot be judged).

Limits on time (ipopt's ``max_cpu_time`` and ``max_wall_time``, bonmin's ``time_limit``, qpOASES'
``CPUtime``) are not on the lists: where a solve stops then depends on the machine's speed and
load, so a stored value would make the same file pass on one machine and fail on another. For the
same reason of data choosing a verdict, bonmin's ``cutoff`` and ``cutoff_decr`` (which prune nodes
by objective value, so can cut off the optimum) are not either.

Options typed on a command line (``--solver-option``, ``--mpc-option``, ``solver:NAME,k=v``) are
the user's own and are not limited here; ``build-dataset`` checks its options with
:func:`check_stored_options` before solving, since it is about to store them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

from harness.solvers import ACADOS_SOLVERS
from harness.solvers.base import SolverError
from harness.solvers.options import parse_option_value

BOOL = "a boolean"


class Range(NamedTuple):
    """The numbers an option takes: ``lo`` to ``hi``, each end excluded when its ``*_open`` is set,
    and only whole numbers when ``integer``."""

    lo: float
    hi: float
    integer: bool = False
    lo_open: bool = False
    hi_open: bool = False

    def admits(self, value: Any) -> bool:
        """Whether ``value`` (as parsed from JSON or a string) is a number in this range."""
        if isinstance(value, bool) or not isinstance(value, int if self.integer else (int, float)):
            return False
        if not math.isfinite(value):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def __str__(self) -> str:
        kind = "an integer" if self.integer else "a number"
        return (
            f"{kind} in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        )


#: iteration counts and the like; cap keeps a file from asking for an unbounded re-solve
COUNT = Range(0, 10**6, integer=True)
#: ipopt's (and FATROP's) print levels
LEVEL = Range(0, 12, integer=True)
FLAG = Range(0, 1, integer=True)
#: tolerances, pushes, initial values: positive and below the solvers' "infinity"
POSITIVE = Range(0, 1e10, lo_open=True, hi_open=True)
NONNEGATIVE = Range(0, 1e10, hi_open=True)
#: ipopt's bound fractions: (0, 0.5]
FRACTION = Range(0, 0.5, lo_open=True)
UNIT = Range(0, 1, lo_open=True, hi_open=True)
YES_NO = frozenset({"yes", "no"})

#: Ipopt's own options (bare, ``ipopt.KEY`` or ``{"ipopt": {KEY: ...}}``); bonmin reads them too
IPOPT: dict[str, Any] = {
    "tol": POSITIVE,
    "max_iter": COUNT,
    "dual_inf_tol": POSITIVE,
    "constr_viol_tol": POSITIVE,
    "compl_inf_tol": POSITIVE,
    "acceptable_tol": POSITIVE,
    "acceptable_iter": COUNT,
    "acceptable_dual_inf_tol": POSITIVE,
    "acceptable_constr_viol_tol": POSITIVE,
    "acceptable_compl_inf_tol": POSITIVE,
    "acceptable_obj_change_tol": NONNEGATIVE,
    "diverging_iterates_tol": POSITIVE,
    "bound_relax_factor": NONNEGATIVE,
    "bound_push": POSITIVE,
    "bound_frac": FRACTION,
    "slack_bound_push": POSITIVE,
    "slack_bound_frac": FRACTION,
    "bound_mult_init_val": POSITIVE,
    "constr_mult_init_max": NONNEGATIVE,
    "mu_init": POSITIVE,
    "mu_min": POSITIVE,
    "mu_max": POSITIVE,
    "mu_target": NONNEGATIVE,
    "mu_linear_decrease_factor": UNIT,
    "mu_superlinear_decrease_power": Range(1, 2, lo_open=True, hi_open=True),
    "nlp_scaling_max_gradient": POSITIVE,
    "obj_scaling_factor": POSITIVE,  # a negative one would turn the minimisation into a maximisation
    "warm_start_bound_push": POSITIVE,
    "warm_start_bound_frac": FRACTION,
    "warm_start_slack_bound_push": POSITIVE,
    "warm_start_slack_bound_frac": FRACTION,
    "warm_start_mult_bound_push": POSITIVE,
    "max_soc": COUNT,
    "watchdog_shortened_iter_trigger": COUNT,
    "tiny_step_tol": NONNEGATIVE,
    "limited_memory_max_history": COUNT,
    "print_level": LEVEL,
    "print_frequency_iter": Range(1, 10**6, integer=True),
    "mumps_mem_percent": COUNT,
    "mumps_pivtol": Range(0, 1),
    **dict.fromkeys(
        (
            "sb",
            "honor_original_bounds",
            "warm_start_init_point",
            "accept_every_trial_step",
            "mehrotra_algorithm",
            "expect_infeasible_problem",
            "hessian_constant",
            "jac_c_constant",
            "jac_d_constant",
            "check_derivatives_for_naninf",
            "print_user_options",
            "print_timing_statistics",
        ),
        YES_NO,
    ),
    "mu_strategy": frozenset({"monotone", "adaptive"}),
    "mu_oracle": frozenset({"probing", "loqo", "quality-function"}),
    "hessian_approximation": frozenset({"exact", "limited-memory"}),
    "limited_memory_update_type": frozenset({"bfgs", "sr1"}),
    "nlp_scaling_method": frozenset({"none", "gradient-based", "equilibration-based"}),
    "line_search_method": frozenset({"filter", "cg-penalty", "penalty"}),
    "fixed_variable_treatment": frozenset({"make_parameter", "make_constraint", "relax_bounds"}),
    "bound_mult_init_method": frozenset({"constant", "mu-based"}),
    # the one linear solver built into CasADi's ipopt; the others are libraries loaded by name
    "linear_solver": frozenset({"mumps"}),
}
#: Bonmin's own options, besides the Ipopt ones it passes to its NLP solves
BONMIN: dict[str, Any] = {
    **IPOPT,
    "bb_log_level": Range(0, 5, integer=True),
    "nlp_log_level": Range(0, 2, integer=True),
    "lp_log_level": Range(0, 4, integer=True),
    "milp_log_level": Range(0, 4, integer=True),
    "oa_log_level": Range(0, 2, integer=True),
    "fp_log_level": Range(0, 2, integer=True),
    "node_limit": COUNT,
    "iteration_limit": COUNT,
    "solution_limit": COUNT,
    "allowable_gap": NONNEGATIVE,
    "allowable_fraction_gap": NONNEGATIVE,
    "integer_tolerance": FRACTION,
    "num_cut_passes": COUNT,
    "algorithm": frozenset({"B-BB", "B-OA", "B-QG", "B-Hyb", "B-Ecp", "B-iFP"}),
    "node_comparison": frozenset({"best-bound", "depth-first", "breadth-first", "dynamic", "best-guess"}),
    "variable_selection": frozenset({"most-fractional", "strong-branching", "reliability-branching"}),
}
#: FATROP's own options (bare, ``fatrop.KEY`` or ``{"fatrop": {KEY: ...}}``)
FATROP: dict[str, Any] = {
    "tol": POSITIVE,
    "acceptable_tol": POSITIVE,
    "acceptable_iter": COUNT,
    "max_iter": COUNT,
    "max_watchdog_steps": COUNT,
    "print_level": LEVEL,
    "mu_init": POSITIVE,
    "bound_push": POSITIVE,
    "bound_frac": FRACTION,
    "warm_start_mult_bound_push": POSITIVE,
    "max_soc": COUNT,
    "lammax": POSITIVE,
    "kappa_d": NONNEGATIVE,
    "smax": POSITIVE,
    "recalc_y_feas_tol": POSITIVE,
    **dict.fromkeys(
        (
            "warm_start_init_point",
            "iterative_refinement",
            "ls_scaling",
            "accept_every_trial_step",
            "recalc_y",
        ),
        BOOL,
    ),
}
#: nlpsol options every plugin reads at the top level
_NLPSOL: dict[str, Any] = dict.fromkeys(
    ("print_time", "expand", "error_on_fail", "verbose", "bound_consistency"), BOOL
)
_CONVEXIFY: dict[str, Any] = {
    "convexify_strategy": frozenset({"none", "regularize", "eigen-reflect", "eigen-clip"}),
    "convexify_margin": NONNEGATIVE,
    "max_iter_eig": COUNT,
}
#: QP solvers sqpmethod may be given by a file (shipped with CasADi), and their options
QPSOL = frozenset({"qrqp", "qpoases"})
QP_OPTIONS: dict[str, Any] = {
    **dict.fromkeys(
        (
            "print_iter",
            "print_header",
            "print_info",
            "print_lincomb",
            "error_on_fail",
            "print_time",
            "sparse",
        ),
        BOOL,
    ),
    "max_iter": COUNT,
    "constr_viol_tol": POSITIVE,
    "dual_inf_tol": POSITIVE,
    "min_lam": NONNEGATIVE,
    "nWSR": COUNT,
    "printLevel": frozenset({"none", "low", "medium", "high", "tabular", "debug_iter"}),
}
#: sqpmethod's options (all top level: sqpmethod has no prefix of its own)
SQPMETHOD: dict[str, Any] = {
    **_NLPSOL,
    **_CONVEXIFY,
    "max_iter": COUNT,
    "min_iter": COUNT,
    "max_iter_ls": COUNT,
    "tol_pr": POSITIVE,
    "tol_du": POSITIVE,
    "min_step_size": POSITIVE,
    "beta": UNIT,
    "c1": UNIT,
    "lbfgs_memory": COUNT,
    "merit_memory": Range(1, 10**6, integer=True),
    "gamma_0": POSITIVE,
    "gamma_max": POSITIVE,
    "gamma_1_min": POSITIVE,
    **dict.fromkeys(
        (
            "print_header",
            "print_iteration",
            "print_status",
            "elastic_mode",
            "init_feasible",
            "second_order_corrections",
        ),
        BOOL,
    ),
    "hessian_approximation": frozenset({"exact", "limited-memory"}),
    "qpsol": QPSOL,
    "qpsol_options": QP_OPTIONS,  # a nested object of these options
}
#: per CasADi plugin: (options read at the top level, the plugin's own options)
CASADI: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "ipopt": ({**_NLPSOL, **_CONVEXIFY}, IPOPT),
    "bonmin": (_NLPSOL, BONMIN),
    "fatrop": (
        {
            **_NLPSOL,
            "convexify_strategy": _CONVEXIFY["convexify_strategy"],
            "convexify_margin": _CONVEXIFY["convexify_margin"],
            "structure_detection": frozenset({"auto", "manual", "none"}),
        },
        FATROP,
    ),
    "sqpmethod": (SQPMETHOD, {}),
}
#: acados' solver options (``AcadosOcpOptions``); the QP solvers are the ones its runtime holds
ACADOS: dict[str, Any] = {
    "tol": POSITIVE,
    "max_iter": COUNT,
    "nlp_solver_max_iter": COUNT,
    "nlp_solver_tol_stat": POSITIVE,
    "nlp_solver_tol_eq": POSITIVE,
    "nlp_solver_tol_ineq": POSITIVE,
    "nlp_solver_tol_comp": POSITIVE,
    "nlp_solver_step_length": Range(0, 1, lo_open=True),
    "nlp_solver_ext_qp_res": FLAG,
    "qp_tol": POSITIVE,
    "qp_solver_iter_max": Range(1, 10**6, integer=True),
    "qp_solver_tol_stat": POSITIVE,
    "qp_solver_tol_eq": POSITIVE,
    "qp_solver_tol_ineq": POSITIVE,
    "qp_solver_tol_comp": POSITIVE,
    "qp_solver_cond_N": COUNT,
    "qp_solver_cond_ric_alg": FLAG,
    "qp_solver_ric_alg": FLAG,
    "qp_solver_warm_start": Range(0, 2, integer=True),
    "levenberg_marquardt": NONNEGATIVE,
    "alpha_min": Range(0, 1, lo_open=True),
    "alpha_reduction": UNIT,
    "eps_sufficient_descent": UNIT,
    "line_search_use_sufficient_descent": FLAG,
    "globalization_use_SOC": FLAG,
    "full_step_dual": FLAG,
    "exact_hess_cost": FLAG,
    "exact_hess_dyn": FLAG,
    "exact_hess_constr": FLAG,
    "ext_cost_num_hess": FLAG,
    "print_level": COUNT,
    "qp_solver": frozenset({"FULL_CONDENSING_QPOASES", "PARTIAL_CONDENSING_HPIPM", "FULL_CONDENSING_HPIPM"}),
    "hessian_approx": frozenset({"EXACT", "GAUSS_NEWTON"}),
    "regularize_method": frozenset({"NO_REGULARIZE", "MIRROR", "PROJECT", "PROJECT_REDUC_HESS", "CONVEXIFY"}),
    "globalization": frozenset({"FIXED_STEP", "MERIT_BACKTRACKING"}),
    "hpipm_mode": frozenset({"BALANCE", "SPEED_ABS", "SPEED", "ROBUST"}),
}
_ACADOS = dict.fromkeys(ACADOS_SOLVERS, ACADOS)


def stored_options_problem(solver: str, options: Any) -> str | None:
    """Why a file may not ask ``solver`` for ``options`` (one line naming the first option
    refused), or None when every option is on the solver's allow-list."""
    if not isinstance(options, Mapping):
        return f"the options of {solver} must be an object"
    for key, value in options.items():
        why = _option_problem(solver, str(key), value)
        if why:
            return why
    return None


def check_stored_options(solver: str, options: Any, context: str = "") -> None:
    """Raise :class:`SolverError` (one line, after ``context``) unless a file may ask ``solver``
    for ``options``."""
    why = stored_options_problem(solver, options)
    if why:
        raise SolverError(f"{context}{why}")


def _option_problem(solver: str, key: str, value: Any) -> str | None:
    """Resolve ``key`` as the solver does (``tol`` -> ``ipopt.tol``, ``{"ipopt": {...}}``), then judge it."""
    if solver in _ACADOS:
        return _judge(solver, key, value, _ACADOS[solver])
    if solver not in CASADI:
        return _refused(solver, key, "not a built-in solver: none of its options can be judged")
    top, own = CASADI[solver]
    prefix, dot, rest = key.partition(".")
    if dot:
        allowed = own if prefix == solver else {}
        return _judge(solver, key, value, {key: allowed[rest]} if rest in allowed else {})
    if key == solver and own:  # {"ipopt": {"tol": ...}}: the plugin's options as one object
        return _judge(solver, key, value, {key: own})
    if key in top or solver == "sqpmethod":
        return _judge(solver, key, value, top)
    return _judge(solver, key, value, {key: own[key]} if key in own else {})


def _judge(solver: str, key: str, value: Any, allowed: Mapping[str, Any]) -> str | None:
    if key not in allowed:
        return _refused(solver, key, "not on its allow-list")
    kind = allowed[key]
    if isinstance(kind, Mapping):  # a nested object of options, each judged by name
        if not isinstance(value, Mapping):
            return _refused(solver, key, "must be an object")
        for inner, item in value.items():
            why = _judge(solver, f"{key}.{inner}", item, {f"{key}.{k}": v for k, v in kind.items()})
            if why:
                return why
        return None
    value = parse_option_value(value) if isinstance(value, str) else value
    if isinstance(kind, Range):
        ok = kind.admits(value)
    elif kind == BOOL:
        ok = isinstance(value, bool) or (isinstance(value, int) and value in (0, 1))
    else:
        ok = isinstance(value, str) and value in kind
        kind = f"one of {', '.join(sorted(kind))}"
    return None if ok else _refused(solver, key, f"must be {kind}, got {value!r}")


def _refused(solver: str, key: str, why: str) -> str:
    return (
        f"{solver} option {key!r} may not be stored in a file ({why}): stored options are data, "
        "and a file must never choose a library, an output file or code"
    )
