"""Problem parameters, problem classes and key=value specs from an untrusted user.

Every parameter of every problem has a declared range that the spec parser enforces (a size
cap included, so no spec can ask for unbounded memory); a problem class that cannot be built,
or whose names and dimensions disagree, is one ``Error:`` line and exit 2; a key given twice in
any key=value spec is an error; and ``harness problems --json`` writes standard JSON.
"""

import dataclasses
import math
import re
import time

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from harness.cli import main
from harness.problems import BUILTIN, Params, Problem, ProblemError, get_problem, problem_from_stored
from harness.problems.base import INPUT_SCALE, exact
from tests.test_trust_cli import one_error_line, strict_loads

X0 = "0.5,0.02,-0.1,0.05"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def solve(problem, x0=X0, ref="0.3", *extra):
    return run("solve", "--problem", problem, "--x0", x0, "--ref", ref, "--json", *extra)


# -- parameter ranges -----------------------------------------------------------------------
OUT_OF_RANGE = [
    ("vehicle:dt=0", "dt"),
    ("vehicle:dt=-0.05", "dt"),
    ("vehicle:mass=-1500", "mass"),
    ("vehicle:mass=0", "mass"),
    ("vehicle:vx=0", "vx"),
    ("vehicle:mu=0", "mu"),
    ("vehicle:Cf=-1", "Cf"),
    ("vehicle:w_u=-1", "w_u"),
    ("lq:vx=0", "vx"),
    ("lq:w_u=0", "w_u"),  # the closed-form oracle needs a strictly convex problem
    ("cartpole:dt=-0.05", "dt"),
    ("cartpole:l=0", "l"),
    ("double_integrator:v_max=0", "v_max"),
    ("cstr:t_step=0", "t_step"),
    ("cstr:V_R=-1", "V_R"),
    ("quadrotor:g=0", "g"),
    ("quadrotor:dt=0", "dt"),
    ("chain:masses=1e9", "masses"),
    ("chain:masses=2", "masses"),
    ("chain:masses=3.5", "masses"),
    ("chain:L=0", "L"),
]


@pytest.mark.parametrize("spec, name", OUT_OF_RANGE)
def test_an_out_of_range_parameter_is_refused_by_the_spec_parser(spec, name):
    value = exact(float(spec.rpartition("=")[2]))
    with pytest.raises(ProblemError, match=rf"parameter {name} must be .*, got {re.escape(value)}$") as info:
        get_problem(spec)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("spec", ["vehicle:dt=0", "vehicle:vx=0", "cartpole:dt=-0.05", "lq:vx=0"])
def test_solve_with_an_out_of_range_parameter_is_one_line_not_an_optimum(spec):
    name, _, value = spec.partition(":")[2].partition("=")
    one_error_line(solve(spec), f"parameter {name} must be", f"got {value}")


def test_a_huge_chain_is_refused_at_once_and_the_cap_is_a_real_chain():
    start = time.monotonic()
    one_error_line(run("problems", "chain:masses=1e9"), "parameter masses must be an integer")
    assert time.monotonic() - start < 10
    cap = get_problem("chain").params.ranges()["masses"].high
    assert 5 <= cap < 1e3
    assert get_problem(f"chain:masses={cap:g}").n_x == 6 * cap - 9  # the cap itself is allowed
    with pytest.raises(ProblemError, match="masses"):
        get_problem(f"chain:masses={cap + 1:g}")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e999"])
@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_non_finite_parameters_are_refused_for_every_problem(name, value):
    first = next(iter(get_problem(name).params.as_dict()))
    with pytest.raises(ProblemError, match=f"parameter {first} must be"):
        get_problem(f"{name}:{first}={value}")


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_every_parameter_of_every_problem_declares_a_range_its_default_is_in(name):
    params = get_problem(name).params
    ranges = params.ranges()
    assert set(ranges) == set(params.as_dict())
    for key, value in params.as_dict().items():
        assert ranges[key].contains(value), (key, value, ranges[key])
        below, above = ranges[key].low, ranges[key].high
        for bad in (below, above):  # a bound that is excluded is refused, one that is included kept
            if math.isfinite(bad) and not ranges[key].contains(bad):
                with pytest.raises(ProblemError, match=f"parameter {key} must be"):
                    get_problem(f"{name}:{key}={bad!r}")


