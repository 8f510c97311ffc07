"""harness.stats: exact binomial bounds, sample counts, their Monte Carlo coverage, bootstrap intervals,
and the certificates and intervals they give verify's sections and ``harness verify --guarantee``."""

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import stats

from harness import verify
from harness.cli import main
from harness.simulation import closed_loop_cost
from harness.stats import (
    Guarantee,
    bootstrap_ci,
    certify,
    clopper_pearson_upper,
    exceedance,
    ratio_ci,
    samples_needed,
    samples_needed_at_share,
)
from tests.test_checks_policy import lq_arrays


@pytest.mark.parametrize("k, n, confidence", [(0, 10, 0.95), (3, 50, 0.9), (12, 200, 0.99), (49, 50, 0.95)])
def test_clopper_pearson_bound_equals_scipys_binomtest_exact_interval(k, n, confidence):
    expected = stats.binomtest(k, n, alternative="less").proportion_ci(confidence, method="exact").high
    assert clopper_pearson_upper(k, n, confidence) == pytest.approx(expected, rel=1e-12)


def test_clopper_pearson_bound_closed_forms_and_bad_counts():
    assert clopper_pearson_upper(0, 50) == pytest.approx(1 - 0.05 ** (1 / 50), rel=1e-12)  # rule of three
    assert clopper_pearson_upper(5, 5) == 1.0 and np.isnan(clopper_pearson_upper(0, 0))
    with pytest.raises(ValueError, match="0 <= k <= n"):
        clopper_pearson_upper(6, 5)


@pytest.mark.parametrize("mu, delta", [(0.05, 0.05), (0.01, 0.001), (0.2, 0.1), (0.5, 0.5)])
def test_samples_needed_with_zero_failures_is_the_closed_form(mu, delta):
    assert samples_needed(mu, delta) == math.ceil(math.log(delta) / math.log(1 - mu))


@pytest.mark.parametrize("mu, delta, k", [(0.05, 0.05, 0), (0.05, 0.05, 3), (0.1, 0.01, 7), (0.02, 0.1, 1)])
def test_samples_needed_is_the_smallest_n_that_certifies(mu, delta, k):
    n = samples_needed(mu, delta, k)
    assert clopper_pearson_upper(k, n, 1 - delta) <= mu < clopper_pearson_upper(k, n - 1, 1 - delta)


def test_samples_needed_at_the_observed_share_is_the_smallest_such_n():
    mu, delta, share = 0.05, 0.05, 0.02
    n = samples_needed_at_share(mu, delta, share)

    def certifies(m):
        return clopper_pearson_upper(math.ceil(share * m - 1e-12), m, 1 - delta) <= mu

    assert certifies(n) and not any(certifies(m) for m in range(1, n))
    assert samples_needed_at_share(mu, delta, 0.0) == samples_needed(mu, delta)
    assert samples_needed_at_share(mu, delta, 0.05) is None  # a share >= mu never certifies mu


def test_exceedance_bound_covers_the_true_probability_in_95_percent_of_trials():
    """2000 samples of n = 100 errors with P(error > eps) = 0.03: the bound at delta = 0.05 must cover."""
    rng, trials, p, n, eps = np.random.default_rng(11), 2000, 0.03, 100, 0.01
    errors = rng.uniform(0.0, eps, size=(trials, n)) + eps * (rng.uniform(size=(trials, n)) < p)
    bounds = np.array([exceedance(e, eps, 0.05)["upper"] for e in errors])
    coverage = np.mean(bounds >= p)
    assert coverage >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / trials)
    assert np.median(bounds) < 0.1  # an informative bound, not one that always says 1


def test_exceedance_counts_values_above_eps_and_nonfinite_ones():
    ex = exceedance(np.array([0.0, 0.01, 0.02, np.nan]), 0.01, 0.05)
    assert (ex["n"], ex["k"], ex["share"]) == (4, 2, 0.5)  # 0.01 is within tolerance, NaN is not
    assert ex["upper"] == clopper_pearson_upper(2, 4, 0.95)


def test_bca_interval_of_a_lognormal_mean_is_positive_and_covers_in_95_percent():
    rng, trials, sigma = np.random.default_rng(5), 300, 0.75
    truth = math.exp(sigma**2 / 2)
    cis = [bootstrap_ci(rng.lognormal(0.0, sigma, size=80), seed=t) for t in range(trials)]
    assert all(ci["method"] == "bca" and ci["low"] > 0 for ci in cis)
    coverage = np.mean([ci["low"] <= truth <= ci["high"] for ci in cis])
    assert coverage >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / trials)


