"""Seeded distributions of ``(x0, r_1..r_R)`` and reference trajectories ``r(t)``.

A reference *family* is a time function with parameters (``sine``: ``A sin(2 pi t / T
+ p) + c``); the sampler draws its parameters uniformly from ranges and evaluates
``r_i = r(i dt)`` for i = 1..R, so ``r_i`` is the reference for state ``x_i``. A fixed
trajectory for closed-loop runs uses the same functions with fixed parameters
(``sine:amplitude=1,period=5``). Sample ``i`` depends only on ``(seed, i)``.

Spec (a dict, or a TOML file as the shipped ``harness/samplers/vehicle.toml``)::

    [x0]                       # uniform box; defaults to the problem's
    low = [-1.5, -0.15, -0.5, -0.3]
    high = [1.5, 0.15, 0.5, 0.3]
    [reference]
    family = "sine"            # sine | lane-change | constant | uniform | file
    amplitude = [0.0, 1.5]     # [lo, hi] is drawn uniformly, a number is fixed
    period = [2.0, 8.0]
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.io import InputError, read_text, shipped_file
from harness.problems import Problem, ProblemError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


class SamplerError(ProblemError):
    """A sampler or reference spec that cannot be used."""


def sine(t: np.ndarray, amplitude: float = 1.0, period: float = 5.0, phase: float = 0.0, offset: float = 0.0):
    return amplitude * np.sin(2 * np.pi * t / period + phase) + offset


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def lane_change(
    t: np.ndarray, width: float = 3.5, start: float = 1.0, length: float = 2.0, hold: float = 2.0
) -> np.ndarray:
    """Double lane change: move ``width`` over ``length`` s from ``start``, hold, move back."""
    return width * (_smoothstep((t - start) / length) - _smoothstep((t - start - length - hold) / length))


def constant(t: np.ndarray, value: float = 0.0) -> np.ndarray:
    # broadcast, not full_like: a batch draws one value per row, shape (n, 1) against t (1, n_ref)
    return np.asarray(value, dtype=float) + np.zeros_like(np.asarray(t, dtype=float))


#: family -> (time function, default parameter ranges for sampling)
FAMILIES: dict[str, tuple[Callable[..., np.ndarray], dict[str, Any]]] = {
    "sine": (
        sine,
        {"amplitude": [0.0, 1.5], "period": [2.0, 8.0], "phase": [0.0, 2 * math.pi], "offset": [-0.5, 0.5]},
    ),
    "lane-change": (
        lane_change,
        {"width": [-1.5, 1.5], "start": [-1.0, 1.0], "length": [0.5, 2.0], "hold": [0.0, 2.0]},
    ),
    "constant": (constant, {"value": [-1.5, 1.5]}),
}
#: families that are not time functions: i.i.d. values and sequences from a user's file
OTHER_FAMILIES = {"uniform": {"low": -1.5, "high": 1.5}, "file": {"path": None}}


def _number(value: Any, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SamplerError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise SamplerError(f"{name} must be finite, got {value!r}")
    return out


def _range(value: Any, name: str) -> tuple[float, float]:
    """A fixed number or a ``[lo, hi]`` range as ``(lo, hi)``."""
    if isinstance(value, (list, tuple)):
        if len(value) != 2:
            raise SamplerError(f"{name} must be a number or [low, high], got {value!r}")
        lo, hi = _number(value[0], name), _number(value[1], name)
        if hi < lo:
            raise SamplerError(f"{name}: low {lo} is above high {hi}")
        return lo, hi
    x = _number(value, name)
    return x, x


@dataclass(frozen=True)
class Sampler:
    """Draws ``(x0, ref)`` for a problem; ``spec`` is JSON-able and stored in manifests."""

    problem: Problem
    spec: dict[str, Any]
    n_ref: int

    def __post_init__(self) -> None:
        self._validate()

    def _validate(self) -> None:
        if not isinstance(self.spec, dict):
            raise SamplerError(f"a sampler spec is a table, got {type(self.spec).__name__}")
        unknown = sorted(set(self.spec) - {"x0", "reference"})
        if unknown:
            raise SamplerError(f"sampler spec has unknown key(s) {', '.join(unknown)}; known: x0, reference")
        x0, reference = self.spec.get("x0", {}), self.spec.get("reference", {})
        if not isinstance(x0, dict) or not isinstance(reference, dict):
            raise SamplerError("sampler spec: [x0] and [reference] must be tables")
        if set(x0) - {"low", "high"}:
            raise SamplerError(f"[x0] takes low and high, got {', '.join(sorted(x0))}")
        try:
            low = np.asarray(x0.get("low", self.problem.x0_low), dtype=float)
            high = np.asarray(x0.get("high", self.problem.x0_high), dtype=float)
        except (TypeError, ValueError):
            raise SamplerError("x0 low/high must be lists of numbers") from None
        if low.shape != (self.problem.n_x,) or high.shape != (self.problem.n_x,):
            raise SamplerError(f"x0 low/high need {self.problem.n_x} values each")
        if np.any(high < low) or not np.all(np.isfinite(low) & np.isfinite(high)):
            raise SamplerError("x0 box needs finite low <= high")
        family = self.reference.get("family", "sine")
        if not isinstance(family, str) or (family not in FAMILIES and family not in OTHER_FAMILIES):
            known = ", ".join([*FAMILIES, *OTHER_FAMILIES])
            raise SamplerError(f"unknown reference family {family!r}; known: {known}")
        known_keys = set(FAMILIES[family][1] if family in FAMILIES else OTHER_FAMILIES[family]) | {"family"}
        unknown = sorted(set(self.reference) - known_keys)
        if unknown:
            raise SamplerError(f"reference family {family!r} has no parameter(s) {', '.join(unknown)}")
        if family == "file":
            self._file_sequences()
        elif family in FAMILIES:
            for name, value in self._params().items():
                _range(value, f"reference.{name}")
        else:  # uniform
            params = {**OTHER_FAMILIES["uniform"], **self.reference}
            _range([params["low"], params["high"]], "reference low/high")

    @property
    def reference(self) -> dict[str, Any]:
        return dict(self.spec.get("reference", {"family": "sine"}))

    @property
    def x0_box(self) -> tuple[np.ndarray, np.ndarray]:
        x0 = self.spec.get("x0", {})
        return (
            np.asarray(x0.get("low", self.problem.x0_low), dtype=float),
            np.asarray(x0.get("high", self.problem.x0_high), dtype=float),
        )

    def _params(self) -> dict[str, Any]:
        family = self.reference.get("family", "sine")
        return {**FAMILIES[family][1], **{k: v for k, v in self.reference.items() if k != "family"}}

    def _file_sequences(self) -> list[np.ndarray]:
        path = self.reference.get("path")
        if not path:
            raise SamplerError("reference family 'file' needs path = FILE (JSON Lines of reference lists)")
        try:
            lines = [ln for ln in read_text(Path(path)).splitlines() if ln.strip()]
            seqs = [np.asarray(json.loads(ln), dtype=float).reshape(-1) for ln in lines]
        except (InputError, ValueError, TypeError, RecursionError) as err:
            raise SamplerError(f"cannot read reference file {path}: {err}") from None
        if not seqs or min(len(s) for s in seqs) < self.n_ref:
            raise SamplerError(f"reference file {path} needs sequences of at least {self.n_ref} values")
        return seqs

    def draw(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points from ``rng``: ``x0 (n, n_x)``, ``ref (n, n_ref, n_r)``."""
        low, high = self.x0_box
        x0 = rng.uniform(low, high, size=(n, self.problem.n_x))
        family = self.reference.get("family", "sine")
        if family == "uniform":
            params = {**OTHER_FAMILIES["uniform"], **self.reference}
            ref = rng.uniform(params["low"], params["high"], size=(n, self.n_ref * self.problem.n_r))
        elif family == "file":
            seqs = self._file_sequences()
            rows = []
            for k in rng.integers(len(seqs), size=n):
                start = rng.integers(len(seqs[k]) - self.n_ref + 1)
                rows.append(seqs[k][start : start + self.n_ref])
            ref = np.stack(rows)
        else:
            fn = FAMILIES[family][0]
            # each reference component draws its own parameters from the same ranges
            n_r = self.problem.n_r
            size, t = (n, 1), np.arange(1, self.n_ref + 1) * self.problem.dt
            if n_r > 1:
                size, t = (n, 1, n_r), t[:, None]
            drawn = {}
            for name, value in self._params().items():
                lo, hi = _range(value, name)
                drawn[name] = rng.uniform(lo, hi, size=size)
            ref = fn(t[None], **drawn)
        return x0, ref.reshape(n, self.n_ref, self.problem.n_r)

    def sample(self, seed: int, indices: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Samples ``indices``; sample ``i`` is drawn from ``default_rng([seed, i])`` alone."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
            raise SamplerError(f"seed must be an integer in 0..2**63-1, got {seed!r}")
        pairs = [self.draw(np.random.default_rng([int(seed), int(i)]), 1) for i in indices]
        if not pairs:
            return np.zeros((0, self.problem.n_x)), np.zeros((0, self.n_ref, self.problem.n_r))
        return np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])