@pytest.mark.parametrize(
    "spec, message",
    [
        ("quadrotor:thrust_min=25", "thrust_min < thrust_max"),
        ("cstr:F_min=100", "F_min < F_max"),
        ("cstr:Q_min=0", "Q_min < Q_max"),
        ("cstr:T_R_min=150", "T_R_min < T_R_max"),
    ],
)
def test_bounds_that_cross_are_refused(spec, message):
    with pytest.raises(ProblemError, match=message):
        get_problem(spec)


def test_params_built_directly_are_validated_too():
    from harness.problems import VehicleParams

    with pytest.raises(ProblemError, match=re.escape("parameter mass must be >= 1 and <= 1e+06, got -1")):
        VehicleParams(mass=-1)
    with pytest.raises(ProblemError, match="parameter mass must be a number"):
        VehicleParams(mass="heavy")


def test_a_stored_spec_out_of_range_is_refused_with_its_source():
    spec = {"name": "vehicle", "params": {"dt": 0.0}}
    with pytest.raises(ProblemError, match=r"dataset\.json: .*parameter dt must be >= 0.0001"):
        problem_from_stored(spec, source="dataset.json")


def ranged_problem() -> Problem:
    """A problem of a user's own whose parameter declares its range (loaded by import path)."""
    from harness.problems.base import param

    @dataclasses.dataclass(frozen=True)
    class RangedParams(Params):
        dt: float = param(0.1, gt=0, le=1)
        gain: float = param(2.0, ge=1, lt=10)

    class Ranged(Tiny):
        params_type = RangedParams

    return Ranged()


RANGED = "tests.test_trust_params:ranged_problem"


@pytest.mark.parametrize(
    "override, message",
    [
        ("dt=0", "parameter dt must be > 0 and <= 1, got 0"),
        ("dt=1.5", "parameter dt must be > 0 and <= 1, got 1.5"),
        ("gain=10", "parameter gain must be >= 1 and < 10, got 10"),
        ("gain=nan", "parameter gain must be finite and >= 1 and < 10, got nan"),
    ],
)
def test_an_imported_problem_has_its_declared_ranges_enforced(override, message):
    assert get_problem(f"{RANGED}:dt=1,gain=1").params.as_dict() == {"dt": 1.0, "gain": 1.0}
    one_error_line(run("problems", f"{RANGED}:{override}"), message)


def test_problems_json_lists_every_parameter_with_its_range():
    res = run("problems", "--json", "vehicle", RANGED)
    assert res.exit_code == 0, res.output
    vehicle, ranged = (strict_loads(line) for line in res.output.splitlines())
    assert vehicle["parameters"]["dt"] == {"value": 0.05, "range": ">= 0.0001 and <= 1"}
    assert ranged["parameters"]["gain"] == {"value": 2.0, "range": ">= 1 and < 10"}


@pytest.mark.parametrize(
    "plant, message",
    [
        ("vehicle:mass=-1", "parameter mass must be >= 1"),
        ("rk4:substeps=1000000000", "substeps must be"),
        ("rk4:substeps=2,dt=0", "parameter dt must be >= 0.0001"),
    ],
)
def test_plant_specs_reuse_the_parameter_ranges_and_cap_substeps(vehicle, plant, message):
    from harness.plants import PlantError, parse_plant

    start = time.monotonic()
    with pytest.raises(PlantError, match=message):
        parse_plant(plant, vehicle)
    assert time.monotonic() - start < 5


# -- problem classes that cannot be used ------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TinyParams(Params):
    dt: float = 0.1


class Tiny(Problem):
    """``x+ = x + dt u``, ``l = (x - r)^2 + 0.01 u^2``: the smallest well-formed problem."""

    name = "tiny"
    n_x, n_u = 1, 1
    state_names = ("x",)
    x0_low, x0_high = np.array([-1.0]), np.array([1.0])
    params_type = TinyParams

    @property
    def u_max(self):
        return np.array([1.0])

    def step(self, x, u, ops):
        return x + self.params.dt * u

    def utility(self, x_next, r, u, ops):
        (x,), (ref,), (a,) = ops.split(x_next), ops.split(r), ops.split(u)
        return (x - ref) ** 2 + 0.01 * a**2


class RaisesInInit(Tiny):
    def __init__(self, params=None):
        raise RuntimeError("no licence for this model")


class TooFewStateNames(Tiny):
    n_x = 2
    x0_low, x0_high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


class WrongControlUnits(Tiny):
    control_units = ("m", "s")


class WrongBox(Tiny):
    x0_low, x0_high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


class WrongBounds(Tiny):
    @property
    def u_max(self):
        return np.array([1.0, 2.0])


