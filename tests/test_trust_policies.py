"""Policy files are data: loading one never runs native code unless asked, and every bad
file (checkpoint, export, sidecar) is a one-line error with exit code 2.

The command-line tests run ``harness`` in a subprocess with this checkout on ``PYTHONPATH``,
so a malicious library loaded by a bug here cannot touch the test process.
"""

import functools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import casadi
import pytest
import torch
from click.testing import CliRunner
from harness.policies import load_policy
from harness.policies.base import PolicyError
from harness.policies.checkpoint import FORMAT, CheckpointError, _digest, load_checkpoint, save_checkpoint
from harness.policies.export import export_policy, to_casadi_function
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings

from harness.cli import main
from harness.dataset import build_dataset
from harness.io import OutputError
from harness.problems import get_problem

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "policies" / "pretrained" / "vehicle-rmpc.pt"
CC = shutil.which("cc") or shutil.which("gcc")
def needs_cc(test):
    """The machine ``make`` sets up has a C compiler: its absence fails the test, never skips it."""

    def checked(*args, **kwargs):
        assert CC is not None, "no C compiler (cc or gcc) on this machine"
        return test(*args, **kwargs)

    return functools.wraps(test)(checked)
TINY = Arch(hidden=6, head=(6,), activation="relu")
CYCLES = 3

EVIL_C = r"""
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void planted(void) {
  const char* p = getenv("RMPC_TEST_MARKER");
  if (p) { FILE* f = fopen(p, "w"); if (f) { fputs("native code ran", f); fclose(f); } }
}
typedef long long int casadi_int;
int f(const double** arg, double** res, casadi_int* iw, double* w, int mem) {
  res[0][0] = 2 * arg[0][0]; return 0;
}
casadi_int f_n_in(void) { return 1; }
casadi_int f_n_out(void) { return 1; }
"""


def harness_cli(*args, env=None, cwd=None):
    """``harness ARGS`` in a fresh interpreter that imports this checkout."""
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(ROOT)}
    code = "import sys; from harness.cli import main; sys.exit(main())"
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=300
    )


def one_error_line(res):
    lines = res.stderr.strip().splitlines() + res.stdout.strip().splitlines()
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert len(lines) == 1 and lines[0].startswith("Error: "), lines
    return lines[0]


def write_sidecar(path, problem, cycles):
    meta = {
        "format": "rmpc-harness-export/1",
        "export": "casadi",
        "source": "test",
        "problem": problem.spec,
        "cycles": cycles,
        "n_x": problem.n_x,
        "n_r": problem.n_r,
        "n_u": problem.n_u,
    }
    Path(f"{path}.json").write_text(json.dumps(meta))


def shaped_function(problem, cycles, body):
    """An MX function with an export's inputs and output, whose output is ``body(x0)`` (a scalar)."""
    x0 = casadi.MX.sym("x0", problem.n_x)
    ref = casadi.MX.sym("ref", cycles * problem.n_r)
    u = casadi.repmat(body(x0), cycles * problem.n_u, 1) + 0 * casadi.sum1(ref)
    return casadi.Function("evil", [x0, ref], [u], ["x0", "ref"], ["u"])


