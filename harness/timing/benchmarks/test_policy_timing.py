"""RMPC policy backends: one control for one state per cycle count c, and batched throughput.

Every backend is called the way a Python caller would: numpy (or the backend's own
tensor type, prepared outside the timed call) in, the controls out. ``torch``,
``torchscript``, ``onnx``, ``casadi`` and ``casadi-c`` compute every column
``pi^1..pi^c`` (that is what their exported forms return); ``native`` computes only
``pi^c``, which is all a controller applies. Batch-1 latency is single-threaded
(``torch.set_num_threads(1)``, ONNX Runtime with one intra-op thread); so is the
batched throughput, so the numbers compare backends, not thread pools. Before it is timed,
each backend's controls must match (1e-5) another implementation's: a fast wrong answer is
not a timing, and no backend is checked against itself (:func:`reference_controls`).

The policy is the shipped pretrained one (``policies/pretrained/vehicle-rmpc.pt``) when
it exists, otherwise a randomly initialised network of the ``small`` architecture
(timings depend on the shape, not on the weights). ``native paper`` is the native path
for a randomly initialised network of the paper's size (GRU 128, head 4 x 128).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.policies.anytime import AnytimeController
from harness.policies.export import EXPORTERS, to_casadi_function
from harness.policies.loaders import PRETRAINED
from harness.policies.native import CompiledCasadi, NativeRMPC
from harness.policies.rmpc import PRESETS, RMPCPolicy, build_net, load_rmpc
from harness.timing.benchmarks.conftest import HORIZONS

SHIPPED = PRETRAINED / "vehicle-rmpc.pt"
BACKENDS = ("torch", "torchscript", "onnx", "casadi", "casadi-c", "native", "native paper")
BATCH = 1024


@pytest.fixture(scope="module")
def single_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def bench_policy(bench_problem) -> RMPCPolicy:
    if SHIPPED.exists():
        return load_rmpc(SHIPPED, bench_problem)
    torch.manual_seed(0)
    return RMPCPolicy(
        build_net(bench_problem, PRESETS["small"]), bench_problem, max(HORIZONS), "rmpc:random-small"
    )


@pytest.fixture(scope="module")
def native_policy(bench_policy) -> NativeRMPC:
    return NativeRMPC(bench_policy)


@pytest.fixture(scope="module")
def paper_sized_policy(bench_problem) -> RMPCPolicy:
    torch.manual_seed(0)
    net = build_net(bench_problem, PRESETS["paper"])
    return RMPCPolicy(net, bench_problem, max(HORIZONS), "rmpc:random-paper")


@pytest.fixture(scope="module")
def backends(bench_policy, native_policy, paper_sized_policy, tmp_path_factory, single_thread):
    """``make(name, cycles) -> call(x0 (B, n_x), ref (B, c, n_r))``, each built once and cached."""
    import onnxruntime

    out_dir = tmp_path_factory.mktemp("exports")
    policy = bench_policy
    built: dict = {}

    def torchscript():
        path = EXPORTERS["torchscript"](policy, out_dir / "policy.ts", policy.max_cycles)[0]
        module = torch.jit.load(str(path))

        def call(x0, ref):
            with torch.no_grad():
                return module(x0, ref).numpy()

        return lambda c: call

    def onnx():
        path = EXPORTERS["onnx"](policy, out_dir / "policy.onnx", policy.max_cycles)[0]
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return lambda c: lambda x0, ref: session.run(None, {"x0": x0, "ref": ref})[0]

    def casadi():
        def per_cycles(c):
            fn = to_casadi_function(policy, c)
            return lambda x0, ref: fn(x0[0], ref[0]).full()

        return per_cycles

    def casadi_c():
        def per_cycles(c):
            fn = CompiledCasadi(to_casadi_function(policy, c, f"rmpc_c{c}"))
            return lambda x0, ref: fn(x0[0], ref[0])[0]

        return per_cycles

    def native():
        return lambda c: lambda x0, ref: native_policy.control(x0[0], ref[0])

    def native_paper():
        fast = NativeRMPC(paper_sized_policy)
        return lambda c: lambda x0, ref: fast.control(x0[0], ref[0])

    factories = {
        "torch": lambda: lambda c: policy.controls,
        "torchscript": torchscript,
        "onnx": onnx,
        "casadi": casadi,
        "casadi-c": casadi_c,
        "native": native,
        "native paper": native_paper,
    }

    def make(name: str, cycles: int):
        if name not in built:
            built[name] = (factories[name](), {})
        factory, per_c = built[name]
        if cycles not in per_c:
            per_c[cycles] = factory(cycles)
        return per_c[cycles]

    return make


def reference_controls(policy: RMPCPolicy, backend: str, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Every column ``(B, c, n_u)`` from an implementation other than ``backend``'s own: the CasADi
    graph rebuilt from the weights (double precision, no torch), or torch for the CasADi backends."""
    if backend.startswith("casadi"):
        return policy.controls(x0, ref)
    batch, cycles = ref.shape[:2]
    fn = to_casadi_function(policy, cycles).map(batch)
    u = fn(x0.T, ref.reshape(batch, -1).T).full()
    return u.T.reshape(batch, cycles, policy.problem.n_u)