class NaNBox(Tiny):
    x0_low = np.array([np.nan])


@dataclasses.dataclass(frozen=True)
class NoDtParams(Params):
    gain: float = 1.0


class NoDt(Tiny):
    """A discrete problem whose parameters have no ``dt`` and that does not say its period."""

    params_type = NoDtParams

    def step(self, x, u, ops):
        return x + 0.1 * u


class WrongStep(Tiny):
    def step(self, x, u, ops):
        return ops.join([x[0] + u[0], x[0]])  # two states for a one-state problem


class StepRaises(Tiny):
    def step(self, x, u, ops):
        raise KeyError("state")


class VectorUtility(Tiny):
    def utility(self, x_next, r, u, ops):
        return ops.join([x_next[0] ** 2, u[0] ** 2])


class NumberAsSampler(Tiny):
    sampler_file = 5


class Unbounded(Tiny):
    """Unbounded control: ``describe`` holds -inf and +inf."""

    @property
    def u_max(self):
        return np.array([np.inf])


BROKEN = {
    "RaisesInInit": "no licence for this model",
    "TooFewStateNames": "state_names",
    "WrongControlUnits": "control_units",
    "WrongBox": "x0_low",
    "WrongBounds": "u_max",
    "NaNBox": "x0_low",
    "NoDt": "dt",
    "NumberAsSampler": "sampler_file must be a string",
    "WrongStep": "step",
    "StepRaises": "step",
    "VectorUtility": "utility",
}


@pytest.mark.parametrize("command", ["problems", "solve"])
@pytest.mark.parametrize("cls, message", BROKEN.items(), ids=BROKEN.keys())
def test_a_problem_class_that_cannot_be_used_is_one_line(cls, message, command):
    spec = f"tests.test_trust_params:{cls}"
    res = run("problems", spec) if command == "problems" else solve(spec, "0.5", "0.3")
    one_error_line(res, cls, message)


def test_a_well_formed_problem_class_solves(tmp_path):
    res = solve("tests.test_trust_params:Tiny", "0.5", "0.3,0.3", "--horizon", "2")
    assert res.exit_code == 0, (res.output, res.exception)
    assert strict_loads(res.output)[0]["verdict"] == "optimal"


