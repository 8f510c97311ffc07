"""Intervals and probabilistic certificates for verify's sections, all from :mod:`scipy.stats`.

* :func:`clopper_pearson_upper`: the exact one-sided upper bound on a binomial probability.
* :func:`exceedance`: the share of samples above a tolerance ``eps`` and that bound at 1 - delta
  (Hertneck et al. 2018: from i.i.d. samples, ``P(error > eps) <= bound`` with confidence 1 - delta).
* :func:`samples_needed`, :func:`certify`: whether a sample certifies ``P(error > eps) <= mu`` at
  confidence 1 - delta and, if not, the smallest sample size that would (:func:`samples_needed`
  documents what is computed).
* :func:`bootstrap_ci`, :func:`ratio_ci`: intervals for positive, skewed quantities (closed-loop
  costs, errors, training curves) by bootstrap BCa; a symmetric Student-t interval only where it stays
  inside the samples' range, as a bootstrap's does (so never below zero for a positive quantity).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import stats

from harness.errors import VerifyError
from harness.thresholds import Threshold

#: below this many samples BCa is unreliable (and scipy's jackknife may degenerate): the fallback is used
MIN_BOOTSTRAP = 10
#: above this many samples the mean's interval is Student-t (the CLT regime; BCa's jackknife is O(n^2))
MAX_BOOTSTRAP = 5000
BOOTSTRAP_RESAMPLES = 2000
GUARANTEE_DELTA = Threshold(
    "guarantee_delta",
    0.05,
    "Certificates: exceedance upper bounds hold with confidence 1 - this.",
    low=0,
    high=1,
    exclusive=True,
)
#: the most samples a ``--guarantee`` may need to be certified with no failure: a smaller mu is
#: refused up front (mu = 1e-300 needs 3e300, which no run draws and no bound computes)
MAX_CERTIFICATE_SAMPLES = 10**12


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """Exact one-sided upper confidence bound on a binomial probability after ``k`` of ``n`` trials
    (1 when k = n, NaN when n = 0): the largest p that ``k`` or fewer successes still allow."""
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k = {k}, n = {n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return float("nan")
    return 1.0 if k == n else float(stats.beta.ppf(confidence, k + 1, n - k))


def _check_mu_delta(mu: float, delta: float) -> None:
    if not (0 < mu < 1 and 0 < delta < 1):
        raise ValueError(f"need 0 < mu < 1 and 0 < delta < 1, got mu = {mu}, delta = {delta}")


def samples_needed(mu: float, delta: float, failures_allowed: int = 0) -> int:
    """The smallest n whose Clopper-Pearson upper bound at confidence 1 - delta after
    ``failures_allowed`` failures in n is <= mu; for 0 failures, ``ceil(ln delta / ln(1 - mu))``.

    The bound falls strictly with n for a fixed failure count, so bisection finds the smallest n.
    """
    _check_mu_delta(mu, delta)
    if failures_allowed < 0:
        raise ValueError(f"failures_allowed must be >= 0, got {failures_allowed}")

    def ok(n: int) -> bool:
        return clopper_pearson_upper(failures_allowed, n, 1 - delta) <= mu

    lo, hi = failures_allowed, max(failures_allowed + 1, 1)  # ok(lo) is False: k = n gives bound 1
    while not ok(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def samples_needed_at_share(mu: float, delta: float, share: float, max_rounds: int = 200) -> int | None:
    """The smallest n that certifies ``mu`` at confidence 1 - delta if ``ceil(share * n)`` of n samples
    fail (the observed failure share kept); None when share >= mu or no fixed point in ``max_rounds``.

    Iterates ``n <- samples_needed(mu, delta, ceil(share * n))`` from n = samples_needed(mu, delta, 0):
    every valid n is >= each iterate, so the fixed point is the smallest valid n.
    """
    _check_mu_delta(mu, delta)
    if share >= mu:
        return None
    n = samples_needed(mu, delta, 0)
    for _ in range(max_rounds):
        k = math.ceil(share * n - 1e-12)
        nxt = samples_needed(mu, delta, k)
        if nxt == n:
            return n
        n = nxt
    return None


def _failures(values: np.ndarray, eps: float) -> tuple[int, int]:
    v = np.asarray(values, dtype=float).reshape(-1)
    return v.size, int(np.sum(~(v <= eps)))  # NaN counts as a failure


def exceedance(values: np.ndarray, eps: float, delta: float) -> dict[str, Any]:
    """``n``, ``k`` = samples with value > eps (non-finite counts), ``share`` = k/n and ``upper``, its
    one-sided Clopper-Pearson bound at confidence 1 - delta: P(value > eps) <= upper for i.i.d. samples."""
    n, k = _failures(values, eps)
    return {
        "eps": float(eps),
        "n": n,
        "k": k,
        "share": k / n if n else float("nan"),
        "upper": clopper_pearson_upper(k, n, 1 - delta),
        "confidence": 1 - delta,
    }


@dataclasses.dataclass(frozen=True)
class Guarantee:
    """A requested certificate: P(error > eps) <= mu with confidence 1 - delta (``--guarantee``)."""

    eps: float
    mu: float
    delta: float

    def __post_init__(self) -> None:
        numbers = [v for v in (self.eps, self.mu, self.delta) if not isinstance(v, bool)]
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers) or len(numbers) < 3:
            raise VerifyError(
                f"--guarantee needs finite numbers, got eps={self.eps}, mu={self.mu}, delta={self.delta}"
            )
        if not (self.eps > 0 and 0 < self.mu < 1 and 0 < self.delta < 1):
            raise VerifyError(
                f"--guarantee needs eps > 0, 0 < mu < 1, 0 < delta < 1, got eps={self.eps:g}, "
                f"mu={self.mu:g}, delta={self.delta:g}"
            )
        needed = math.log(self.delta) / math.log1p(-self.mu)  # samples_needed(mu, delta), unrounded
        if needed > MAX_CERTIFICATE_SAMPLES:
            raise VerifyError(
                f"--guarantee mu={self.mu:g}, delta={self.delta:g} needs {needed:.3g} samples even with no "
                f"failure, more than {MAX_CERTIFICATE_SAMPLES:.0e}: no run can certify it; use a larger mu"
            )

    @classmethod
    def parse(cls, text: str) -> Guarantee:
        """``"eps=0.01,mu=0.05,delta=0.05"`` (all three keys once, any order)."""
        pairs = [p.partition("=")[::2] for p in text.replace(" ", "").split(",") if p]
        parts = dict(pairs)
        if set(parts) != {"eps", "mu", "delta"} or len(pairs) != 3:
            raise VerifyError(f"--guarantee must be eps=...,mu=...,delta=..., each once, got {text!r}")
        try:
            values = {key: float(value) for key, value in parts.items()}
        except ValueError:
            raise VerifyError(f"--guarantee values must be numbers, got {text!r}") from None
        return cls(**values)


def certify(values: np.ndarray, guarantee: Guarantee, eps: float | None = None) -> dict[str, Any]:
    """Whether ``values`` certify P(value > eps) <= mu at confidence 1 - delta, and if not the samples
    needed: ``needed_at_share`` (keeping the observed failure share; None if it is >= mu) and
    ``needed_zero_failures``. ``eps`` replaces the guarantee's own (a check with its own tolerance)."""
    g = guarantee if eps is None else dataclasses.replace(guarantee, eps=max(eps, math.ulp(0.0)))
    n, k = _failures(values, g.eps)
    upper = clopper_pearson_upper(k, n, 1 - g.delta)
    certified = bool(n and upper <= g.mu)
    share = k / n if n else 0.0
    return {
        **dataclasses.asdict(g),
        "n": n,
        "k": k,
        "upper": upper,
        "certified": certified,
        "needed_at_share": None if certified else samples_needed_at_share(g.mu, g.delta, share),
        "needed_zero_failures": samples_needed(g.mu, g.delta, 0),
    }


