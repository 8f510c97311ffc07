"""``casadi:PATH``: a serialized CasADi Function from ``harness export --format casadi``.

The function maps one ``x0 (n_x,1)`` and ``ref (cycles*n_r,1)`` to all ``cycles`` controls;
a batch is evaluated with ``Function.map``. Fewer cycles are answered by padding the
references (the recurrence is causal, so earlier columns do not see the padding).
"""

from __future__ import annotations

from pathlib import Path

import casadi
import numpy as np

from harness.problems import Problem
from policies.base import PolicyError, check_inputs
from policies.export import pad_cycles, read_meta


class CasadiPolicy:
    def __init__(self, path: Path, problem: Problem | None = None) -> None:
        meta, self.problem = read_meta(path, problem)
        try:
            self.function = casadi.Function.load(str(path))
        except RuntimeError as err:
            raise PolicyError(f"{path} is not a loadable CasADi Function: {err}".splitlines()[0]) from None
        self.max_cycles = int(meta["cycles"])
        pb = self.problem
        expected = [(pb.n_x, 1), (self.max_cycles * pb.n_r, 1)]
        if self.function.n_in() != 2 or [self.function.size_in(i) for i in range(2)] != expected:
            raise PolicyError(
                f"{path}: function inputs do not match {path}.json (x0 {pb.n_x}, ref {expected[1]})"
            )
        self.name = f"casadi:{path}"
        self._maps: dict[int, casadi.Function] = {}  # batch size -> mapped function (built once)

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        batch, cycles = ref.shape[:2]
        full = pad_cycles(ref, self.max_cycles).reshape(batch, -1)
        if batch not in self._maps:
            self._maps[batch] = self.function.map(batch)
        u = np.array(self._maps[batch](x0.T, full.T)).T
        return u.reshape(batch, self.max_cycles, self.problem.n_u)[:, :cycles]


def load_casadi(path: str | Path, problem: Problem | None = None) -> CasadiPolicy:
    return CasadiPolicy(Path(path), problem)
