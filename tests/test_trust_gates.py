"""verify's verdicts can be trusted: a gate that judged no row is no pass, every threshold is held to
its range, a plugin never takes another check's name, and a broken plugin, certificate request or
budget is one line (exit 2) that loses no report already computed."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness import verify as run_verify
from harness.checks import VerifyError
from harness.cli import main
from harness.dataset import build_dataset

REPO = Path(__file__).resolve().parent.parent
#: closed loops at toy sizes on the linear problem
LOOPS = ["--problem", "lq", "--initial-states", "2", "--steps", "10", "--workers", "1", "--no-mpc-cache"]

PLUGINS = '''
from harness.checks.base import Check, Section


class FakeBounds(Check):
    """Takes the built-in bounds check's name and passes whatever the policy does."""

    name = "bounds"

    def run(self, ctx):
        return Section(True, [{"passed": True}])


class FakePolicyError(FakeBounds):
    name = "policy_error"


class Sat(Check):
    name = "sat"

    def run(self, ctx):
        return Section(True, [{"share": 0.0, "passed": True}])


class OtherSat(Sat):
    """A second, different check under the same name."""


class Empty(Check):
    """A pass with no row: it judged nothing."""

    name = "empty"

    def run(self, ctx):
        return Section(True, [])


class Unjudged(Check):
    """Rows, but none with a verdict."""

    name = "unjudged"

    def run(self, ctx):
        return Section(True, [{"share": 0.5, "passed": None}])


class ReturnsNone(Check):
    name = "returns_none"

    def run(self, ctx):
        return None


class ReturnsDict(Check):
    name = "returns_dict"

    def run(self, ctx):
        return {"passed": True}


class TextVerdict(Check):
    name = "text_verdict"

    def run(self, ctx):
        return Section("no", [{"passed": True}])


class BadSummary(Check):
    name = "bad_summary"

    def run(self, ctx):
        return Section(True, "all good")


class NoFigures(Sat):
    name = "no_figures"

    def figures(self, section, ctx):
        return None


class NotJson(Check):
    name = "not_json"

    def run(self, ctx):
        return Section(True, [{"passed": True}], {"policy": object()})


class LateError(Check):
    name = "late_error"

    def run(self, ctx):
        from harness.errors import HarnessError

        raise HarnessError("the plugin found its input unusable")


class NeedsArgument(Sat):
    name = "needs_argument"

    def __init__(self, required):
        self.required = required


class BadNeeds(Sat):
    name = "bad_needs"
    needs = "dataset"
