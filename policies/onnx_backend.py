"""``onnx:PATH``: a policy exported by ``harness export --format onnx``, run by ONNX Runtime.

The model's cycle axis is dynamic; ``max_cycles`` (the N_max it was trained for) comes from
the ``PATH.json`` written next to it. The graph runs on ONNX Runtime's CPU provider with no
custom-op library registered, so a model file cannot load native code (see
:mod:`harness.policies.casadi_backend` for which policy kinds can).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from harness.policies.base import PolicyError, check_inputs, to_bounds
from harness.policies.export import read_meta

from harness.problems import Problem


class OnnxPolicy:
    #: exported from a squashed network: ``mid + half tanh(y)`` is in the graph
    squashed = True

    def __init__(self, path: Path, problem: Problem | None = None, threads: int = 1) -> None:
        import onnxruntime

        meta, self.problem = read_meta(path, problem)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        try:
            self.session = onnxruntime.InferenceSession(
                str(path), options, providers=["CPUExecutionProvider"]
            )
        except Exception as err:  # onnxruntime raises its own untyped errors for bad files
            raise PolicyError(f"{path} is not a loadable ONNX model: {err}".splitlines()[0]) from None
        inputs = sorted(i.name for i in self.session.get_inputs())
        if inputs != ["ref", "x0"] or len(self.session.get_outputs()) != 1:
            raise PolicyError(
                f"{path} is not a harness export: it takes {inputs} and gives "
                f"{len(self.session.get_outputs())} outputs (expected x0, ref -> u)"
            )
        self.max_cycles = meta["cycles"]
        self.name = f"onnx:{path}"

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        (u,) = self.session.run(None, {"x0": x0.astype(np.float32), "ref": ref.astype(np.float32)})
        return to_bounds(self, u)


def load_onnx(path: str | Path, problem: Problem | None = None) -> OnnxPolicy:
    return OnnxPolicy(Path(path), problem)