def test_small_samples_fall_back_to_a_positive_lognormal_interval():
    """A 3-state case: a Student-t interval of [36, 50, 1040] would reach below zero."""
    values = np.array([36.0, 50.0, 1040.0])
    t_low = stats.t.interval(0.95, 2, loc=values.mean(), scale=stats.sem(values))[0]
    ci = bootstrap_ci(values)
    assert t_low < 0 < ci["low"] < values.mean() < ci["high"]
    assert (ci["n"], ci["method"]) == (3, "cox-lognormal")
    assert bootstrap_ci(np.full(4, 2.0))["method"] == "constant"
    assert bootstrap_ci(values, statistic=np.median)["low"] is None  # JSON null, not NaN


def test_ratio_ci_is_a_paired_bootstrap_of_the_ratio_of_means():
    rng = np.random.default_rng(2)
    mpc = rng.lognormal(size=60)
    ci = ratio_ci(1.1 * mpc * rng.lognormal(0.0, 0.01, size=60), mpc)
    assert ci["low"] < 1.1 < ci["high"] and ci["high"] - ci["low"] < 0.02  # pairing cancels the spread
    assert ratio_ci(mpc[:3], mpc[:3])["low"] is None


def test_certify_says_enough_or_how_many_samples():
    g = Guarantee(eps=0.01, mu=0.05, delta=0.05)
    enough = certify(np.zeros(100), g)
    assert enough["certified"] and enough["needed_at_share"] is None
    small = certify(np.zeros(20), g)
    assert not small["certified"] and small["needed_at_share"] == small["needed_zero_failures"] == 59


@pytest.mark.parametrize(
    "text, match",
    [("eps=0.01,mu=0.05", "eps=...,mu=...,delta="), ("eps=0.01,mu=1,delta=0.05", "0 < mu < 1"),
     ("eps=0,mu=0.1,delta=0.05", "eps > 0"), ("eps=a,mu=0.1,delta=0.05", "must be numbers")],
)  # fmt: skip
def test_bad_guarantee_is_refused(text, match):
    with pytest.raises(Exception, match=match):
        Guarantee.parse(text)


def run_policy_error(lq, tmp_path, samples, guarantee, policy="closed-form"):
    data = lq_arrays(lq, samples=samples)
    report = verify(policy, data, ["policy_error"], tmp_path, guarantee=guarantee, progress=False)
    return report.as_dict()["checks"]["policy_error"]


def test_guarantee_says_enough_for_a_large_sample_and_a_count_for_a_small_one(lq, tmp_path):
    text = "eps=0.01,mu=0.05,delta=0.05"
    large = run_policy_error(lq, tmp_path, 80, text)
    small = run_policy_error(lq, tmp_path, 12, text)
    assert all(row["guarantee"].startswith("enough") for row in large["summary"])
    assert all(r["guarantee"]["certified"] for r in large["horizons"])
    assert all(
        row["guarantee"].startswith("not enough") and "n=59" in row["guarantee"] for row in small["summary"]
    )
    assert all(r["guarantee"]["needed_zero_failures"] == 59 for r in small["horizons"])


#: the relative error's documented floor: its denominator is at least 5 % of the control's range
REL_FLOOR = 0.05
OFFSET = 0.05


def relative_error_mismatches(section: dict, data, offset: float) -> list[str]:
    """Brute force, sample by sample, of the documented relative error of a constant ``offset``:
    ``mean_j offset / max(|u0*_j|, REL_FLOOR * span_j)``, span_j the range of u0*_j over the dataset's
    samples and horizons. Returns the reported values that disagree (none when the check is right)."""
    u0 = {n: np.asarray(data.u[n])[:, 0] for n in data.horizons}
    every = np.concatenate(list(u0.values()))
    span = every.max(axis=0) - every.min(axis=0)
    wrong = [] if np.allclose(section["control_range"], span) else [f"span {section['control_range']}"]
    for row in section["horizons"]:
        rel = [
            np.mean([offset / max(abs(float(u[j])), REL_FLOOR * float(span[j])) for j in range(len(u))])
            for u in u0[row["N"]]
        ]
        want = {"rel_error_mean": float(np.mean(rel)), "rel_error_p95": float(np.percentile(rel, 95))}
        wrong += [f"N={row['N']} {key} = {row[key]:.6g}, brute force {v:.6g}" for key, v in want.items()
                  if not math.isclose(row[key], v, rel_tol=1e-9)]  # fmt: skip
    return wrong


