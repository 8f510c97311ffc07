"""verify on hostile or broken inputs: NaN answers fail their checks, a policy's output is held to
its contract, nothing is written through a symlink, and bad outputs are refused before work."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from harness.policies.checkpoint import save_checkpoint
from harness.policies.exact import ZeroPolicy
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings

from harness.cli import main
from harness.dataset import build_dataset


@pytest.fixture(scope="module")
def lq_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "lq"
    build_dataset(out, "lq", horizons=range(1, 4), samples=6, workers=1, progress=False)
    return out


def verify(*args):
    return CliRunner().invoke(main, ["-q", "verify", *map(str, args)])


def test_nan_columns_fail_bellman_instead_of_crashing(lq_data, tmp_path):
    """An mlp trained for horizons 1 and 3 has no answer at N = 2: its rollout goes NaN."""
    settings = TrainSettings(
        problem={"name": "lq", "params": {}}, kind="mlp", arch=Arch(hidden=8, head=(8,), activation="relu"),
        horizons=(1, 3), batch=8,
    )  # fmt: skip
    ckpt = save_checkpoint(tmp_path / "mlp.pt", Trainer(settings).checkpoint())
    result = verify("--policy", f"mlp:{ckpt}", "--dataset", lq_data, "--checks", "policy_error,bellman",
                    "--out", tmp_path / "r")  # fmt: skip
    assert result.exit_code == 1, result.output
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["complete"] and not report["passed"]
    bellman = {row["N"]: row for row in report["checks"]["bellman"]["horizons"]}
    assert bellman[3]["nonfinite_rollouts"] == 6 and not bellman[3]["passed"]
    assert report["checks"]["policy_error"]["horizons"][1]["nonfinite_policy_outputs"] == 6


class Returns:
    """A policy whose answer is whatever ``make(x0, ref)`` gives."""

    def __init__(self, problem, make):
        self.problem, self.make, self.name, self.max_cycles = problem, make, "returns", 100

    def controls(self, x0, ref):
        return self.make(x0, ref)


def _raises(x0, ref):
    raise ZeroDivisionError("my bug")


ANSWERS = {
    "raises": _raises,
    "scalar": lambda x0, ref: 0.0,
    "list": lambda x0, ref: [0.0, 0.1],
    "none": lambda x0, ref: None,
    "strings": lambda x0, ref: np.full((len(x0), ref.shape[1], 1), "a"),
    "broadcast": lambda x0, ref: np.zeros((1, ref.shape[1], 1)),
    "one_column_too_many": lambda x0, ref: np.zeros((len(x0), ref.shape[1] + 1, 1)),
}


def make_policy(problem, kind):
    return Returns(problem, ANSWERS[kind])


@pytest.mark.parametrize("kind", sorted(ANSWERS))
def test_policy_output_contract(lq_data, tmp_path, kind, monkeypatch):
    import tests.test_trust_verify as me

    monkeypatch.setattr(me, "factory", lambda problem: make_policy(problem, kind), raising=False)
    result = verify("--policy", "tests.test_trust_verify:factory", "--dataset", lq_data,
                    "--checks", "policy_error", "--out", tmp_path / "r")  # fmt: skip
    assert result.exit_code == 2, result.output
    assert result.output.startswith("Error: policy 'returns'") and result.output.count("\n") == 1
    assert "Traceback" not in result.output


def test_writes_never_follow_a_symlink(lq_data, tmp_path):
    out, target = tmp_path / "r", tmp_path / "precious.txt"
    out.mkdir()
    target.write_text("keep me")
    for name in ("report.md", "report.json", "policy_error.png"):
        (out / name).symlink_to(target)
    result = verify("--policy", "closed-form", "--dataset", lq_data, "--checks", "policy_error",
                    "--error-from-horizon", "1", "--out", out)  # fmt: skip
    assert result.exit_code == 0, result.output
    assert target.read_text() == "keep me"
    for name in ("report.md", "report.json", "policy_error.png"):
        assert not (out / name).is_symlink() and (out / name).stat().st_size > 0


@pytest.mark.parametrize("bad", ["file", "under_a_file"])
def test_unusable_out_is_refused_before_any_work(lq_data, tmp_path, bad):
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    out = blocker if bad == "file" else blocker / "r"
    result = verify("--policy", "closed-form", "--dataset", lq_data, "--out", out)
    assert result.exit_code == 2 and "--out" in result.output and result.output.count("\n") == 1


def test_workers_must_be_positive(lq_data, tmp_path):
    result = verify("--policy", "zero", "--dataset", lq_data, "--workers", "0", "--out", tmp_path / "r")
    assert result.exit_code == 2 and "--workers" in result.output
    assert not (tmp_path / "r").exists()


def test_zero_policy_stays_a_policy():
    """The contract wrapper passes good answers through as float arrays (sanity for the above)."""
    from harness.policies.base import checked_controls

    from harness.problems import get_problem

    u = checked_controls(ZeroPolicy(get_problem("lq")), np.zeros((2, 4)), np.zeros((2, 3, 1)))
    assert u.shape == (2, 3, 1) and u.dtype == float


def test_huge_sizes_are_refused_before_anything_is_allocated(tmp_path):
    """Found by the CLI fuzz test: --samples 99999999999999999999 was a numpy traceback."""
    big = "99999999999999999999"
    build = CliRunner().invoke(
        main, ["build-dataset", "--problem", "lq", "--samples", big, "--out", tmp_path / "d"]
    )
    assert build.exit_code == 2 and "samples must be in 1..10000000" in build.output
    for flag in ("--steps", "--initial-states"):
        result = verify(
            "--policy", "zero", "--problem", "lq", "--checks", "bounds", flag, big, "--out", tmp_path / "r"
        )
        assert result.exit_code == 2 and "must be <= 1000000" in result.output


@pytest.mark.parametrize("command", ["build-dataset", "verify", "train"])
def test_negative_seeds_are_refused(tmp_path, command):
    """Found by the CLI fuzz test: --seed -1 was a numpy traceback."""
    extra = {
        "build-dataset": ["--samples", "1", "--horizons", "1", "--out", tmp_path / "d"],
        "verify": ["--policy", "zero", "--checks", "bounds", "--out", tmp_path / "r"],
        "train": ["--iterations", "1", "--out", tmp_path / "c.pt"],
    }[command]
    for seed in ("-1", "99999999999999999999"):  # the fuzz test found both: numpy and torch tracebacks
        result = CliRunner().invoke(main, [command, "--problem", "lq", "--seed", seed, *map(str, extra)])
        assert result.exit_code == 2 and "seed must be an integer in 0..2**63-1" in result.output


@pytest.mark.parametrize("command", ["build-dataset", "verify", "train"])
def test_huge_worker_and_thread_counts_are_refused(tmp_path, command):
    """Found by the CLI fuzz test: --threads 99999999999999999999 was a torch overflow traceback."""
    flag = "--threads" if command != "build-dataset" else "--workers"
    result = CliRunner().invoke(
        main, [command, "--problem", "lq", flag, "99999999999999999999", "--out", tmp_path / "o"]
    )
    assert result.exit_code == 2 and "1<=x<=256" in result.output


@pytest.mark.parametrize("value, code", [("99999999999999999999", 0), ("1e400", 2), ("nan", 2)])
def test_threshold_values_never_crash(tmp_path, value, code):
    """Found by the CLI fuzz test: a 20-digit --error-from-horizon was a numpy traceback."""
    flag = "--error-from-horizon" if value.isdigit() else "--max-error"
    result = verify(
        "--policy", "zero", "--problem", "lq", "--checks", "bounds", flag, value, "--out", tmp_path
    )
    assert result.exit_code == code, result.output
