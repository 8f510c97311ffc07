"""Every exported form reproduces the torch controls to 1e-5, and the backends load them."""

import shutil
import subprocess

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from harness.policies import load_policy
from harness.policies.base import PolicyError
from harness.policies.checkpoint import save_checkpoint
from harness.policies.export import export_policy, to_casadi_function
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings

from harness.cli import main
from tests.conftest import sample_points

CYCLES = 6
TOL = 1e-5


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A small vehicle policy with a few training steps (so the weights are not just the init)."""
    arch = Arch(hidden=12, head=(10, 10), activation="elu")
    trainer = Trainer(
        TrainSettings(problem={"name": "vehicle"}, arch=arch, horizons=(CYCLES,), lr=1e-2, batch=16)
    )
    trainer.run(3, quiet=True)
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    save_checkpoint(path, trainer.checkpoint())
    return path


@pytest.fixture(scope="module")
def torch_policy(checkpoint):
    return load_policy(f"rmpc:{checkpoint}")


@pytest.fixture(scope="module")
def points(vehicle):
    x0, ref = sample_points(vehicle, 32, horizon=CYCLES, seed=11)
    x0 *= 1.5  # also outside the training box
    return x0, ref


@pytest.mark.parametrize("fmt, name", [("onnx", "p.onnx"), ("casadi", "p.casadi")])
def test_onnx_and_casadi_exports_load_as_backends_and_agree(
    tmp_path, checkpoint, torch_policy, points, fmt, name
):
    files = export_policy(f"rmpc:{checkpoint}", fmt, tmp_path / name)
    assert files == [tmp_path / name, tmp_path / f"{name}.json"]
    exported = load_policy(f"{fmt}:{tmp_path / name}")
    assert exported.max_cycles == CYCLES and exported.problem.spec == torch_policy.problem.spec
    x0, ref = points
    expected = torch_policy.controls(x0, ref)
    assert np.abs(expected).max() > 1e-3  # a non-trivial policy
    np.testing.assert_allclose(exported.controls(x0, ref), expected, atol=TOL, rtol=0)
    np.testing.assert_allclose(exported.controls(x0, ref[:, :2]), expected[:, :2], atol=TOL, rtol=0)


def test_torchscript_export_agrees(tmp_path, checkpoint, torch_policy, points):
    export_policy(f"rmpc:{checkpoint}", "torchscript", tmp_path / "p.ts")
    scripted = torch.jit.load(str(tmp_path / "p.ts"))
    x0, ref = points
    with torch.no_grad():
        u = scripted(torch.tensor(x0, dtype=torch.float32), torch.tensor(ref, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(u, torch_policy.controls(x0, ref), atol=TOL, rtol=0)


def test_casadi_function_returns_every_column(torch_policy, points):
    f = to_casadi_function(torch_policy, 4)
    x0, ref = points
    u = np.stack([np.asarray(f(x0[b], ref[b, :4].reshape(-1))).reshape(4, 1) for b in range(5)])
    np.testing.assert_allclose(u, torch_policy.controls(x0[:5], ref[:5, :4]), atol=TOL, rtol=0)


MAIN_C = r"""
#include <stdio.h>
#include <stdlib.h>
#include "rmpc_policy.h"
int main(void) {
    casadi_int n_arg, n_res, n_iw, n_w;
    rmpc_policy_work(&n_arg, &n_res, &n_iw, &n_w);
    const casadi_real **arg = malloc(sizeof(casadi_real *) * n_arg);
    casadi_real **res = malloc(sizeof(casadi_real *) * n_res);
    casadi_int *iw = malloc(sizeof(casadi_int) * (n_iw + 1));
    casadi_real *w = malloc(sizeof(casadi_real) * (n_w + 1));
    casadi_real in[NX + NR], u[NU];
    for (;;) {
        for (int i = 0; i < NX + NR; ++i) if (scanf("%lf", &in[i]) != 1) return 0;
        arg[0] = in; arg[1] = in + NX; res[0] = u;
        if (rmpc_policy(arg, res, iw, w, 0)) return 1;
        for (int i = 0; i < NU; ++i) printf("%.17g\n", u[i]);
    }
}
"""


def test_c_export_compiles_with_cc_and_agrees_without_python(tmp_path, checkpoint, torch_policy, points):
    cc = shutil.which("cc")
    assert cc, "a C compiler (cc) is needed for the deployment path"
    files = export_policy(f"rmpc:{checkpoint}", "c", tmp_path / "rmpc_policy.c")
    assert [f.name for f in files] == ["rmpc_policy.c", "rmpc_policy.h", "rmpc_policy.c.json"]
    (tmp_path / "main.c").write_text(MAIN_C)
    exe = tmp_path / "policy"
    defs = ["-DNX=4", f"-DNR={CYCLES}", f"-DNU={CYCLES}"]
    subprocess.run(
        [cc, "-O3", *defs, "main.c", "rmpc_policy.c", "-o", str(exe), "-lm"], cwd=tmp_path, check=True
    )
    x0, ref = points
    stdin = "\n".join(" ".join(f"{v:.17g}" for v in [*x0[b], *ref[b, :, 0]]) for b in range(len(x0)))
    out = subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, check=True).stdout
    u = np.array(out.split(), dtype=float).reshape(len(x0), CYCLES, 1)
    np.testing.assert_allclose(u, torch_policy.controls(x0, ref), atol=TOL, rtol=0)


def test_cli_export_writes_files_and_refuses_bad_requests(tmp_path, checkpoint):
    def export(spec, *extra):
        argv = ["export", "--policy", spec, "--format", "casadi", "--out", str(tmp_path / "p.casadi"), *extra]
        return CliRunner().invoke(main, argv)

    res = export(f"rmpc:{checkpoint}", "--cycles", "3")
    assert res.exit_code == 0, res.output
    assert load_policy(f"casadi:{tmp_path / 'p.casadi'}").max_cycles == 3
    mlp = Trainer(TrainSettings(problem={"name": "vehicle"}, kind="mlp", arch=Arch(4, (4,)), horizons=(2,)))
    save_checkpoint(tmp_path / "mlp.pt", mlp.checkpoint())
    for spec, extra, match in [
        (f"rmpc:{checkpoint}", ["--cycles", str(CYCLES + 1)], "--cycles must be in 1..6"),
        (f"mlp:{tmp_path / 'mlp.pt'}", [], "export takes an rmpc"),
        (f"rmpc:{tmp_path / 'missing.pt'}", [], "does not exist"),
        (f"rmpc:{checkpoint}", ["--format", "pdf"], "pdf"),
    ]:
        res = export(spec, *extra)
        assert res.exit_code == 2, (spec, res.output)
        assert match in res.output


def test_exported_files_that_are_broken_or_foreign_are_refused(tmp_path, checkpoint):
    export_policy(f"rmpc:{checkpoint}", "onnx", tmp_path / "p.onnx")
    export_policy(f"rmpc:{checkpoint}", "casadi", tmp_path / "p.casadi")
    with pytest.raises(PolicyError, match="controls"):
        load_policy(f"onnx:{tmp_path / 'p.onnx'}", "vehicle:mass=1650")
    (tmp_path / "cut.onnx").write_bytes((tmp_path / "p.onnx").read_bytes()[:200])
    shutil.copy(tmp_path / "p.onnx.json", tmp_path / "cut.onnx.json")
    with pytest.raises(PolicyError, match="not a loadable ONNX"):
        load_policy(f"onnx:{tmp_path / 'cut.onnx'}")
    (tmp_path / "cut.casadi").write_text((tmp_path / "p.casadi").read_text()[:300])
    shutil.copy(tmp_path / "p.casadi.json", tmp_path / "cut.casadi.json")
    with pytest.raises(PolicyError, match="not a loadable CasADi"):
        load_policy(f"casadi:{tmp_path / 'cut.casadi'}")
    (tmp_path / "p.casadi.json").unlink()
    with pytest.raises(PolicyError, match="missing"):
        load_policy(f"casadi:{tmp_path / 'p.casadi'}")
    with pytest.raises(PolicyError, match="does not exist"):
        load_policy(f"onnx:{tmp_path / 'nothing.onnx'}")