def inputs_for(name: str, x0: np.ndarray, ref: np.ndarray):
    """The backend's input type, converted outside the timed call."""
    if name == "torchscript":
        return torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(ref, dtype=torch.float32)
    if name == "onnx":
        return x0.astype(np.float32), ref.astype(np.float32)
    return x0, ref


@pytest.mark.parametrize("cycles", HORIZONS, ids=lambda c: f"c{c}")
@pytest.mark.parametrize("backend", BACKENDS)
def test_one_control(benchmark, backends, bench_policy, paper_sized_policy, bench_points, backend, cycles):
    policy = paper_sized_policy if backend == "native paper" else bench_policy
    x0, ref = bench_points
    x0, ref = x0[:1], ref[:1, :cycles]
    call = backends(backend, cycles)
    args = inputs_for(backend, x0, ref)
    expected = reference_controls(policy, backend, x0, ref)[0, -1]
    got = np.ravel(call(*args))[-policy.problem.n_u :]
    np.testing.assert_allclose(got, expected, atol=1e-5)  # a fast wrong answer is not a timing
    benchmark.group = f"N={cycles}"
    benchmark.extra_info.update(kind="policy", backend=backend, N=cycles, batch=1, policy=policy.name)
    benchmark(call, *args)


THROUGHPUT_BACKENDS = ("torch", "torchscript", "onnx", "native")


@pytest.mark.parametrize("backend", THROUGHPUT_BACKENDS)
def test_batched_throughput(benchmark, backends, native_policy, bench_policy, bench_problem, backend):
    """Every column for a batch of ``BATCH`` states; controls/s = BATCH / time per call."""
    cycles = bench_policy.max_cycles
    rng = np.random.default_rng(1)
    x0 = rng.uniform(bench_problem.x0_low, bench_problem.x0_high, size=(BATCH, bench_problem.n_x))
    ref = rng.uniform(-1, 1, size=(BATCH, cycles, bench_problem.n_r))
    call = native_policy.controls if backend == "native" else backends(backend, cycles)
    args = inputs_for(backend, x0, ref)
    expected = reference_controls(bench_policy, backend, x0, ref)
    np.testing.assert_allclose(np.asarray(call(*args)), expected, atol=1e-5)
    benchmark.group = "throughput"
    benchmark.extra_info.update(
        kind="throughput", backend=backend, N=cycles, batch=BATCH, policy=bench_policy.name
    )
    benchmark(call, *args)


@pytest.mark.parametrize("loop", ["anytime", "stepper"])
def test_anytime_overhead(benchmark, native_policy, bench_points, loop):
    """Every cycle through the anytime controller (budget never binding) vs a bare stepper loop:
    the difference is the controller's own per-cycle cost (clock reads, estimates)."""
    x0, ref = bench_points[0][0], bench_points[1][0, : native_policy.max_cycles]
    ctrl = AnytimeController(native_policy)
    expected = native_policy.control(x0, ref)

    def bare():
        native_policy.start(x0)
        for r in ref:
            native_policy.cycle(r)
        return native_policy.output()

    call = (lambda: ctrl.control(x0, ref, np.inf)[0]) if loop == "anytime" else bare
    np.testing.assert_allclose(call(), expected, atol=1e-12)
    benchmark.group = "anytime"
    benchmark.extra_info.update(kind="anytime", backend=f"native {loop}", N=len(ref), batch=1)
    benchmark(call)