@pytest.mark.parametrize(
    "source, message",
    [
        ("raise ZeroDivisionError('at import')", "ZeroDivisionError"),
        ("def broken(:\n    pass", "SyntaxError"),
        ("import no_such_module_anywhere", "no_such_module_anywhere"),
    ],
)
def test_a_problem_module_that_fails_to_import_is_one_line(tmp_path, monkeypatch, source, message):
    package = tmp_path / f"user_problems_{abs(hash(source))}"  # a fresh name: nothing cached
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "model.py").write_text(source + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    one_error_line(run("problems", f"{package.name}.model:Problem"), "cannot import problem", message)


@pytest.mark.parametrize(
    "problem, x0, ref, message",
    [
        ("vehicle", "0.5,0.02", "0.3", "x0 needs 4 values"),
        ("vehicle", X0 + ",1", "0.3", "x0 needs 4 values"),
        ("quadrotor", "0,0,0,1,0,0,0,0,0,0", "1,1", "ref must be references of 3 value(s)"),
        ("vehicle", X0, "0.3", "needs 3 reference values"),
    ],
)
def test_solve_with_a_wrong_length_x0_or_ref_is_one_line(problem, x0, ref, message):
    one_error_line(solve(problem, x0, ref, "--horizon", "3"), message)


# -- duplicate keys ---------------------------------------------------------------------------
def test_a_key_given_twice_in_a_problem_spec_is_refused():
    with pytest.raises(ProblemError, match="mass given twice"):
        get_problem("vehicle:mass=1,mass=2")
    with pytest.raises(ProblemError, match="mass given twice"):
        get_problem("vehicle:mass=1500, mass=1500")  # even with the same value
    one_error_line(solve("vehicle:mass=1,mass=2"), "mass given twice")
    one_error_line(run("problems", f"{RANGED}:gain=2,gain=3"), "gain given twice")


@pytest.mark.parametrize(
    "plant", ["vehicle:mass=1650,mass=1700", "rk4:substeps=2,substeps=3", "rk4:mu=1,mu=1"]
)
def test_a_key_given_twice_in_a_plant_spec_is_refused(vehicle, plant):
    from harness.plants import PlantError, parse_plant

    with pytest.raises(PlantError, match="given twice"):
        parse_plant(plant, vehicle)


def test_a_solver_option_given_twice_is_refused():
    res = solve("vehicle", X0, "0.3", "--solver-option", "tol=1e-8", "--solver-option", "tol=1e-9")
    one_error_line(res, "--solver-option", "tol given twice")


def test_a_threshold_given_twice_is_refused(tmp_path):
    res = run(
        "verify", "--policy", "zero", "--problem", "lq", "--out", tmp_path / "v",
        "--threshold", "mine=1", "--threshold", "mine=2",
    )  # fmt: skip
    one_error_line(res, "--threshold", "mine given twice")
    assert not (tmp_path / "v").exists()


def test_a_key_given_twice_in_a_budget_profile_reference_or_solver_policy_is_refused(lq):
    from harness.policies import load_policy

    from harness.checks.anytime import AnytimeError, budget_profile
    from harness.sampling import parse_reference

    with pytest.raises(AnytimeError, match="low given twice"):
        budget_profile("random:low=1,high=5,low=2", 10.0, 5)
    with pytest.raises(ProblemError, match="amplitude given twice"):
        parse_reference("sine:amplitude=1,period=5,amplitude=2")
    with pytest.raises(ProblemError, match="tol given twice"):
        load_policy("solver:ipopt,tol=1e-8,tol=1e-9", lq)


def test_a_key_given_twice_in_an_architecture_is_refused():
    from harness.policies.base import PolicyError
    from harness.policies.rmpc import parse_arch

    assert parse_arch("gru=8,head=8x2").hidden == 8
    with pytest.raises(PolicyError, match="gru given twice"):
        parse_arch("gru=8,head=8x2,gru=16")


# -- strict JSON --------------------------------------------------------------------------------
def test_problems_json_is_strict_json_for_unbounded_controls():
    res = run("problems", "--json", "tests.test_trust_params:Unbounded")
    assert res.exit_code == 0, (res.output, res.exception)
    row = strict_loads(res.output)
    assert row["u_min"] == [None] and row["u_max"] == [None]
    assert res.output.count("\n") == 1


def test_random_starts_on_an_unbounded_control_is_one_line():
    res = solve("tests.test_trust_params:Unbounded", "0.5", "0.3", "--random-starts", "2")
    one_error_line(res, "--random-starts", "unbounded control")


def test_problems_json_of_every_builtin_is_strict_json():
    res = run("problems", "--json")
    assert res.exit_code == 0, res.output
    assert [strict_loads(line)["name"] for line in res.output.splitlines()] == sorted(BUILTIN)


# -- the parameter surface, fuzzed ------------------------------------------------------------
HOSTILE = ["0", "-1", "1e-300", "1e300", "-1e300", "nan", "inf", "-inf", "1e999", "", "x", "0.5", "3", "21",
           "2.5", "1e9", "-273.15", "true"]  # fmt: skip


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_parameter_spec_is_a_problem_or_one_line_and_its_listing_is_strict_json(data):
    name = data.draw(st.sampled_from(sorted(BUILTIN)))
    keys = [*get_problem(name).params.as_dict(), "nosuch"]
    pairs = data.draw(st.lists(st.tuples(st.sampled_from(keys), st.sampled_from(HOSTILE)), max_size=3))
    spec = ",".join(f"{k}={v}" for k, v in pairs)
    res = run("problems", "--json", f"{name}:{spec}" if spec else name)
    if res.exit_code == 0:
        row = strict_loads(res.output)
        ranges = get_problem(name).params.ranges()
        for key, value in dict(pairs).items():  # every value kept is in its declared range
            assert ranges[key].contains(float(value)), (key, value)
            assert f"{row['parameters'][key]['value']:g}" == f"{float(value):g}"
        assert len({k for k, _ in pairs}) == len(pairs)  # never a key given twice
    else:
        one_error_line(res)


# -- physical ranges, exact values in messages, sane input magnitudes ---------------------------
NONSENSE = [
    ("vehicle:dt=1e6", "dt"),
    ("vehicle:dt=1e-320", "dt"),
    ("double_integrator:dt=1e-320", "dt"),
    ("vehicle:vx=1e-300", "vx"),
    ("vehicle:mass=1e12", "mass"),
    ("vehicle:mu=50", "mu"),
    ("lq:vx=1e-300", "vx"),
    ("cartpole:l=1e9", "l"),
    ("chain:m=1e-300", "m"),
    ("cstr:t_step=1e3", "t_step"),
    ("cstr:T_R_max=1e6", "T_R_max"),
    ("quadrotor:g=1e-300", "g"),
]


@pytest.mark.parametrize("spec, name", NONSENSE)
def test_physically_meaningless_parameters_are_refused(spec, name):
    one_error_line(
        solve(spec) if spec.startswith(("vehicle", "lq")) else run("problems", spec),
        f"parameter {name} must be",
    )


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_every_builtin_parameter_has_a_closed_range_with_both_ends(name):
    for key, bounds in get_problem(name).params.ranges().items():
        assert math.isfinite(bounds.low) and math.isfinite(bounds.high), (name, key, bounds)
        assert bounds.low_included and bounds.high_included, (name, key, bounds)
        assert bounds.contains(bounds.low) and bounds.contains(bounds.high), (name, key, bounds)
    get_problem(f"{name}:dt=1e-4" if name != "cstr" else "cstr:t_step=1e-4")  # a bound kept, not refused


def test_the_repository_specs_stay_valid():
    for spec in [
        "vehicle:mass=1650,mu=0.8",
        "lq:mass=1700",
        "lq:mass=1650,mu=0.8",
        "chain:masses=20",
        "double_integrator:u_max=0.01,v_max=0.1",
        "double_integrator:dt=0.2",
    ]:
        get_problem(spec)
    for name in BUILTIN:
        pb = get_problem(name)
        if pb.plant_perturbation:
            pb.with_params(**pb.plant_perturbation)


@pytest.mark.parametrize(
    "spec, shown",
    [
        ("chain:masses=3.0000001", "got 3.0000001"),
        ("vehicle:dt=1e-320", "got 1e-320"),
        ("quadrotor:thrust_min=20.0000001,thrust_max=20", "thrust_min = 20.0000001 and thrust_max = 20"),
    ],
)
def test_a_refused_value_is_shown_exactly_as_given(spec, shown):
    res = run("problems", spec)
    one_error_line(res, shown)
    assert f"{shown}\n" in res.output or res.output.rstrip().endswith(shown)


@pytest.mark.parametrize(
    "x0, ref, message",
    [
        ("0,0,0,0", "1e308", "reference value 1e+308 is beyond"),
        ("0,0,0,0", "0.3,-5e6", "reference value -5e+06 is beyond"),
        ("1e9,0,0,0", "0.3", "x0 value 1e+09 for y is beyond"),
        ("0,0,0,-1e300", "0.3", "x0 value -1e+300 for omega is beyond"),
    ],
)
def test_solve_refuses_an_absurd_x0_or_reference_before_solving(x0, ref, message):
    one_error_line(solve("lq", x0, ref), message)


def test_the_sane_magnitude_itself_is_accepted():
    lq = get_problem("lq")
    limit = INPUT_SCALE * max(1.0, abs(lq.ref_low), abs(lq.ref_high))
    lq.check_input([0, 0, 0, 0], [limit], 1)
    with pytest.raises(ProblemError, match="beyond the sane magnitude"):
        lq.check_input([0, 0, 0, 0], [limit * 1.01], 1)


def test_a_points_file_with_an_absurd_value_is_refused(tmp_path):
    from harness.dataset.points import read_points
    from harness.dataset.schema import DatasetError

    path = tmp_path / "points.jsonl"
    path.write_text('{"x0": [0, 0, 0, 0], "ref": [0.3]}\n{"x0": [0, 0, 0, 0], "ref": [1e308]}\n')
    with pytest.raises(DatasetError, match=r"points\.jsonl:2: reference value 1e\+308 is beyond"):
        read_points(path, get_problem("lq"), 1)
    res = run("solve", "--problem", "lq", "--input", path, "--json")
    assert res.exit_code != 0 and "reference value 1e+308 is beyond" in res.output
    assert "Invalid_Number" not in res.output


def test_a_nested_reference_is_the_horizon_by_n_r_layout():
    """``[[0.3]]`` is one reference of one value, the ``(R, n_r)`` layout stored points use."""
    lq = get_problem("lq")
    assert lq.check_input([0, 0, 0, 0], [[0.3]], 1)[1].shape == (1, 1)
    with pytest.raises(ProblemError, match="horizon 2 needs 2 reference values"):
        lq.check_input([0, 0, 0, 0], [[0.3]], 2)
    with pytest.raises(ProblemError, match="references of 1 value"):
        lq.check_input([0, 0, 0, 0], [[0.3, 0.4]], 1)