def test_policy_error_reports_tail_relative_error_and_exceedance(lq, tmp_path):
    from tests.test_checks_policy import Offset

    data = lq_arrays(lq, samples=30)
    section = run_policy_error(lq, tmp_path, 30, None, policy=Offset(lq, OFFSET))
    span = np.array(section["control_range"])
    for row in section["horizons"]:
        e = OFFSET / span.mean()  # a constant offset: every sample's error is the same
        assert row["e"] == pytest.approx(e) and row["e_max"] == pytest.approx(e) == row["e_p99"]
        assert row["exceedance"]["k"] == (30 if e > 0.01 else 0)
    assert section["rel_floor"] == REL_FLOOR
    assert relative_error_mismatches(section, data, OFFSET) == []
    # the floor decides some samples and not others, so a check without it (or with it everywhere) differs
    u0 = np.abs(data.u[5][:, 0, 0])
    assert 0 < np.mean(u0 < REL_FLOOR * span[0]) < 1
    assert "n=30" in section["summary"][0]["e_95ci"]


@pytest.mark.parametrize(
    "wrong",
    [
        lambda u, pi, span: (np.abs(u - pi) / np.abs(u)).mean(axis=-1),  # no floor
        lambda u, pi, span: (np.abs(u - pi) / np.maximum(np.abs(u), span)).mean(axis=-1),  # the whole range
        lambda u, pi, span: (np.abs(u - pi) / (REL_FLOOR * span)).mean(axis=-1),  # the floor alone
    ],
    ids=["no-floor", "range-floor", "floor-only"],
)
def test_relative_error_brute_force_catches_a_wrong_formula(lq, tmp_path, monkeypatch, wrong):
    """Planted defect: the same brute-force comparison fails for a check whose formula is wrong."""
    from harness.checks import policy_error
    from tests.test_checks_policy import Offset

    monkeypatch.setattr(policy_error, "relative_errors", wrong)
    section = run_policy_error(lq, tmp_path, 30, None, policy=Offset(lq, OFFSET))
    assert relative_error_mismatches(section, lq_arrays(lq, samples=30), OFFSET)


def test_verify_cli_guarantee_bad_input_exits_2(tmp_path):
    result = CliRunner().invoke(
        main, ["verify", "--policy", "zero", "--problem", "lq", "--checks", "bounds", "--out", str(tmp_path),
               "--guarantee", "eps=0.01,mu=2,delta=0.05"],
    )  # fmt: skip
    assert result.exit_code == 2
    assert "0 < mu < 1" in result.output and len(result.output.strip().splitlines()) == 1