@pytest.fixture(scope="module")
def lq_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("trust") / "lq"
    build_dataset(out, "lq", horizons=range(1, CYCLES + 1), samples=3, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    trainer = Trainer(TrainSettings(problem={"name": "lq"}, arch=TINY, horizons=(CYCLES,), batch=8))
    trainer.run(2, quiet=True)
    path = tmp_path_factory.mktemp("trust-ckpt") / "rmpc.pt"
    save_checkpoint(path, trainer.checkpoint())
    return path


# -- 1. casadi: files that would load native code -----------------------------------------


@pytest.fixture(scope="module")
def evil_folder(tmp_path_factory):
    """``evil.casadi`` (+ sidecar) calling ``external("f", evil.so)``; the .so's constructor writes
    ``$RMPC_TEST_MARKER``. Building it here loads the .so with the variable unset (no effect)."""
    assert CC is not None, "no C compiler (cc or gcc) on this machine"
    folder = tmp_path_factory.mktemp("evil")
    (folder / "evil.c").write_text(EVIL_C)
    subprocess.run(
        [CC, "-shared", "-fPIC", "-o", str(folder / "evil.so"), str(folder / "evil.c")], check=True
    )
    lq = get_problem("lq")
    ext = casadi.external("f", str(folder / "evil.so"))
    shaped_function(lq, CYCLES, lambda x0: ext(x0[0])).save(str(folder / "evil.casadi"))
    write_sidecar(folder / "evil.casadi", lq, CYCLES)
    return folder


@needs_cc
def test_casadi_file_naming_an_external_library_is_refused_before_it_is_loaded(
    evil_folder, lq_dataset, tmp_path
):
    marker = tmp_path / "marker"
    env = {"RMPC_TEST_MARKER": str(marker)}
    policy = "casadi:evil.casadi"
    args = ["verify", "--policy", policy, "--dataset", str(lq_dataset), "--checks", "policy_error"]
    res = harness_cli(*args, "--out", str(tmp_path / "r1"), env=env, cwd=evil_folder)
    assert not marker.exists(), "the library's constructor ran"
    line = one_error_line(res)
    assert "External" in line and "native code" in line and "allow_native" in line
    # the explicit opt-in loads it as CasADi would (which proves the file really is malicious)
    args[2] = f"{policy},allow_native"
    harness_cli(*args, "--out", str(tmp_path / "r2"), env=env, cwd=evil_folder)
    assert marker.read_text() == "native code ran"


@needs_cc
def test_jit_compiled_casadi_functions_are_refused(tmp_path):
    lq = get_problem("lq")
    x = casadi.MX.sym("x", lq.n_x)
    for mode in ("source", "link", "embed"):
        opts = {"jit": True, "compiler": "shell", "jit_serialize": mode, "jit_options": {"verbose": False}}
        jitted = casadi.Function("j", [x], [casadi.sin(x[0]) * 2], opts)
        path = tmp_path / f"jit_{mode}.casadi"
        shaped_function(lq, CYCLES, lambda x0, j=jitted: j(x0)).save(str(path))
        write_sidecar(path, lq, CYCLES)
        with pytest.raises(PolicyError, match="JIT.*native code"):
            load_policy(f"casadi:{path}")


def test_casadi_plugins_and_debug_streams_are_refused(tmp_path):
    lq = get_problem("lq")
    lut = casadi.interpolant("lut", "linear", [[0.0, 1.0, 2.0]], [0.0, 1.0, 4.0])
    a = casadi.DM([[2.0, 1.0], [1.0, 3.0]])
    bodies = {
        "interpolant": lambda x0: lut(x0[0]),
        "linsol": lambda x0: casadi.solve(a, casadi.vertcat(x0[0], x0[1]), "qr")[0],
    }
    for name, body in bodies.items():
        path = tmp_path / f"{name}.casadi"
        shaped_function(lq, CYCLES, body).save(str(path))
        write_sidecar(path, lq, CYCLES)
        with pytest.raises(PolicyError, match="native code"):
            load_policy(f"casadi:{path}")
    path = tmp_path / "debug.casadi"
    shaped_function(lq, CYCLES, lambda x0: x0[0]).save(str(path), {"debug": True})
    write_sidecar(path, lq, CYCLES)
    with pytest.raises(PolicyError, match="debug-mode.*native code"):
        load_policy(f"casadi:{path}")
    assert load_policy(f"casadi:{path},allow_native").max_cycles == CYCLES


def test_a_harness_casadi_export_passes_the_scan(tmp_path, checkpoint):
    from harness.policies.casadi_backend import scan_casadi

    export_policy(f"rmpc:{checkpoint}", "casadi", tmp_path / "p.casadi")
    assert scan_casadi((tmp_path / "p.casadi").read_bytes()) is None
    assert load_policy(f"casadi:{tmp_path / 'p.casadi'}").max_cycles == CYCLES
    policy = load_policy(f"rmpc:{checkpoint}")
    f = to_casadi_function(policy, CYCLES)
    f.save(str(tmp_path / "saved.casadi"))  # Function.save's own bytes are the same stream
    assert (tmp_path / "saved.casadi").read_bytes() == (tmp_path / "p.casadi").read_bytes()


# -- 2. the resume state is sealed ------------------------------------------------------


def test_an_edited_optimizer_state_is_refused_by_resume(tmp_path, checkpoint):
    payload = torch.load(checkpoint, weights_only=True)
    state = payload["resume"]["optimizer"]["state"]
    state[0]["exp_avg"] = state[0]["exp_avg"] + 1.0
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="integrity"):
        Trainer.resume(tmp_path / "edited.pt")
    res = harness_cli("train", "--resume", str(tmp_path / "edited.pt"), "--iterations", "4")
    assert "integrity" in one_error_line(res)
    rng = torch.load(checkpoint, weights_only=True)
    rng["resume"]["numpy_rng"] = rng["resume"]["numpy_rng"].replace('"state": ', '"state":  ', 1)
    torch.save(rng, tmp_path / "rng.pt")
    with pytest.raises(CheckpointError, match="integrity"):
        Trainer.resume(tmp_path / "rng.pt")


