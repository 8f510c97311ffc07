"""Learned policies on an asymmetric control box: ``mid + half tanh`` in every backend, and the
shipped (symmetric, ``u_max``-only) checkpoint still gives exactly the controls it gave before."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from harness.policies import load_policy
from harness.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from harness.policies.export import export_policy
from harness.policies.mlp import MLPPolicy
from harness.policies.native import NativeRMPC, output_block
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings

from harness.problems import DoubleIntegrator, get_problem
from harness.problems.double_integrator import DoubleIntegratorParams

CYCLES = 5
TOL = 1e-5  # float32 network, controls of order one (as tests/test_export.py)
ARCH = Arch(hidden=12, head=(10, 10), activation="tanh")
SPEC = "tests.test_policy_bounds:Asymmetric"
PRETRAINED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "vehicle-rmpc.pt"


@dataclasses.dataclass(frozen=True)
class AsymmetricParams(DoubleIntegratorParams):
    u_low: float = 0.0
    u_high: float = 2.0


class Asymmetric(DoubleIntegrator):
    """The double integrator with ``a in [u_low, u_high]``, by default one-sided (``[0, 2]``)."""

    def __init__(self, params: AsymmetricParams | None = None) -> None:
        super().__init__(params or AsymmetricParams())

    @property
    def u_min(self) -> np.ndarray:
        return np.array([self.params.u_low])

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.u_high])


@pytest.fixture(scope="module", autouse=True)
def kernel_cache(tmp_path_factory):
    """Native kernels are built into a private cache, not the user's."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RMPC_NATIVE_CACHE", str(tmp_path_factory.mktemp("native-cache")))
        yield


def needs_cc() -> None:
    """The machine ``make`` sets up has a C compiler: its absence fails the test, never skips it."""
    assert shutil.which("cc") is not None, "no C compiler (cc): the native kernel cannot be built here"