def cox_interval(values: np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """Cox's interval for a lognormal mean, from its formula with scipy's t quantile:
    ``exp(m + s^2/2 +- t_{n-1} sqrt(s^2/n + s^4/(2(n-1))))``, m and s^2 of ``log values``."""
    y = np.log(np.asarray(values, dtype=float))
    n, s2 = y.size, float(y.var(ddof=1))
    half = stats.t.ppf((1 + confidence) / 2, n - 1) * math.sqrt(s2 / n + s2**2 / (2 * (n - 1)))
    centre = float(y.mean()) + s2 / 2
    return math.exp(centre - half), math.exp(centre + half)


def closed_loop_interval_mismatches(lq, out) -> list[str]:
    """The closed-loop section's means and intervals against an independent computation: each
    state's L from the saved trajectories (float32: rel 1e-4), their mean and Cox's interval."""
    section = json.loads((out / "report.json").read_text())["checks"]["closed_loop"]
    saved, row, wrong = np.load(out / "closed_loop_trajectories.npz"), section["cycles"][0], []
    for who in ("policy", "mpc"):
        x, u = (saved[f"{a}_{who}"][0].astype(float) for a in "xu")
        costs = closed_loop_cost(lq, x, u, saved["r"].astype(float))
        want = {"mean": costs.mean(), "low": cox_interval(costs)[0], "high": cox_interval(costs)[1]}
        got = {"mean": row[f"L_{who}_mean"], "low": row[f"L_{who}_ci"][0], "high": row[f"L_{who}_ci"][1]}
        wrong += [f"L_{who} {k} = {got[k]}, expected {v:.6g}" for k, v in want.items()
                  if got[k] is None or not math.isclose(got[k], v, rel_tol=1e-4)]  # fmt: skip
    return wrong


def verify_three_states(out):
    return verify("zero", None, ["closed_loop"], out, problem="lq", cycles=[4], steps=30,
                  initial_states=3, seed=7, workers=1, progress=False)  # fmt: skip


def test_closed_loop_with_three_states_prints_positive_intervals_with_n(lq, tmp_path):
    """Regression of a reported `L_policy 364.3 [-1176, 1905]`: three states, zero policy (skewed L)."""
    report = verify_three_states(tmp_path)
    section = report.as_dict()["checks"]["closed_loop"]
    row = section["cycles"][0]
    assert row["n"] == 3 and row["ci_method"] == {"policy": "cox-lognormal", "mpc": "cox-lognormal"}
    assert closed_loop_interval_mismatches(lq, tmp_path) == []
    assert row["L_policy_ci"][0] > 0 and row["L_mpc_ci"][0] > 0
    summary = section["summary"][0]
    assert "n=3" in summary["L_policy_95ci"] and "n=3" in summary["L_mpc_95ci"]
    assert "n=3" in (tmp_path / "report.md").read_text()


def student_t(values, seed=0, **_):
    """The planted defect: the symmetric Student-t interval the regression above was about."""
    v = np.asarray(values, dtype=float)
    low, high = stats.t.interval(0.95, v.size - 1, loc=v.mean(), scale=stats.sem(v))
    return {"estimate": float(v.mean()), "low": float(low), "high": float(high), "n": v.size, "method": "t"}


def test_closed_loop_interval_check_fails_for_a_student_t_interval(lq, tmp_path, monkeypatch):
    """Planted defect: with the closed-loop check's interval swapped for Student-t, the same
    independent comparison finds the intervals wrong (and this t interval reaches below zero)."""
    from harness.checks import closed_loop

    monkeypatch.setattr(closed_loop, "bootstrap_ci", student_t)
    row = verify_three_states(tmp_path).as_dict()["checks"]["closed_loop"]["cycles"][0]
    assert closed_loop_interval_mismatches(lq, tmp_path)
    assert row["L_policy_ci"][0] < 0


#: measured on the trials below: Cox's interval at n = 3 covers a lognormal(0, 1.5) mean in 92.5 %
#: (nominal 95 %: an approximation at so few samples), Student-t in 71 % (its low end below zero in most)
SMALL_SAMPLE_COVERAGE = 0.89


def coverage_at_three_samples(interval=bootstrap_ci, trials: int = 2000, sigma: float = 1.5) -> float:
    """Monte Carlo coverage (seed 13) of ``interval`` for the mean of 3 lognormal(0, sigma) samples."""
    rng, truth = np.random.default_rng(13), math.exp(sigma**2 / 2)
    cis = [interval(rng.lognormal(0.0, sigma, size=3)) for _ in range(trials)]
    return float(np.mean([ci["low"] <= truth <= ci["high"] for ci in cis]))


def test_small_sample_interval_covers_a_skewed_mean_and_student_t_does_not():
    """The n < 10 fallback is judged by coverage, not by its formula; the planted Student-t fails it."""
    assert coverage_at_three_samples() >= SMALL_SAMPLE_COVERAGE
    assert coverage_at_three_samples(student_t) < SMALL_SAMPLE_COVERAGE


BAD_THRESHOLDS = [
    ("error_eps", 0.0, "error_eps must be > 0"),
    ("guarantee_delta", 1.0, "guarantee_delta must be in"),
]


@pytest.mark.parametrize("name, value, match", BAD_THRESHOLDS)
def test_bad_certificate_thresholds_are_refused_before_anything_runs(lq, tmp_path, name, value, match):
    from harness.checks import VerifyError

    with pytest.raises(VerifyError, match=match):
        verify(
            "closed-form", lq_arrays(lq, samples=4), ["policy_error"], tmp_path, {name: value}, progress=False
        )