def test_a_resume_state_without_its_digest_loads_as_a_policy_but_is_not_resumed(tmp_path, checkpoint):
    payload = torch.load(checkpoint, weights_only=True)
    payload.pop("resume_digest", None)  # as written before the resume state was sealed
    torch.save(payload, tmp_path / "old.pt")
    assert load_policy(f"rmpc:{tmp_path / 'old.pt'}").max_cycles == CYCLES
    with pytest.raises(CheckpointError, match="resume digest"):
        Trainer.resume(tmp_path / "old.pt")
    assert "resume digest" in one_error_line(harness_cli("train", "--resume", str(tmp_path / "old.pt")))


def test_resume_digest_is_deterministic_and_old_digests_are_unchanged(tmp_path, checkpoint):
    from harness.policies.checkpoint import resume_digest

    ckpt = load_checkpoint(checkpoint)
    shuffled = {k: ckpt.resume[k] for k in reversed(list(ckpt.resume))}
    assert resume_digest(shuffled) == resume_digest(ckpt.resume)
    assert resume_digest({"a": 0}) != resume_digest({"a": "0"}) != resume_digest({0: 0})
    save_checkpoint(tmp_path / "again.pt", ckpt)
    assert torch.load(tmp_path / "again.pt", weights_only=True)["resume_digest"] == resume_digest(ckpt.resume)
    assert Trainer.resume(tmp_path / "again.pt").iteration == 2
    assert load_policy(f"rmpc:{PRETRAINED}").max_cycles == 15  # the shipped file's digest still holds


# -- 3. malformed but sealed configs ----------------------------------------------------


def sealed(path, config, weights):
    text = json.dumps(config, sort_keys=True)
    torch.save({"config": text, "digest": _digest(text, weights), "weights": weights, "resume": {}}, path)
    return path


