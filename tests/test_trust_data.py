"""Data files are data: a manifest, checkpoint or export sidecar never chooses code to run, and a
foreign, damaged or half-deleted dataset gives one line and exit code 2 (or a clear report),
never a traceback. Every test here fails on the harness before these fixes (c2d2b6b)."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import pytest
from click.testing import CliRunner

import harness
from harness.cli import main
from harness.dataset import DatasetError, build_dataset, load_dataset

REPO = Path(harness.__file__).resolve().parent.parent
PART0 = "parts/part-00000.parquet"
BUILD = ["build-dataset", "--problem", "lq", "--samples", "4", "--horizons", "1-2", "--part-size", "2"]
BUILD += ["--workers", "1"]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A small lq dataset (2 parts) built with the same settings as BUILD."""
    path = tmp_path_factory.mktemp("trust") / "lq"
    build_dataset(path, "lq", horizons=range(1, 3), samples=4, part_size=2, workers=1, progress=False)
    return path


@pytest.fixture
def data(built, tmp_path):
    """A private copy of the dataset to damage."""
    return Path(shutil.copytree(built, tmp_path / "data"))


def manifest(path):
    return json.loads((path / "dataset.json").read_text())


def set_manifest(path, m):
    (path / "dataset.json").write_text(json.dumps(m))


def cli(*args):
    return CliRunner().invoke(main, ["-q", *map(str, args)])


def one_line_error(res, code=2):
    """Exit ``code``, no traceback, a single ``Error: ...`` line."""
    assert res.exit_code == code, (res.exit_code, res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    return lines[0]


@pytest.fixture
def sentinel(tmp_path, monkeypatch):
    """An import-path "problem" whose mere import leaves a marker file (the attack is the import)."""
    name = f"trust_sentinel_{uuid.uuid4().hex[:10]}"
    marker = tmp_path / "IMPORTED"
    mods = tmp_path / "mods"
    mods.mkdir()
    (mods / f"{name}.py").write_text(
        f"import pathlib\npathlib.Path({str(marker)!r}).write_text('x')\nBoom = None\n"
    )
    monkeypatch.syspath_prepend(str(mods))
    yield f"{name}:Boom", marker
    sys.modules.pop(name, None)


def run_harness(args, cwd, timeout=120, memory=None):
    """``python -m harness ARGS`` of this checkout, in a child process (so an abort cannot kill pytest)."""

    def limit():  # pragma: no cover - runs in the child
        if memory:
            import resource

            resource.setrlimit(resource.RLIMIT_AS, (memory, memory))

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "harness", "-q", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=limit,
    )


# -- 1. a data file never chooses code to run ---------------------------------------------------


def test_manifest_with_an_import_path_problem_imports_nothing(data, sentinel, tmp_path):
    spec, marker = sentinel
    m = manifest(data)
    m["spec"]["problem"] = {"name": spec, "params": {}}
    set_manifest(data, m)
    with pytest.raises(DatasetError, match="import path.*--problem"):
        load_dataset(data)
    check = cli("dataset", "check", data)
    assert check.exit_code == 1 and "FAIL problem" in check.output and f"--problem {spec}" in check.output
    assert cli("dataset", "info", data).exit_code == 0
    one_line_error(cli("verify", "--dataset", data, "--bellman", "--workers", "1"))
    one_line_error(
        cli(
            "verify",
            "--policy",
            "zero",
            "--dataset",
            data,
            "--checks",
            "policy_error",
            "--out",
            tmp_path / "r",
        )
    )
    train = ["train", "--problem", "lq", "--objective", "imitation", "--imitation-dataset", data]
    one_line_error(cli(*train, "--horizon", "2", "--iterations", "1", "--out", tmp_path / "c.pt"))
    assert not marker.exists(), "the manifest made the harness import a module"


def test_os_abort_in_a_manifest_is_refused_not_called(data, tmp_path):
    m = manifest(data)
    m["spec"]["problem"] = {"name": "os:abort", "params": {}}
    set_manifest(data, m)
    res = run_harness(["verify", "--dataset", data, "--bellman", "--workers", "1"], tmp_path)
    assert res.returncode == 2, (res.returncode, res.stderr[-500:])
    assert res.stderr.strip().splitlines()[-1].startswith("Error: ") and "os:abort" in res.stderr
    res = run_harness(["dataset", "check", data], tmp_path)
    assert res.returncode == 1 and "FAIL problem" in res.stdout and "os:abort" in res.stdout


def _vehicle_checkpoint(path, problem_spec):
    """A tiny vehicle checkpoint whose stored problem is then replaced (and the file resealed)."""
    import torch  # noqa: F401 - the training stack
    from harness.policies.checkpoint import save_checkpoint
    from harness.policies.rmpc import Arch
    from harness.policies.training import Trainer, TrainSettings

    settings = TrainSettings(
        problem={"name": "vehicle"}, arch=Arch(hidden=4, head=(4,)), horizons=(2,), batch=4
    )
    ckpt = Trainer(settings).checkpoint()
    ckpt.config["problem"] = problem_spec
    ckpt.config["training"]["problem"] = problem_spec
    save_checkpoint(path, ckpt)
    return path


