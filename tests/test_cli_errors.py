"""Every ``HarnessError`` a subcommand raises becomes one ``Error: ...`` line and exit code 2."""

import subprocess
import sys

import click
import pytest
from click.testing import CliRunner
from harness.policies.base import PolicyError
from harness.policies.checkpoint import CheckpointError
from harness.solvers import SolverError

from harness import cli
from harness.errors import HarnessError
from harness.parallel import SchedulerError
from harness.plants import PlantError
from harness.problems import ProblemError
from harness.sampling import SamplerError


def test_domain_errors_are_harness_errors_and_keep_their_other_bases():
    for cls in (ProblemError, SamplerError, SolverError, PolicyError, CheckpointError, PlantError):
        assert issubclass(cls, HarnessError) and issubclass(cls, ValueError)
    assert issubclass(SchedulerError, HarnessError) and issubclass(SchedulerError, ConnectionError)


def test_a_harness_error_from_a_subcommand_exits_2_with_one_line_and_no_traceback():
    done = subprocess.run(
        [sys.executable, "-m", "harness", "solve", "--problem", "nosuch", "--x0", "1,2,3,4", "--ref", "1"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2, done.stderr
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "nosuch" in lines[0], done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize(
    "args, match",
    [
        (["solve", "--solver", "snopt", "--x0", "1,2,3,4", "--ref", "1"], "unknown solver 'snopt'"),
        (["export", "--policy", "rmpc:no/such.pt", "--format", "onnx", "--out", "p.onnx"], "does not exist"),
    ],
)
def test_errors_of_the_solver_and_policy_layers_exit_2(args, match):
    res = CliRunner().invoke(cli.main, args)
    assert res.exit_code == 2, res.output
    assert res.output.startswith("Error: ") and match in res.output
    assert len(res.output.strip().splitlines()) == 1


@pytest.fixture
def raising_command(monkeypatch):
    """A subcommand ``boom`` that raises whatever the test puts in ``raised``."""
    raised: list[Exception] = []

    @click.command()
    def boom() -> None:
        raise raised[0]

    module = type(sys)("fake_boom")
    module.boom = boom
    monkeypatch.setitem(sys.modules, "fake_boom", module)
    monkeypatch.setitem(cli.COMMANDS, "boom", "fake_boom:boom")
    return raised


def test_only_the_first_line_of_the_message_is_printed(raising_command):
    raising_command.append(PlantError("plant 'x' cannot be used\nsecond line with details"))
    res = CliRunner().invoke(cli.main, ["boom"])
    assert res.exit_code == 2
    assert res.output == "Error: plant 'x' cannot be used\n"


def test_other_exceptions_are_not_turned_into_bad_input(raising_command):
    raising_command.append(RuntimeError("a bug"))
    res = CliRunner().invoke(cli.main, ["boom"])
    assert res.exit_code == 1 and isinstance(res.exception, RuntimeError)