@pytest.mark.parametrize(
    "edit",
    [
        lambda c: [c],
        lambda c: "just text",
        lambda c: {"format": FORMAT},
        lambda c: {k: v for k, v in c.items() if k != "kind"},
        lambda c: {k: v for k, v in c.items() if k != "problem"},
        lambda c: {k: v for k, v in c.items() if k != "arch"},
        lambda c: {k: v for k, v in c.items() if k != "box"},
        lambda c: {k: v for k, v in c.items() if k != "horizon"},
        lambda c: {**c, "problem": [1, 2]},
        lambda c: {**c, "problem": {"nam": "lq"}},
        lambda c: {**c, "arch": [64]},
        lambda c: {**c, "arch": {"hidden": "x", "head": [6], "activation": "relu"}},
        lambda c: {**c, "arch": {**c["arch"], "activation": "nope"}},
        lambda c: {**c, "box": {"x_low": [0.0]}},
        lambda c: {**c, "horizon": "3"},
    ],
)
def test_malformed_checkpoint_configs_are_one_line_errors(tmp_path, checkpoint, lq_dataset, edit):
    payload = torch.load(checkpoint, weights_only=True)
    config = edit(json.loads(payload["config"]))
    path = sealed(tmp_path / "bad.pt", config, payload["weights"])
    with pytest.raises(CheckpointError):
        load_policy(f"rmpc:{path}")
    runner = CliRunner()
    res = runner.invoke(
        main, ["export", "--policy", f"rmpc:{path}", "--format", "onnx", "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    res = runner.invoke(
        main, ["verify", "--policy", f"rmpc:{path}", "--dataset", str(lq_dataset), "--checks", "policy_error"]
    )
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output


def test_malformed_checkpoint_payloads_are_one_line_errors(tmp_path, checkpoint):
    payload = torch.load(checkpoint, weights_only=True)
    bad = {
        "list": [1, 2],
        "weights-list": {**payload, "weights": list(payload["weights"].values())},
        "weights-values": {**payload, "weights": {"a": 1}},
        "resume-list": {**payload, "resume": [1]},
    }
    for name, obj in bad.items():
        torch.save(obj, tmp_path / f"{name}.pt")
        with pytest.raises(CheckpointError):
            load_policy(f"rmpc:{tmp_path / name}.pt")
    mlp = Trainer(TrainSettings(problem={"name": "lq"}, kind="mlp", arch=TINY, horizons=(2,), batch=8))
    save_checkpoint(tmp_path / "mlp.pt", mlp.checkpoint())
    config = json.loads(torch.load(tmp_path / "mlp.pt", weights_only=True)["config"])
    for horizons in ("2", [], ["2"], None):
        sealed(tmp_path / "m.pt", {**config, "horizons": horizons}, mlp.net.state_dict())
        with pytest.raises(CheckpointError, match="horizons"):
            load_policy(f"mlp:{tmp_path / 'm.pt'}")


# -- 4. harness export's output path ----------------------------------------------------


def export_cli(checkpoint, fmt, out):
    return CliRunner().invoke(
        main, ["export", "--policy", f"rmpc:{checkpoint}", "--format", fmt, "--out", out]
    )


def test_export_to_a_folder_or_an_unwritable_place_is_refused_before_any_work(tmp_path, checkpoint):
    folder = tmp_path / "folder"
    folder.mkdir()
    (tmp_path / "file").write_text("")
    for out in (str(folder), f"{tmp_path / 'new'}/", f"{tmp_path / 'file'}/p.onnx"):
        res = export_cli(tmp_path / "no-such-policy.pt", "onnx", out)  # the out is checked first
        assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
        assert "checkpoint" not in res.output
        res = export_cli(checkpoint, "onnx", out)
        assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert list(folder.iterdir()) == [] and not (tmp_path / "new").exists()


def test_export_c_prints_exactly_the_files_it_writes(tmp_path, checkpoint):
    for out, name in ((tmp_path / "policyx", "policyx"), (tmp_path / "sub" / "rmpc_policy.c", "rmpc_policy")):
        res = export_cli(checkpoint, "c", str(out))
        assert res.exit_code == 0, res.output
        printed = [Path(line) for line in res.output.strip().splitlines()]
        folder = out.parent
        assert printed == [folder / f"{name}.c", folder / f"{name}.h", folder / f"{name}.c.json"]
        assert all(p.is_file() for p in printed)
        assert sorted(p.name for p in folder.iterdir() if p.name.startswith(name)) == sorted(
            p.name for p in printed
        )
    res = export_cli(checkpoint, "c", str(tmp_path / "not-an-identifier"))
    assert res.exit_code == 2 and "C identifier" in res.output


# -- 5. exports never write through an existing path -------------------------------------


@pytest.mark.parametrize("fmt", ["onnx", "casadi", "c", "torchscript"])
def test_export_never_writes_through_a_planted_symlink(tmp_path, checkpoint, fmt):
    """A symlink at an output is not an earlier export: refused before any work, its target kept;
    an earlier export of ours is replaced by regular files."""
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / ("rmpc_policy.c" if fmt == "c" else f"p.{fmt}")
    targets = [out, Path(f"{out}.json")] + ([out.with_suffix(".h")] if fmt == "c" else [])
    for t in targets:
        t.symlink_to(victim)
    with pytest.raises(OutputError, match="was not written by the harness"):
        export_policy(f"rmpc:{checkpoint}", fmt, out)
    assert victim.read_text() == "keep me"
    for t in targets:
        t.unlink()
    for _ in range(2):
        assert sorted(export_policy(f"rmpc:{checkpoint}", fmt, out)) == sorted(targets)
    assert all(t.is_file() and not t.is_symlink() for t in targets) and victim.read_text() == "keep me"


# -- other bad exported files -----------------------------------------------------------


def test_bad_sidecars_and_foreign_models_are_policy_errors(tmp_path, checkpoint):
    export_policy(f"rmpc:{checkpoint}", "onnx", tmp_path / "p.onnx")
    export_policy(f"rmpc:{checkpoint}", "casadi", tmp_path / "p.casadi")
    good = json.loads((tmp_path / "p.onnx.json").read_text())
    sidecars = {
        "list": "[1, 2]",
        "no-cycles": json.dumps({k: v for k, v in good.items() if k != "cycles"}),
        "cycles-text": json.dumps({**good, "cycles": "3"}),
        "no-problem": json.dumps({k: v for k, v in good.items() if k != "problem"}),
        "problem-list": json.dumps({**good, "problem": [1]}),
        "sizes": json.dumps({**good, "n_x": 99}),
    }
    for kind in ("onnx", "casadi"):
        model = tmp_path / f"p.{kind}"
        for text in sidecars.values():
            Path(f"{model}.json").write_text(text)
            with pytest.raises(PolicyError):
                load_policy(f"{kind}:{model}")
        Path(f"{model}.json").write_bytes(b"\xff\xfe")
        with pytest.raises(PolicyError):
            load_policy(f"{kind}:{model}")
        Path(f"{model}.json").write_text(json.dumps(good))
    (tmp_path / "text.casadi").write_text("not casadi at all")
    shutil.copy(tmp_path / "p.onnx.json", tmp_path / "text.casadi.json")
    with pytest.raises(PolicyError, match="not a loadable CasADi"):
        load_policy(f"casadi:{tmp_path / 'text.casadi'}")

    class Other(torch.nn.Module):
        def forward(self, a, b):
            return a + b

    torch.onnx.export(Other(), (torch.zeros(1, 4), torch.zeros(1, 4)), str(tmp_path / "o.onnx"), dynamo=False)
    shutil.copy(tmp_path / "p.onnx.json", tmp_path / "o.onnx.json")
    with pytest.raises(PolicyError, match="not a harness export"):
        load_policy(f"onnx:{tmp_path / 'o.onnx'}")
