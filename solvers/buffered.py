"""A CasADi Function evaluated in place: the per-call cost of small functions is the conversion.

``Function.__call__`` converts every argument and result to and from ``DM``; for the
functions called once per solve (a rollout, a certificate's gradient) that costs more than
the evaluation. ``Function.buffer`` evaluates into preallocated numpy arrays instead.
"""

from __future__ import annotations

import casadi
import numpy as np


class Buffered:
    """A CasADi Function evaluated in place (``Function.buffer``): no DM conversion per call.

    Arguments and results are numpy arrays of the transposed shape (CasADi is column-major):
    an ``(n_u, N)`` argument is a C-contiguous ``(N, n_u)`` array.
    """

    def __init__(self, fn: casadi.Function) -> None:
        self.fn = fn  # the buffer points into it
        self._buffer, self._eval = fn.buffer()
        shape = lambda sp: (sp[1], sp[0]) if sp[1] > 1 else (sp[0],)  # noqa: E731
        self.args = [np.zeros(shape(fn.size_in(i))) for i in range(fn.n_in())]
        self.results = [np.zeros(shape(fn.size_out(i))) for i in range(fn.n_out())]
        for i, arr in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self.results):
            self._buffer.set_res(i, memoryview(arr))

    def __call__(self, *values: np.ndarray) -> list[np.ndarray]:
        for arr, value in zip(self.args, values, strict=True):
            arr[...] = np.reshape(value, arr.shape)
        self._eval()
        return [arr.copy() for arr in self.results]