def certificate_text(result: dict[str, Any]) -> str:
    """One table cell: "enough (n=.., k=..)" or how many samples are needed."""
    n, k = result["n"], result["k"]
    if result["certified"]:
        return f"enough: ub {result['upper']:.3g} <= {result['mu']:g} (n={n}, k={k})"
    at_share = result["needed_at_share"]
    need = f"need n={at_share} at this share" if at_share is not None else "share >= mu: no n suffices"
    return (
        f"not enough: ub {result['upper']:.3g} > {result['mu']:g} (n={n}, k={k}); {need}, "
        f"n={result['needed_zero_failures']} with 0 failures"
    )


def _interval(estimate: float, low: float, high: float, n: int, method: str) -> dict[str, Any]:
    """An interval as report.json keeps it: a bound that does not exist is None (JSON null), not NaN."""
    bounds = [float(x) if math.isfinite(x) else None for x in (low, high)]
    return {"estimate": float(estimate), "low": bounds[0], "high": bounds[1], "n": int(n), "method": method}


def _small_sample_mean(v: np.ndarray, confidence: float, seed: int) -> dict[str, Any]:
    """Fewer than MIN_BOOTSTRAP samples: Cox's interval for a lognormal mean when all are positive
    (``exp(m + s^2/2 +- t sqrt(s^2/n + s^4/(2(n-1))))`` on ``log v``: positive, skewed like the data),
    else :func:`_student_t_in_range`."""
    n = v.size
    if np.all(v > 0):
        t = stats.t.ppf(0.5 + confidence / 2, df=n - 1)
        y = np.log(v)
        m, s2 = y.mean(), y.var(ddof=1)
        half = t * math.sqrt(s2 / n + s2**2 / (2 * (n - 1)))
        centre = m + s2 / 2
        return _interval(v.mean(), math.exp(centre - half), math.exp(centre + half), n, "cox-lognormal")
    return _student_t_in_range(v, confidence, seed)