def test_checkpoint_with_an_import_path_problem_imports_nothing(sentinel, tmp_path):
    from harness.policies import load_policy
    from harness.policies.base import PolicyError
    from harness.policies.training import Trainer

    from harness.problems import ProblemError

    spec, marker = sentinel
    ckpt = _vehicle_checkpoint(tmp_path / "p.pt", {"name": spec, "params": {}})
    one_line_error(
        cli("export", "--policy", f"rmpc:{ckpt}", "--format", "torchscript", "--out", tmp_path / "x")
    )
    with pytest.raises(PolicyError, match="import path"):
        load_policy(f"rmpc:{ckpt}")
    with pytest.raises((PolicyError, ProblemError), match="import path"):
        Trainer.resume(ckpt)
    assert not marker.exists(), "the checkpoint made the harness import a module"


def test_export_sidecar_with_an_import_path_problem_imports_nothing(sentinel, tmp_path):
    from harness.policies import load_policy
    from harness.policies.base import PolicyError

    spec, marker = sentinel
    model = tmp_path / "p.onnx"
    model.write_bytes(b"not a model")
    side = {"format": "rmpc-harness-export/1", "export": "onnx", "problem": {"name": spec, "params": {}}}
    side.update({"cycles": 2, "n_x": 4, "n_r": 1, "n_u": 1})
    (tmp_path / "p.onnx.json").write_text(json.dumps(side))
    with pytest.raises(PolicyError):
        load_policy(f"onnx:{model}")
    assert not marker.exists(), "the export sidecar made the harness import a module"


def test_problem_from_stored_only_loads_registered_or_named_problems():
    from examples.double_integrator import DoubleIntegrator
    from harness.problems import ProblemError, get_problem, problem_from_stored

    lq = problem_from_stored({"name": "lq", "params": {"mass": 1600.0}}, given="vehicle")
    assert lq.name == "lq" and lq.params.mass == 1600.0  # registered: built from the file; given unused
    path = "examples.double_integrator:DoubleIntegrator"
    named = get_problem(path + ":dt=0.05")
    with pytest.raises(ProblemError, match="import path"):
        problem_from_stored(named.spec)
    with pytest.raises(ProblemError, match="import path.*another one"):
        problem_from_stored(named.spec, "vehicle")
    assert problem_from_stored(named.spec, path + ":dt=0.05").params == named.params
    assert (
        problem_from_stored({"name": path, "params": {"dt": 0.05}}, named) is named
    )  # defaults may be omitted
    with pytest.raises(ProblemError, match="but the problem named is"):
        problem_from_stored(named.spec, path)  # same class, other parameters
    own = DoubleIntegrator()  # built in Python: its plain name loads only with the object itself
    assert problem_from_stored(own.spec, own) is own
    with pytest.raises(ProblemError, match="unknown problem 'double-integrator'"):
        problem_from_stored(own.spec)
    for bad in (
        "lq",
        ["lq"],
        {"name": 3},
        {"name": "lq", "params": {"mass": "x"}},
        {"name": "lq", "code": 1},
    ):
        with pytest.raises(ProblemError, match="problem spec"):
            problem_from_stored(bad)
    with pytest.raises(ProblemError, match="finite"):
        get_problem("vehicle:mass=inf")


# -- 2. a foreign or damaged dataset: one line and exit 2, never a traceback ---------------------


def _foreign(data, kind):
    m = manifest(data)
    text = {"empty": "{}", "list": "[]", "number": "3", "format-only": '{"format": "rmpc-harness-dataset/1"}'}
    if kind in text:
        (data / "dataset.json").write_text(text[kind])
        return
    if kind == "parts-list":
        m["parts"] = list(m["parts"])
    elif kind == "no-solvers":
        del m["spec"]["solvers"]
    elif kind == "horizons-string":
        m["spec"]["horizons"] = "1-2"
    elif kind == "problem-string":
        m["spec"]["problem"] = "lq"
    elif kind == "n_parts-string":
        m["n_parts"] = "2"
    elif kind == "part-outside":
        m["parts"]["../../etc/passwd"] = m["parts"].pop(PART0)
    elif kind == "part-entry-null":
        m["parts"][PART0] = None
    set_manifest(data, m)


FOREIGN = [
    "empty",
    "list",
    "number",
    "format-only",
    "parts-list",
    "no-solvers",
    "horizons-string",
    "problem-string",
    "n_parts-string",
    "part-outside",
    "part-entry-null",
]


@pytest.mark.parametrize("kind", FOREIGN)
def test_foreign_manifest_is_one_line_and_exit_2(data, kind):
    _foreign(data, kind)
    for args in (["dataset", "check", data], ["dataset", "info", data], [*BUILD, "--out", data]):
        line = one_line_error(cli(*args))
        assert "dataset.json" in line and "not a valid dataset manifest" in line
    with pytest.raises(DatasetError, match="not a valid dataset manifest"):
        load_dataset(data)