#: the sampler files shipped with the package (``Problem.sampler_file`` names one; ``--sampler NAME``)
SAMPLERS = Path(__file__).resolve().parent / "samplers"


def shipped_samplers() -> list[str]:
    return sorted(p.stem for p in SAMPLERS.glob("*.toml"))


def sampler_path(source: str | Path) -> Path:
    """``source`` as a file: a path, or a shipped sampler's name (:func:`~harness.io.shipped_file`)."""
    return shipped_file(source, SAMPLERS)


def default_spec(problem: Problem | None) -> dict[str, Any]:
    """The problem's default sampler: its shipped file, or the built-in sine default."""
    if problem is None or problem.sampler_file is None:
        return {"reference": {"family": "sine"}}
    return load_spec(SAMPLERS / problem.sampler_file)


def load_spec(source: str | Path | dict | None, problem: Problem | None = None) -> dict[str, Any]:
    """A sampler spec from a TOML file or a shipped sampler's name, a dict, or ``None``
    (``problem``'s default)."""
    if source is None:
        return default_spec(problem)
    if isinstance(source, dict):
        return source
    try:
        return tomllib.loads(read_text(sampler_path(source)))
    except InputError as err:
        raise SamplerError(f"cannot read sampler spec {source}: {str(err).rpartition(': ')[2]}") from None
    except (tomllib.TOMLDecodeError, RecursionError) as err:
        raise SamplerError(f"sampler spec {source} is not valid TOML: {err}") from None


def make_sampler(problem: Problem, spec: str | Path | dict | None = None, n_ref: int = 15) -> Sampler:
    return Sampler(problem, load_spec(spec, problem), n_ref)


def parse_reference(text: str, n_r: int = 1) -> tuple[Callable[[np.ndarray], np.ndarray], dict[str, float]]:
    """``"sine:amplitude=1,period=5"`` -> ``(r(t), params)`` for closed-loop runs; with
    ``n_r > 1`` every reference component follows the same ``r(t)``, shape ``(T, n_r)``."""
    from harness.problems import parse_overrides

    family, _, rest = text.partition(":")
    if family not in FAMILIES:
        raise SamplerError(f"unknown reference {family!r}; known: {', '.join(FAMILIES)}")
    fn, defaults = FAMILIES[family]
    params = parse_overrides(rest)
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise SamplerError(f"reference {family!r} has no parameter(s) {', '.join(unknown)}")
    values = {k: _number(v, f"{family}.{k}") for k, v in params.items()}
    if n_r == 1:
        return (lambda t: fn(np.asarray(t, dtype=float), **values)), values
    return (lambda t: np.repeat(fn(np.asarray(t, dtype=float), **values)[..., None], n_r, -1)), values