def _student_t_in_range(v: np.ndarray, confidence: float, seed: int) -> dict[str, Any]:
    """The mean's Student-t interval while it stays inside ``[min(v), max(v)]``; else the percentile
    bootstrap, which never leaves it: a symmetric interval reaching past the samples (below zero for
    errors or costs) is a skewed sample the t approximation does not fit."""
    n, estimate = v.size, float(v.mean())
    lo, hi = stats.t.interval(confidence, df=n - 1, loc=estimate, scale=stats.sem(v))
    if v.min() <= lo and hi <= v.max():
        return _interval(estimate, lo, hi, n, "student-t")
    return _bootstrap((v,), np.mean, estimate, n, confidence, seed, "percentile")


def bootstrap_ci(
    values: np.ndarray,
    statistic: Callable[..., Any] = np.mean,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Two-sided interval of ``statistic`` of ``values``: ``estimate``, ``low``, ``high``, ``n``, ``method``.

    BCa bootstrap (``scipy.stats.bootstrap``) for MIN_BOOTSTRAP <= n <= MAX_BOOTSTRAP. Fallbacks,
    named in ``method``: n = 0 -> NaN ("no samples"); no spread -> zero width ("constant"); for the
    mean, n < MIN_BOOTSTRAP -> :func:`_small_sample_mean`, n > MAX_BOOTSTRAP -> Student-t inside the
    samples' range, else the percentile bootstrap (:func:`_student_t_in_range`); another statistic
    with n < MIN_BOOTSTRAP -> NaN ("too few samples"). Every interval but Cox's lies in the samples' range.
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    n = v.size
    if n == 0:
        return _interval(math.nan, math.nan, math.nan, 0, "no samples")
    estimate = float(statistic(v))
    if np.ptp(v) == 0:
        return _interval(estimate, estimate, estimate, n, "constant")
    is_mean = statistic is np.mean
    if n < MIN_BOOTSTRAP:
        if is_mean and n >= 2:
            return _small_sample_mean(v, confidence, seed)
        return _interval(estimate, math.nan, math.nan, n, "too few samples")
    if n > MAX_BOOTSTRAP and is_mean:
        return _student_t_in_range(v, confidence, seed)
    return _bootstrap((v,), lambda x, axis=-1: statistic(x, axis=axis), estimate, n, confidence, seed)


def _bootstrap(
    data: tuple[np.ndarray, ...],
    statistic: Callable[..., Any],
    estimate: float,
    n: int,
    confidence: float,
    seed: int,
    method: str = "BCa",
) -> dict[str, Any]:
    """``scipy.stats.bootstrap`` by ``method`` (BCa, or percentile: no O(n^2) jackknife), resampled
    in batches of at most ~1e7 values."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a degenerate jackknife gives NaN, handled below
        res = stats.bootstrap(
            data, statistic, paired=len(data) > 1, vectorized=True, confidence_level=confidence,
            n_resamples=BOOTSTRAP_RESAMPLES, batch=max(1, 10**7 // n), method=method,
            random_state=np.random.default_rng(seed),
        )  # fmt: skip
    lo, hi = res.confidence_interval
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return _interval(estimate, math.nan, math.nan, n, "bootstrap degenerate")
    return _interval(estimate, lo, hi, n, method.lower())


def ratio_ci(
    numerator: np.ndarray, denominator: np.ndarray, confidence: float = 0.95, seed: int = 0
) -> dict[str, Any]:
    """Interval of ``mean(numerator) / mean(denominator)`` by a paired BCa bootstrap (pairs kept: one
    initial state gives both costs); fewer than MIN_BOOTSTRAP finite pairs -> NaN ("too few samples")."""
    a, b = (np.asarray(x, dtype=float).reshape(-1) for x in (numerator, denominator))
    if a.shape != b.shape:
        raise ValueError(f"ratio_ci needs paired samples, got {a.size} and {b.size}")
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep], b[keep]
    n = a.size
    estimate = a.mean() / b.mean() if n and b.mean() != 0 else math.nan
    if n < MIN_BOOTSTRAP or not math.isfinite(estimate):
        return _interval(
            estimate, math.nan, math.nan, n, "too few samples" if n < MIN_BOOTSTRAP else "undefined"
        )
    if np.ptp(a / np.where(b == 0, np.nan, b)) == 0:
        return _interval(estimate, estimate, estimate, n, "constant")

    def ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean(x, axis=axis) / np.mean(y, axis=axis)

    return _bootstrap((a, b), ratio, estimate, n, confidence, seed)


def interval_text(ci: dict[str, Any]) -> str:
    """``[low, high] n=K`` (plus the method when it is a fallback) for a table cell."""
    if ci["low"] is None or ci["high"] is None:
        return f"n/a ({ci['method']}) n={ci['n']}"
    tag = "" if ci["method"] == "bca" else f" ({ci['method']})"
    return f"[{ci['low']:.4g}, {ci['high']:.4g}] n={ci['n']}{tag}"


def guarantee_description(guarantee: dict | None) -> str:
    """The ``--guarantee`` sentence of a section's description ('' without one)."""
    if guarantee is None:
        return ""
    return (
        f" Guarantee: do the samples certify P(value > {guarantee['eps']:g}) <= {guarantee['mu']:g} at "
        f"confidence {1 - guarantee['delta']:g}? If not, n needed keeping the observed failure share "
        "(smallest n with Clopper-Pearson bound <= mu at ceil(share n) failures) and with 0 failures "
        "(ceil(ln delta / ln(1 - mu)))."
    )
