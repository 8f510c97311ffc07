"""The sampler: sample i depends only on (seed, i); the vehicle default and the other families."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harness.sampling import SamplerError, make_sampler, parse_reference


def test_shipped_vehicle_spec_is_the_default(vehicle):
    shipped = make_sampler(vehicle, "vehicle").sample(3, range(20))
    default = make_sampler(vehicle).sample(3, range(20))
    np.testing.assert_array_equal(shipped[0], default[0])
    np.testing.assert_array_equal(shipped[1], default[1])


def test_vehicle_default_ranges(vehicle):
    x0, ref = make_sampler(vehicle, "vehicle").sample(0, range(2000))
    assert x0.shape == (2000, 4) and ref.shape == (2000, 15, 1)
    low, high = np.array([-1.5, -0.15, -0.5, -0.3]), np.array([1.5, 0.15, 0.5, 0.3])
    assert np.all(x0 >= low) and np.all(x0 <= high)
    # the box is filled, not a corner of it
    assert np.all(x0.min(axis=0) < low + 0.05 * (high - low))
    assert np.all(x0.max(axis=0) > high - 0.05 * (high - low))
    # |A sin(.) + c| <= 1.5 + 0.5, and the extremes are reached
    assert np.abs(ref).max() <= 2.0 and np.abs(ref).max() > 1.8


def test_sine_reference_is_the_formula(vehicle):
    """r_i = A sin(2 pi i dt / T + p) + c: four parameters fit the 15 values exactly."""
    smp = make_sampler(
        vehicle,
        {"reference": {"family": "sine", "amplitude": 1.2, "period": 4.0, "phase": 0.3, "offset": -0.2}},
    )
    _, ref = smp.sample(0, [0])
    t = np.arange(1, 16) * vehicle.dt
    np.testing.assert_allclose(ref[0, :, 0], 1.2 * np.sin(2 * np.pi * t / 4.0 + 0.3) - 0.2, atol=1e-15)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), picks=st.lists(st.integers(0, 63), min_size=1, max_size=6))
def test_sample_depends_only_on_seed_and_index(seed, picks):
    from harness.problems import get_problem

    smp = make_sampler(get_problem("vehicle"))
    x_all, r_all = smp.sample(seed, range(64))
    x_sub, r_sub = smp.sample(seed, picks)
    np.testing.assert_array_equal(x_sub, x_all[picks])
    np.testing.assert_array_equal(r_sub, r_all[picks])


def test_seeds_differ(vehicle):
    smp = make_sampler(vehicle)
    assert not np.allclose(smp.sample(0, range(5))[0], smp.sample(1, range(5))[0])


def test_other_families(vehicle, tmp_path):
    lane = make_sampler(vehicle, "vehicle-lane-change", n_ref=40).sample(0, range(50))[1]
    assert np.abs(lane).max() <= 1.5 + 1e-12 and np.abs(lane).max() > 0.5
    iid = make_sampler(vehicle, {"reference": {"family": "uniform", "low": -1, "high": 1}}).sample(
        0, range(50)
    )
    assert np.all(np.abs(iid[1]) <= 1) and np.std(np.diff(iid[1][..., 0], axis=1)) > 0.3
    file = tmp_path / "refs.jsonl"
    file.write_text("\n".join(json.dumps([k + 0.01 * i for i in range(20)]) for k in range(3)) + "\n")
    from_file = make_sampler(vehicle, {"reference": {"family": "file", "path": str(file)}}).sample(
        0, range(30)
    )
    seq = from_file[1][..., 0]
    np.testing.assert_allclose(np.diff(seq, axis=1), 0.01, atol=1e-12)  # windows of the file's lines
    assert set(np.floor(seq[:, 0]).astype(int)) == {0, 1, 2}


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"reference": {"family": "zigzag"}}, "unknown reference family 'zigzag'"),
        ({"reference": {"family": "sine", "freq": 1}}, "has no parameter(s) freq"),
        ({"reference": {"family": "sine", "period": [3, 2]}}, "low 3.0 is above high 2.0"),
        ({"reference": {"family": "sine", "period": "x"}}, "must be a number"),
        ({"x0": {"low": [0, 0], "high": [1, 1]}}, "need 4 values"),
        ({"reference": {"family": "file"}}, "needs path"),
    ],
)
def test_bad_specs_are_refused(vehicle, spec, message):
    with pytest.raises(SamplerError) as err:
        make_sampler(vehicle, spec)
    assert message in str(err.value)


def test_bad_toml_and_missing_file(vehicle, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[reference\n")
    with pytest.raises(SamplerError, match="not valid TOML"):
        make_sampler(vehicle, bad)
    with pytest.raises(SamplerError, match="cannot read sampler spec"):
        make_sampler(vehicle, tmp_path / "missing.toml")
    bad.write_bytes(b"\x80")  # found by the CLI fuzz test: not UTF-8 was a traceback
    with pytest.raises(SamplerError, match="not UTF-8"):
        make_sampler(vehicle, bad)


@pytest.mark.parametrize(
    "text, message",
    [
        ('[x0]\nlow = "a"\n', "lists of numbers"),
        ("x0_low = [1]\n", "unknown key"),
        ('[reference]\nfamily = "uniform"\nlow = "a"\n', "must be a number"),
        ('[reference]\nfamily = "file"\npath = 3\n', "cannot read reference file"),
        ("x0 = 3\n", "must be tables"),
        ("[reference]\nfamily = [1]\n", "unknown reference family"),
    ],
)
def test_malformed_sampler_specs_are_sampler_errors(vehicle, tmp_path, text, message):
    spec = tmp_path / "s.toml"
    spec.write_text(text)
    with pytest.raises(SamplerError, match=message):
        make_sampler(vehicle, spec)


def test_parse_reference():
    r, params = parse_reference("sine:amplitude=1,period=5")
    assert params == {"amplitude": 1.0, "period": 5.0}
    assert math.isclose(float(r(1.25)), 1.0)
    with pytest.raises(SamplerError, match="unknown reference"):
        parse_reference("zigzag")


def reference_outside(problem, spec) -> list[str]:
    """What of ``problem``'s closed-loop reference its sampler ``spec`` never draws: another
    family, or a parameter outside the sampled range (a phase modulo 2 pi)."""
    import inspect

    from harness.sampling import FAMILIES

    family = problem.closed_loop_reference.partition(":")[0]
    drawn = make_sampler(problem, spec).reference
    if drawn.get("family", "sine") != family:
        return [f"family {family}, the sampler draws {drawn.get('family', 'sine')}"]
    _, given_values = parse_reference(problem.closed_loop_reference)
    signature = inspect.signature(FAMILIES[family][0]).parameters
    defaults = {k: p.default for k, p in signature.items() if k != "t"}
    ranges = {**FAMILIES[family][1], **{k: v for k, v in drawn.items() if k != "family"}}
    out = []
    for name, value in {**defaults, **given_values}.items():
        low, high = (ranges[name], ranges[name]) if np.isscalar(ranges[name]) else ranges[name]
        if name == "phase" and high - low >= 2 * math.pi:
            continue
        if not low - 1e-12 <= value <= high + 1e-12:
            out.append(f"{name} = {value} outside [{low}, {high}]")
    return out


@pytest.mark.parametrize("name", ["vehicle", "double_integrator", "cartpole", "cstr", "chain", "quadrotor"])
def test_the_closed_loop_reference_is_one_the_default_sampler_draws(name):
    """A policy trained on the default sampler is judged in closed loop on references it was trained
    on (a double integrator trained on set-points alone tracked verify's sine past its speed limit)."""
    from harness.problems import get_problem

    pb = get_problem(name)
    assert reference_outside(pb, None) == []
    # positive control: the set-points the double integrator's sampler used to draw
    planted = {"reference": {"family": "constant", "value": [-3.0, 3.0]}}
    wrong = {"reference": {"family": "sine", "amplitude": [0.0, 0.1]}}
    assert reference_outside(get_problem("double_integrator"), planted) == [
        "family sine, the sampler draws constant"
    ]
    assert reference_outside(get_problem("double_integrator"), wrong)[0].startswith("amplitude = 2.0 outside")
