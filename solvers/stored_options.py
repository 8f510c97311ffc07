"""Which solver options a stored file may set: options in a file are data, never a choice of code.

A dataset manifest records the options its rows were solved with (``spec.solvers[].options``)
and ``verify --dataset D --bellman`` re-solves with them. A file must not make a solver load a
library (ipopt's ``hsllib``, ``linear_solver=ma27``), write or read a file of its choosing
(``output_file``, ``option_file_name``, ``dump_dir``), compile code (``jit``, ``compiler``,
acados' ``ext_fun_compile_flags``) or call back into anything. So a stored option must be on
its solver's allow-list below: tolerances, iteration and time limits, algorithmic strategies
and print levels (to the terminal), each with the kind of value it takes (a finite number, a
boolean or one of a few names). Anything else is refused by name, including every option of a
solver that is not built in (its options cannot be judged).

Options typed on a command line (``--solver-option``, ``--mpc-option``, ``solver:NAME,k=v``) are
the user's own and are not limited here; ``build-dataset`` checks its options with
:func:`check_stored_options` before solving, since it is about to store them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from solvers import ACADOS_SOLVERS
from solvers.base import SolverError
from solvers.options import parse_option_value

#: the kinds of value an allowed option takes (anything else is a set of allowed names)
NUMBER, BOOL = "a finite number", "a boolean"
YES_NO = frozenset({"yes", "no"})

#: Ipopt's own options (bare, ``ipopt.KEY`` or ``{"ipopt": {KEY: ...}}``); bonmin reads them too
IPOPT: dict[str, Any] = {
    **dict.fromkeys(
        (
            "tol",
            "max_iter",
            "max_cpu_time",
            "max_wall_time",
            "dual_inf_tol",
            "constr_viol_tol",
            "compl_inf_tol",
            "acceptable_tol",
            "acceptable_iter",
            "acceptable_dual_inf_tol",
            "acceptable_constr_viol_tol",
            "acceptable_compl_inf_tol",
            "acceptable_obj_change_tol",
            "diverging_iterates_tol",
            "bound_relax_factor",
            "bound_push",
            "bound_frac",
            "slack_bound_push",
            "slack_bound_frac",
            "bound_mult_init_val",
            "constr_mult_init_max",
            "mu_init",
            "mu_min",
            "mu_max",
            "mu_target",
            "mu_linear_decrease_factor",
            "mu_superlinear_decrease_power",
            "nlp_scaling_max_gradient",
            "obj_scaling_factor",
            "warm_start_bound_push",
            "warm_start_bound_frac",
            "warm_start_slack_bound_push",
            "warm_start_slack_bound_frac",
            "warm_start_mult_bound_push",
            "max_soc",
            "watchdog_shortened_iter_trigger",
            "tiny_step_tol",
            "limited_memory_max_history",
            "print_level",
            "print_frequency_iter",
            "mumps_mem_percent",
            "mumps_pivtol",
        ),
        NUMBER,
    ),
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
    **dict.fromkeys(
        (
            "bb_log_level",
            "nlp_log_level",
            "lp_log_level",
            "milp_log_level",
            "oa_log_level",
            "fp_log_level",
            "time_limit",
            "node_limit",
            "iteration_limit",
            "solution_limit",
            "allowable_gap",
            "allowable_fraction_gap",
            "integer_tolerance",
            "cutoff",
            "cutoff_decr",
            "num_cut_passes",
        ),
        NUMBER,
    ),
    "algorithm": frozenset({"B-BB", "B-OA", "B-QG", "B-Hyb", "B-Ecp", "B-iFP"}),
    "node_comparison": frozenset({"best-bound", "depth-first", "breadth-first", "dynamic", "best-guess"}),
    "variable_selection": frozenset({"most-fractional", "strong-branching", "reliability-branching"}),
}
#: FATROP's own options (bare, ``fatrop.KEY`` or ``{"fatrop": {KEY: ...}}``)
FATROP: dict[str, Any] = {
    **dict.fromkeys(
        (
            "tol",
            "acceptable_tol",
            "acceptable_iter",
            "max_iter",
            "max_watchdog_steps",
            "print_level",
            "mu_init",
            "bound_push",
            "bound_frac",
            "warm_start_mult_bound_push",
            "max_soc",
            "lammax",
            "kappa_d",
            "smax",
            "recalc_y_feas_tol",
        ),
        NUMBER,
    ),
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
    "convexify_margin": NUMBER,
    "max_iter_eig": NUMBER,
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
    **dict.fromkeys(("max_iter", "constr_viol_tol", "dual_inf_tol", "min_lam", "nWSR", "CPUtime"), NUMBER),
    "printLevel": frozenset({"none", "low", "medium", "high", "tabular", "debug_iter"}),
}
#: sqpmethod's options (all top level: sqpmethod has no prefix of its own)
SQPMETHOD: dict[str, Any] = {
    **_NLPSOL,
    **_CONVEXIFY,
    **dict.fromkeys(
        (
            "max_iter",
            "min_iter",
            "max_iter_ls",
            "tol_pr",
            "tol_du",
            "min_step_size",
            "beta",
            "c1",
            "lbfgs_memory",
            "merit_memory",
            "gamma_0",
            "gamma_max",
            "gamma_1_min",
        ),
        NUMBER,
    ),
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
            "convexify_margin": NUMBER,
            "structure_detection": frozenset({"auto", "manual", "none"}),
        },
        FATROP,
    ),
    "sqpmethod": (SQPMETHOD, {}),
}
#: acados' solver options (``AcadosOcpOptions``); the QP solvers are the ones its runtime holds
ACADOS: dict[str, Any] = {
    **dict.fromkeys(
        (
            "tol",
            "max_iter",
            "nlp_solver_max_iter",
            "nlp_solver_tol_stat",
            "nlp_solver_tol_eq",
            "nlp_solver_tol_ineq",
            "nlp_solver_tol_comp",
            "nlp_solver_step_length",
            "nlp_solver_ext_qp_res",
            "qp_tol",
            "qp_solver_iter_max",
            "qp_solver_tol_stat",
            "qp_solver_tol_eq",
            "qp_solver_tol_ineq",
            "qp_solver_tol_comp",
            "qp_solver_cond_N",
            "qp_solver_cond_ric_alg",
            "qp_solver_ric_alg",
            "qp_solver_warm_start",
            "levenberg_marquardt",
            "alpha_min",
            "alpha_reduction",
            "eps_sufficient_descent",
            "line_search_use_sufficient_descent",
            "globalization_use_SOC",
            "full_step_dual",
            "exact_hess_cost",
            "exact_hess_dyn",
            "exact_hess_constr",
            "ext_cost_num_hess",
            "print_level",
        ),
        NUMBER,
    ),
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
    if kind == NUMBER:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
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