def points(problem, n: int = 64, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(problem.x0_low * 1.5, problem.x0_high * 1.5, size=(n, problem.n_x))
    return x0, rng.uniform(problem.ref_low, problem.ref_high, size=(n, CYCLES, problem.n_r))


def trainer_for(spec: str, gain: float = 1.0, bias: float | None = None, kind: str = "rmpc") -> Trainer:
    """An untrained policy for ``spec`` whose output layer has its weights scaled by ``gain`` and no
    bias (pre-activations of both signs), or only the bias ``bias``: where a test needs them."""
    horizons = (CYCLES,) if kind == "rmpc" else (2, CYCLES)
    trainer = Trainer(TrainSettings(problem=get_problem(spec).spec, kind=kind, arch=ARCH, horizons=horizons))
    net = trainer.net
    outputs = [n.body[-1] for n in net.nets.values()] if kind == "mlp" else [net.head[-1]]
    with torch.no_grad():
        for layer in outputs:
            layer.weight.mul_(gain if bias is None else 0.0)
            layer.bias.fill_(0.0 if bias is None else bias)
    return trainer


def saved(trainer: Trainer, tmp_path: Path, name: str = "policy.pt") -> Path:
    path = tmp_path / name
    save_checkpoint(path, trainer.checkpoint())
    return path


# -- the map itself --------------------------------------------------------------------------


@pytest.mark.parametrize("bias, expected", [(50.0, 2.0), (-50.0, 0.0), (0.0, 1.0)])
def test_rmpc_output_is_mid_plus_half_tanh(bias, expected):
    """Saturated pre-activations give exactly u_max and u_min, a zero one the box's middle."""
    trainer = trainer_for(SPEC, bias=bias)
    u = trainer.policy().controls(*points(trainer.problem, 8))
    np.testing.assert_array_equal(u, np.full_like(u, expected))


def test_rmpc_outputs_lie_in_the_box_and_cover_both_ends():
    """The raw network (what training rolls out, no clip) as well as the policy."""
    pb = get_problem(SPEC)
    trainer = trainer_for(SPEC, gain=200.0)
    x0, ref = points(pb, 256)
    with torch.no_grad():
        raw = trainer.net(torch.tensor(x0).float(), torch.tensor(ref).float()).numpy()
    for u in (raw, trainer.policy().controls(x0, ref)):
        assert np.all(u >= pb.u_min) and np.all(u <= pb.u_max)
        assert u.min() <= pb.u_min[0] + 1e-6 and u.max() >= pb.u_max[0] - 1e-6
        assert 0.1 < np.mean(u > 1.0) < 0.9  # both ends are reached from ordinary inputs


def test_mlp_baseline_outputs_lie_in_the_box_and_cover_both_ends(tmp_path):
    """Its policy columns, the open-loop sequences it trains on, and after a checkpoint round trip."""
    pb = get_problem(SPEC)
    trainer = trainer_for(SPEC, gain=200.0, kind="mlp")
    bank = trainer.net
    x0, ref = points(pb, 256)
    u = MLPPolicy(bank, pb).controls(x0, ref)[:, [1, CYCLES - 1]]
    assert np.all(u >= pb.u_min) and np.all(u <= pb.u_max)
    assert u.min() <= pb.u_min[0] + 1e-6 and u.max() >= pb.u_max[0] - 1e-6
    with torch.no_grad():  # the open-loop sequence the N-step objective trains is in the box too
        seq = bank.nets[str(CYCLES)].sequence(torch.tensor(x0).float(), torch.tensor(ref).float())
    assert seq.min() >= 0.0 and seq.max() <= 2.0 and seq.min() < 1e-6 and seq.max() > 2.0 - 1e-6
    path = tmp_path / "mlp.pt"
    save_checkpoint(path, trainer.checkpoint())  # u_min is stored, and comes back
    reloaded = load_policy(f"mlp:{path}", SPEC).controls(x0, ref)
    np.testing.assert_array_equal(reloaded[:, [1, CYCLES - 1]], u)


# -- every backend agrees --------------------------------------------------------------------


@pytest.fixture(scope="module")
def asymmetric_checkpoint(tmp_path_factory):
    """A policy whose controls spread over most of [0, 2] (output weights x20), saved."""
    return saved(trainer_for(SPEC, gain=20.0), tmp_path_factory.mktemp("asym"))


def backend(kind: str, checkpoint: Path, tmp_path: Path):
    if kind == "native":
        needs_cc()
        return NativeRMPC(load_policy(f"rmpc:{checkpoint}", SPEC))
    out = tmp_path / f"p.{kind}"
    export_policy(f"rmpc:{checkpoint}", kind, out, problem=SPEC)
    return load_policy(f"{kind}:{out}", SPEC)


@pytest.mark.parametrize("kind", ["native", "casadi", "onnx"])
def test_backends_agree_with_torch_on_an_asymmetric_box(kind, asymmetric_checkpoint, tmp_path):
    torch_policy = load_policy(f"rmpc:{asymmetric_checkpoint}", SPEC)
    pb = torch_policy.problem
    x0, ref = points(pb)
    expected = torch_policy.controls(x0, ref)
    assert expected.min() < 0.5 and expected.max() > 1.5  # uses the box, not its symmetric half
    got = backend(kind, asymmetric_checkpoint, tmp_path).controls(x0, ref)
    np.testing.assert_allclose(got, expected, atol=TOL, rtol=0)
    assert np.all(got >= pb.u_min) and np.all(got <= pb.u_max)


@pytest.mark.parametrize("kind", ["torch", "native", "casadi", "onnx"])
@pytest.mark.parametrize("low, high", [(-0.8, 0.2), (-0.2, 0.3)])
def test_saturated_controls_stay_in_a_box_whose_float32_bounds_round_outward(kind, low, high, tmp_path):
    """float32(low) < low and float32(high) > high, and float32 mid +- half lands outside the
    box at the lower end for the first box and at the upper end for the second."""
    spec = f"{SPEC}:u_low={low},u_high={high}"
    pb = get_problem(spec)
    assert float(np.float32(low)) < low and float(np.float32(high)) > high  # what this test is about
    for bias, bound in ((50.0, high), (-50.0, low)):
        path = saved(trainer_for(spec, bias=bias), tmp_path, f"{bias}.pt")
        policy = load_policy(f"rmpc:{path}", spec)
        if kind == "native":
            needs_cc()
            policy = NativeRMPC(policy)
        elif kind != "torch":
            out = tmp_path / f"{bias}.{kind}"
            export_policy(f"rmpc:{path}", kind, out, problem=spec)
            policy = load_policy(f"{kind}:{out}", spec)
        u = policy.controls(*points(pb, 4))
        assert np.all(u >= pb.u_min) and np.all(u <= pb.u_max)
        ulp = float(np.spacing(np.float32(abs(bound))))  # the bound reached to float32 precision
        np.testing.assert_allclose(u, np.full_like(u, bound), atol=ulp, rtol=0)


def test_native_output_block_for_a_symmetric_box_is_the_old_kernels_bound():
    """mid = 0 and half = the float32 u_max rounded down: the vehicle's kernel is unchanged."""
    u_max = np.array([0.2, 3.0])
    f = u_max.astype(np.float32)
    old = np.where(f > u_max, np.nextafter(f, np.float32(0)), f)  # the kernel's bound before
    mid, half, lo, hi = output_block(-u_max, u_max).reshape(4, 2)
    np.testing.assert_array_equal(mid, [0.0, 0.0])
    np.testing.assert_array_equal(half, old)
    np.testing.assert_array_equal(hi, old)
    np.testing.assert_array_equal(lo, -old)


# -- older checkpoints -------------------------------------------------------------------------

#: ``policies/pretrained/vehicle-rmpc.pt`` at :func:`pretrained_points`, columns 1, 5, 10, 15,
#: computed with the code before asymmetric bounds (``u_max tanh``)
PRETRAINED_CONTROLS = [
    [0.011628366075456142, 0.0036332395393401384, -0.13564348220825195, -0.15372927486896515],
    [-0.014137922786176205, -0.04140857234597206, -0.10932343453168869, -0.04450096935033798],
    [0.011353488080203533, -0.02474910393357277, -0.14543884992599487, -0.09887590259313583],
    [-0.006590021308511496, 0.06964327394962311, 0.17079296708106995, 0.19966357946395874],
]


def pretrained_points(problem) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    x0 = rng.uniform(problem.x0_low, problem.x0_high, size=(4, problem.n_x))
    x0[3] *= 3  # a point where the steering nearly saturates
    return x0, rng.uniform(problem.ref_low, problem.ref_high, size=(4, 15, 1))


def test_the_shipped_checkpoint_stores_only_u_max_and_gives_the_same_controls():
    assert "u_min" not in load_checkpoint(PRETRAINED, "rmpc").weights  # what this test is about
    policy = load_policy(f"rmpc:{PRETRAINED}")
    net, pb = policy.net, policy.problem
    assert torch.equal(net.u_min, -net.u_max)  # filled from the problem's bounds
    x0, ref = pretrained_points(pb)
    xt, rt = torch.tensor(x0, dtype=torch.float32), torch.tensor(ref, dtype=torch.float32)
    with torch.no_grad():
        old = net.u_max * torch.tanh(net.head(net.hidden_states(xt, rt)))  # the formula before
        assert torch.equal(net(xt, rt), old)  # bit for bit
    u = policy.controls(x0, ref)
    # the stored values: another CPU's float32 GRU kernels may differ in the last bits
    np.testing.assert_allclose(u[:, [0, 4, 9, 14], 0], PRETRAINED_CONTROLS, atol=1e-6, rtol=0)


def test_a_u_max_only_checkpoint_loads_exactly_on_a_symmetric_box_and_is_refused_on_another(tmp_path):
    sym = trainer_for("double_integrator", gain=5.0)
    legacy = sym.checkpoint()
    del legacy.weights["u_min"]
    save_checkpoint(tmp_path / "legacy.pt", legacy)
    x0, ref = points(sym.problem)
    np.testing.assert_array_equal(
        load_policy(f"rmpc:{tmp_path / 'legacy.pt'}").controls(x0, ref), sym.policy().controls(x0, ref)
    )
    one_sided = trainer_for(SPEC).checkpoint()  # u_max = 2 but u_min = 0, not -2
    del one_sided.weights["u_min"]
    save_checkpoint(tmp_path / "one-sided.pt", one_sided)
    with pytest.raises(CheckpointError, match="predates asymmetric control bounds"):
        load_policy(f"rmpc:{tmp_path / 'one-sided.pt'}", SPEC)