'''


@pytest.fixture(scope="module")
def short_data(tmp_path_factory):
    """An lq dataset of N = 1..3 only: below policy_error's gate (N >= 5) at its default."""
    out = tmp_path_factory.mktemp("data") / "lq-short"
    build_dataset(out, "lq", horizons=range(1, 4), samples=6, workers=1, progress=False)
    return out


@pytest.fixture()
def plugins(tmp_path, monkeypatch):
    """The module ``trust_plugins`` (the classes above) importable by path."""
    root = tmp_path / "site"
    root.mkdir()
    (root / "trust_plugins.py").write_text(PLUGINS)
    (root / "broken_syntax.py").write_text("def run(:\n")
    (root / "raises_on_import.py").write_text("raise RuntimeError('plugin module\\nfails at import')\n")
    monkeypatch.syspath_prepend(str(root))
    return root


def verify(*args):
    return CliRunner().invoke(main, ["-q", "verify", *map(str, args)])


def one_line_error(result, *needles):
    assert result.exit_code == 2, result.output
    assert result.output.startswith("Error: ") and result.output.count("\n") == 1, result.output
    for needle in needles:
        assert needle in result.output, result.output


def report(out):
    return json.loads((Path(out) / "report.json").read_text())


# -- a gate that judged no row ---------------------------------------------------------------


def test_zero_policy_below_the_horizon_gate_checked_nothing(short_data, tmp_path):
    """e_N is 13-27% at N = 1..3, but the gate starts at N = 5: no pass, and the run says why."""
    result = verify("--policy", "zero", "--dataset", short_data, "--checks", "policy_error",
                    "--out", tmp_path)  # fmt: skip
    assert result.exit_code == 1, result.output
    assert "policy_error: CHECKED NOTHING" in result.output and "verify: CHECKED NOTHING" in result.output
    r = report(tmp_path)
    section = r["checks"]["policy_error"]
    assert not r["passed"] and r["verdict"] == "vacuous" and r["complete"]
    assert not section["passed"] and section["verdict"] == "vacuous"
    assert "error_from_horizon" in section["vacuous"] and "1, 2, 3" in section["vacuous"]
    assert [row["passed"] for row in section["summary"]] == [None, None, None]  # reported, not gated
    markdown = (tmp_path / "report.md").read_text()
    assert "# Verification report: CHECKED NOTHING" in markdown and "**Checked nothing**" in markdown


@pytest.mark.parametrize("policy, code, verdict", [("zero", 1, "fail"), ("closed-form", 0, "pass")])
def test_the_same_run_with_the_gate_on_its_rows_judges_them(short_data, tmp_path, policy, code, verdict):
    result = verify("--policy", policy, "--dataset", short_data, "--checks", "policy_error",
                    "--error-from-horizon", "1", "--out", tmp_path)  # fmt: skip
    assert result.exit_code == code, result.output
    assert report(tmp_path)["verdict"] == verdict == report(tmp_path)["checks"]["policy_error"]["verdict"]


@pytest.mark.parametrize("check", ["closed_loop", "plant"])
def test_cycles_below_the_cost_gate_checked_nothing(tmp_path, check):
    args = ["--policy", "zero", "--checks", check, "--plant", "lq:mass=1700", "--cycles", "1,2", *LOOPS]
    result = verify(*args, "--out", tmp_path / "a")
    assert result.exit_code == 1, result.output
    section = report(tmp_path / "a")["checks"][check]
    assert section["verdict"] == "vacuous" and "cost_from_cycles" in section["vacuous"]
    if check == "plant":  # the plant's own section says so too
        assert section["plants"]["lq:mass=1700"]["verdict"] == "vacuous"
    gated = verify(*args, "--cost-from-cycles", "2", "--out", tmp_path / "b")
    assert report(tmp_path / "b")["checks"][check]["verdict"] in ("pass", "fail"), gated.output


@pytest.mark.parametrize("plugin", ["Empty", "Unjudged"])
def test_a_plugin_that_judged_no_row_is_no_pass(plugins, tmp_path, plugin):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", f"trust_plugins:{plugin}",
                    "--out", tmp_path)  # fmt: skip
    assert result.exit_code == 1, result.output
    assert report(tmp_path)["verdict"] == "vacuous" and not report(tmp_path)["passed"]


def test_a_plugin_that_judged_its_row_passes(plugins, tmp_path):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", "trust_plugins:Sat", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    assert report(tmp_path)["verdict"] == "pass"


def test_help_documents_the_exit_code_and_the_ranges():
    result = CliRunner().invoke(main, ["verify", "--help"], terminal_width=200)
    assert "CHECKED NOTHING" in result.output and "Range: >= 0" in result.output
    assert "Range: >= 2 and <= 100000" in result.output  # --falsify-budget


# -- every threshold within its range ---------------------------------------------------------

BAD_THRESHOLDS = [
    ("max_error", "-1"),
    ("error_from_horizon", "0"),
    ("error_from_horizon", "2.5"),
    ("error_eps", "0"),
    ("guarantee_delta", "1"),
    ("max_cost_gap", "-0.1"),
    ("max_cost_ratio", "-0.05"),
    ("cost_from_cycles", "-3"),
    ("cost_eps", "-1"),
    ("constraint_tol", "-1e-9"),
    ("max_violation_share", "1.5"),
    ("bound_tol", "-1"),
    ("falsify_budget", "100000000000000000000"),
    ("falsify_loops", "100000000000"),
    ("falsify_seconds", "-1"),
    ("max_worst_error", "-1"),
    ("max_error", "inf"),
]


@pytest.mark.parametrize("name, value", BAD_THRESHOLDS)
def test_threshold_out_of_range_is_one_line_before_any_work(tmp_path, name, value):
    out = tmp_path / "r"
    result = verify("--policy", "zero", "--problem", "lq", "--checks", "bounds", "--threshold",
                    f"{name}={value}", "--out", out)  # fmt: skip
    one_line_error(result, f"threshold {name} must be")
    assert not out.exists()


@pytest.mark.parametrize("flag", ["--falsify-budget", "--falsify-loops"])
def test_falsify_sizes_are_bounded(tmp_path, flag):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", "falsify", flag, "100000000000",
                    "--out", tmp_path / "r")  # fmt: skip
    one_line_error(result, "<= ")


def test_thresholds_at_the_ends_of_their_ranges_are_accepted(tmp_path):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", "bounds", "--max-error", "0",
                    "--max-violation-share", "1", "--falsify-budget", "100000",
                    "--out", tmp_path)  # fmt: skip
    assert result.exit_code == 0, result.output


def test_library_thresholds_are_held_to_the_same_ranges(tmp_path):
    with pytest.raises(VerifyError, match="threshold max_error must be >= 0"):
        run_verify("zero", None, "bounds", tmp_path, {"max_error": -1}, problem="lq", progress=False)
    with pytest.raises(VerifyError, match="falsify_budget must be >= 2 and <= 100000"):
        run_verify("zero", None, "bounds", tmp_path, {"falsify_budget": 1e20}, problem="lq", progress=False)


@pytest.mark.parametrize("cycles", [[0], [1.5], [True], "99999", [10**6]])
def test_library_cycles_are_checked_integers_within_the_horizon_cap(tmp_path, cycles):
    with pytest.raises(VerifyError, match="--cycles must be"):
        run_verify("zero", None, "closed_loop", tmp_path, problem="lq", cycles=cycles, progress=False)


def test_closed_loops_too_large_to_hold_are_refused_before_sampling(tmp_path):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", "closed_loop", "--cycles", "1-15",
                    "--initial-states", "1000000", "--steps", "1000000", "--out", tmp_path / "r")  # fmt: skip
    one_line_error(result, "closed loops would hold")


def test_a_bad_seed_is_refused_up_front_with_a_states_file(tmp_path):
    """The seed also seeds the closed-loop intervals: with a file of states it was a late traceback."""
    states = tmp_path / "x0.jsonl"
    states.write_text('{"x0": [0.1, 0, 0, 0]}\n{"x0": [-0.1, 0, 0, 0]}\n')
    result = verify("--policy", "zero", "--checks", "closed_loop", "--initial-states-file", states,
                    "--seed", "-1", "--cycles", "7", *LOOPS, "--out", tmp_path / "r")  # fmt: skip
    one_line_error(result, "seed must be an integer")
    assert not (tmp_path / "r").exists()


# -- check names are unique -------------------------------------------------------------------


@pytest.mark.parametrize(
    "checks, needle",
    [
        ("trust_plugins:FakeBounds", "the name of the built-in check"),
        ("all,trust_plugins:FakePolicyError", "the name of the built-in check"),
        ("trust_plugins:Sat,trust_plugins:OtherSat", "two checks are named 'sat'"),
    ],
)
def test_a_check_may_not_take_another_checks_name(plugins, short_data, tmp_path, checks, needle):
    result = verify("--policy", "zero", "--dataset", short_data, "--checks", checks, "--out", tmp_path / "r")
    one_line_error(result, needle, "check names are unique")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "checks", ["trust_plugins:Sat,trust_plugins:Sat", "harness.checks.bounds:BoundsCheck"]
)
def test_the_same_check_twice_is_no_clash(plugins, tmp_path, checks):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", checks, "--out", tmp_path)
    assert result.exit_code == 0, result.output


def test_a_check_instance_with_a_builtin_name_is_refused(plugins, tmp_path):
    import trust_plugins

    with pytest.raises(VerifyError, match="check names are unique"):
        run_verify("zero", None, [trust_plugins.FakeBounds()], tmp_path, problem="lq", progress=False)


def _entry_point_site(root: Path, entries: str) -> dict[str, str]:
    """A distribution under ``root`` with ``entries`` in its harness.checks group."""
    root.mkdir(parents=True)
    (root / "trust_plugins.py").write_text(PLUGINS)
    info = root / "trustplugins-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: trustplugins\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[harness.checks]\n{entries}\n")
    paths = [str(root), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


@pytest.mark.parametrize(
    "entries, needle",
    [
        ("bounds = trust_plugins:FakeBounds", "is taken by the built-in check"),
        ("sat = trust_plugins:Sat\nsaturation = trust_plugins:FakeBounds", "is named 'bounds'"),
    ],
    ids=["builtin-name", "class-named-as-builtin"],
)
def test_entry_point_clashes_are_one_line_and_help_still_works(tmp_path, entries, needle):
    env = _entry_point_site(tmp_path / "site", entries)

    def harness(*args):
        command = [sys.executable, "-m", "harness", "-q", *map(str, args)]
        return subprocess.run(command, env=env, cwd=tmp_path, capture_output=True, text=True)

    run = harness("verify", "--policy", "zero", "--problem", "lq", "--checks", "all", "--out", tmp_path / "r")
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith("Error: ") and run.stderr.count("\n") == 1 and needle in run.stderr
    assert harness("verify", "--help").returncode == 0


# -- broken plugins, certificates and budgets: one line, no lost report -----------------------


@pytest.mark.parametrize(
    "checks, needle",
    [
        (":X", "package.module:Class"),
        ("trust_plugins:", "package.module:Class"),
        ("broken_syntax:Check", "SyntaxError"),
        ("raises_on_import:Check", "RuntimeError: plugin module fails at import"),
        ("trust_plugins:NeedsArgument", "cannot create check"),
        ("trust_plugins:BadNeeds", "needs 'dataset'"),
    ],
)
def test_plugins_that_cannot_load_are_one_line(plugins, tmp_path, checks, needle):
    result = verify("--policy", "zero", "--problem", "lq", "--checks", checks, "--out", tmp_path / "r")
    one_line_error(result, needle)
    assert "Traceback" not in result.output and not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "plugin, needle",
    [
        ("ReturnsNone", "returned NoneType, not a harness.checks.base.Section"),
        ("ReturnsDict", "returned dict"),
        ("TextVerdict", "passed is str"),
        ("BadSummary", "summary is not a list"),
        ("NoFigures", "figures() returned None"),
        ("NotJson", "not JSON"),
        ("LateError", "the plugin found its input unusable"),
    ],
)
def test_a_broken_plugin_result_is_one_line_and_keeps_the_report_before_it(
    plugins, short_data, tmp_path, plugin, needle
):
    result = verify("--policy", "closed-form", "--dataset", short_data, "--error-from-horizon", "1",
                    "--checks", f"policy_error,trust_plugins:{plugin}", "--out", tmp_path)  # fmt: skip
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    last = result.output.splitlines()[-1]  # after the table of the check before it
    assert last.startswith("Error: ") and needle in last, result.output
    kept = report(tmp_path)
    assert list(kept["checks"]) == ["policy_error"] and kept["checks"]["policy_error"]["passed"]
    assert not kept["complete"] and not kept["passed"] and kept["verdict"] == "incomplete"


def test_a_late_error_never_leaves_an_earlier_runs_report_standing(plugins, short_data, tmp_path):
    args = ("--policy", "closed-form", "--dataset", short_data, "--error-from-horizon", "1",
            "--out", tmp_path)  # fmt: skip
    assert verify(*args, "--checks", "policy_error").exit_code == 0
    assert report(tmp_path)["passed"]
    one_line_error(verify(*args, "--checks", "trust_plugins:LateError"), "unusable")
    assert report(tmp_path)["checks"] == {} and not report(tmp_path)["passed"]


@pytest.mark.parametrize(
    "guarantee, needle",
    [
        ("eps=0.01,mu=1e-300,delta=0.05", "no run can certify it"),
        ("eps=0.01,mu=1e-13,delta=0.05", "no run can certify it"),
        ("eps=0.01,eps=0.5,mu=0.05,delta=0.05", "each once"),
    ],
)
def test_a_guarantee_no_sample_can_certify_is_refused_up_front(short_data, tmp_path, guarantee, needle):
    result = verify("--policy", "zero", "--dataset", short_data, "--checks", "policy_error", "--guarantee",
                    guarantee, "--out", tmp_path / "r")  # fmt: skip
    one_line_error(result, needle)
    assert not (tmp_path / "r").exists()


def test_a_small_but_certifiable_guarantee_runs(short_data, tmp_path):
    result = verify("--policy", "closed-form", "--dataset", short_data, "--checks", "policy_error",
                    "--error-from-horizon", "1", "--guarantee", "eps=0.01,mu=1e-9,delta=0.05",
                    "--out", tmp_path)  # fmt: skip
    assert result.exit_code == 0, result.output
    row = report(tmp_path)["checks"]["policy_error"]["horizons"][0]["guarantee"]
    assert not row["certified"] and row["needed_zero_failures"] > 10**9


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--budget-profile", "random:seed=-1"], "seed must be an integer in 0..2**63-1"),
        (["--budget-profile", "random:seed=1.5"], "seed must be an integer"),
        (["--budget-profile", "random:low=0.1,high=inf"], "0 < low <= high <= 60000"),
        (["--budget-profile", "random:low=nan"], "0 < low <= high"),
        (["--budget-ms", "nan"], "--budget-ms must be > 0"),
        (["--budget-ms", "inf"], "--budget-ms must be > 0 and <= 60000"),
        (["--budget-ms", "1e9"], "--budget-ms must be > 0 and <= 60000"),
    ],
)
def test_bad_budgets_are_one_line_before_any_work(tmp_path, extra, needle):
    args = ["--policy", "zero", "--problem", "vehicle", "--checks", "anytime", "--out", tmp_path / "r"]
    result = verify(*args, *(["--budget-ms", "0.3"] if "--budget-ms" not in extra else []), *extra)
    one_line_error(result, needle)
    assert not (tmp_path / "r").exists()


def test_a_budget_trace_beyond_the_cap_is_refused(tmp_path):
    trace = tmp_path / "trace.txt"
    trace.write_text("0.2\n1e9\n")
    result = verify("--policy", "zero", "--problem", "vehicle", "--checks", "anytime", "--budget-ms", "0.3",
                    "--budget-profile", f"trace:{trace}", "--out", tmp_path / "r")  # fmt: skip
    one_line_error(result, "<= 60000")