def test_corrupt_part_is_reported_by_info_and_check(data):
    (data / PART0).write_bytes(os.urandom(2000))
    info = cli("dataset", "info", data)
    assert info.exit_code == 0, info.output
    assert "INCOMPLETE" in info.output and f"DAMAGED   {PART0}" in info.output
    summary = json.loads(cli("dataset", "info", "--json", data).output)
    assert list(summary["damaged_parts"]) == [PART0] and summary["complete"] is False
    check = cli("dataset", "check", data)
    assert check.exit_code == 1 and f"FAIL {PART0}: sha256" in check.output


def test_unreadable_part_with_a_matching_hash_is_reported_not_raised(data):
    junk = os.urandom(2000)
    (data / PART0).write_bytes(junk)
    m = manifest(data)
    m["parts"][PART0]["sha256"] = hashlib.sha256(junk).hexdigest()
    set_manifest(data, m)
    info = cli("dataset", "info", data)
    assert info.exit_code == 0 and "not a readable Parquet file" in info.output, info.output
    with pytest.raises(DatasetError, match="not a readable Parquet file"):
        load_dataset(data)


def test_rebuild_after_the_parts_folder_was_removed(data):
    shutil.rmtree(data / "parts")
    res = cli(*BUILD, "--out", data)
    assert res.exit_code == 0, (res.output, res.exception)
    assert cli("dataset", "check", data).exit_code == 0


# -- 3. dataset info does not hide missing parts -------------------------------------------------


def test_info_names_missing_parts(data):
    (data / PART0).unlink()
    info = cli("dataset", "info", data)
    assert info.exit_code == 0
    head = info.output.splitlines()[0]
    assert "INCOMPLETE" in head and "1 part MISSING" in head and f"MISSING   {PART0}" in info.output
    summary = json.loads(cli("dataset", "info", "--json", data).output)
    assert summary["missing_parts"] == [PART0] and summary["complete"] is False
    assert summary["rows"] == 4  # the intact part: 2 samples x 2 horizons


# -- 4. refused before anything is created or allocated -------------------------------------------


def test_bad_scheduler_creates_no_dataset_folder(tmp_path):
    out = tmp_path / "never"
    one_line_error(cli(*BUILD, "--scheduler", "nosuchscheme://host:1", "--out", out))
    assert not out.exists()


@pytest.mark.parametrize("horizons", ["1-1000000000", "1000000000"])
def test_huge_horizons_are_refused_at_once(tmp_path, horizons):
    """Timed inside the child (imports excluded) under a 4 GB address-space limit."""
    script = textwrap.dedent(
        f"""
        import sys, time, tracemalloc
        from click.testing import CliRunner
        from harness.cli import main
        CliRunner().invoke(main, ["build-dataset", "--help"])  # imports done before the clock starts
        tracemalloc.start()
        t = time.perf_counter()
        res = CliRunner().invoke(main, ["build-dataset", "--problem", "lq", "--samples", "2",
                                        "--horizons", {horizons!r}, "--out", {str(tmp_path / "h")!r}])
        print(res.exit_code, time.perf_counter() - t, tracemalloc.get_traced_memory()[1])
        print(res.output.strip())
        """
    )

    def limit():  # pragma: no cover - runs in the child
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    try:
        res = subprocess.run(
            [sys.executable, "-c", script],
            cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(REPO)},
            capture_output=True,
            text=True,
            timeout=60,
            preexec_fn=limit,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"--horizons {horizons} ran for a minute")
    code, seconds, peak = res.stdout.split("\n")[0].split()
    assert int(code) == 2 and float(seconds) < 2.0 and int(peak) < 50e6, res.stdout + res.stderr[-500:]
    assert res.stdout.split("\n")[1].startswith("Error: ")
    assert not (tmp_path / "h").exists()


# -- 5. --json output is strict JSON --------------------------------------------------------------


def _strict(text):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_info_json_is_strict(data):
    m = manifest(data)
    m["spec"]["problem"]["params"]["mass"] = float("inf")  # json writes Infinity
    set_manifest(data, m)
    res = cli("dataset", "info", "--json", data)
    assert res.exit_code == 0, res.output
    assert _strict(res.output)["problem"]["params"]["mass"] is None


def test_build_json_is_strict(monkeypatch, tmp_path):
    import harness.commands.dataset as command

    summary = {
        "failures": {"ipopt": {}},
        "local_optima": {"ipopt": 0},
        "solve_time_s": float("nan"),
        "median_solve_time_s": {"a": float("-inf")},
    }
    monkeypatch.setattr(command, "build_dataset", lambda *a, **k: summary)
    res = cli(*BUILD, "--out", tmp_path / "d", "--json")
    assert res.exit_code == 0, res.output
    assert _strict(res.output)["solve_time_s"] is None
