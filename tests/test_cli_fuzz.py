"""Property-based fuzzing of the whole CLI: random argument lists and random file contents.

For every subcommand, hypothesis draws options (from the command's own click parameters) with
hostile values, and fills the files they may point at (points, initial states, sampler TOML,
dataset manifest and parts, checkpoints, benchmark JSON, budget traces) with random bytes or
with a valid file mutated at random. The property: the exit code is 0, 1 or 2, nothing escapes
as an exception (no traceback), every file that existed before is unchanged, and new files
appear only under the output paths the command was given.

The domain is bounded where a valid run would be expensive: sizes are small integers (so a
run that is valid stays seconds long), ``reproduce`` always gets an unknown profile and
``bench`` always ``--from-json`` (both would otherwise start minutes of real work), and import
paths (code by design) are never drawn. ``make test`` runs ``FUZZ_EXAMPLES`` = 100 examples (about 15 s);
``HARNESS_FUZZ_EXAMPLES=2000 HARNESS_FUZZ_RANDOM=1 pytest tests/test_cli_fuzz.py`` is the longer
run (fresh random examples; without HARNESS_FUZZ_RANDOM the examples are the same every run).
"""

from __future__ import annotations

import json
import os
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import click
import pytest
from click.testing import CliRunner, Result
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from harness.cli import main
from harness.dataset import build_dataset

FUZZ_EXAMPLES = int(os.environ.get("HARNESS_FUZZ_EXAMPLES", "100"))
REPO = Path(__file__).resolve().parent.parent
PRETRAINED = REPO / "policies" / "pretrained" / "vehicle-rmpc.pt"

#: each subcommand with arguments that keep a valid run small (random options come after them)
BASE = {
    "solve": ["solve", "--problem", "lq", "--x0", "0.1,0,0,0", "--ref", "0.1,0.2"],
    "build-dataset": ["build-dataset", "--problem", "lq", "--samples", "2", "--horizons", "1-2",
                      "--workers", "1", "--out", "outputs/ds"],
    "dataset info": ["dataset", "info", "ds"],
    "dataset check": ["dataset", "check", "ds"],
    "verify": ["verify", "--policy", "zero", "--problem", "lq", "--checks", "bounds", "--steps", "2",
               "--initial-states", "1", "--cycles", "1", "--workers", "1", "--out", "outputs/v"],
    "train": ["train", "--problem", "lq", "--iterations", "1", "--batch", "4", "--arch", "gru=4,head=4x1",
              "--workers", "1", "--out", "outputs/c.pt"],
    "export": ["export", "--policy", "rmpc:ckpt.pt", "--format", "onnx", "--out", "outputs/p.onnx"],
    "bench": ["bench", "--out", "outputs/b"],
    "reproduce": ["reproduce", "--out", "outputs/r"],
    "problems": ["problems"],
    "problems --json": ["problems", "--json"],
    "suite run": ["suite", "run", "--out", "suite", "--profile", "tiny"],
    "suite report": ["suite", "report", "--out", "suite"],
    "suite publish": ["suite", "publish", "--out", "suite", "--dest", "outputs/pub"],
    "dataset cache list": ["dataset", "cache", "list", "--dir", "cache"],
    "dataset cache clear": ["dataset", "cache", "clear", "--dir", "cache"],
}  # fmt: skip
#: appended last, so no random option can turn these commands into minutes of real work
LAST = {
    "bench": ["--from-json", "bench.json"],
    "reproduce": ["--profile", "nonesuch"],
    "suite run": ["--dry-run"],
}
#: the only option values never drawn (valid runs that take long; code by design)
EXPENSIVE = {
    "--workers": {"2"},
    "--iterations": {"99999999999999999999"},  # a valid run of 1e20 training iterations
    "--profile": {"paper", "quick", "tiny"},
}
OUTPUT_OPTIONS = {"--out", "--log", "--dest"}
FILES = ["points.jsonl", "x0.jsonl", "sampler.toml", "ckpt.pt", "bench.json", "budgets.txt", "nowhere/x"]
#: one problem of the committed suite run (its record cut down to that problem), fuzzed like the rest
SUITE_PROBLEM = "double_integrator"
SUITE_FILES = [
    "suite/run.json",
    f"suite/{SUITE_PROBLEM}/train/rmpc-balanced.jsonl",
    f"suite/{SUITE_PROBLEM}/train/rmpc-balanced.pt",
    f"suite/{SUITE_PROBLEM}/verify/rmpc-balanced/report.json",
    f"suite/{SUITE_PROBLEM}/timing/benchmarks/latency.json",
]
#: a closed-loop cache holding only what the harness did not write: a folder with an entry's name and a
#: manifest's name but a file of the user's beside it, and a link to the suite's folder (clear must keep all)
CACHE_ENTRY = "cache/closed-loops/" + "ab" * 32
CACHE_FILES = [f"{CACHE_ENTRY}/closed-loops.json", f"{CACHE_ENTRY}/thesis.txt"]
#: problem parameters as a user (or a hostile file) might give them: out of range, duplicated, huge
PARAMETER_SPECS = st.sampled_from(
    ["vehicle:dt=0", "vehicle:dt=-0.05", "vehicle:mass=-1500", "vehicle:vx=0", "vehicle:mass=1,mass=2",
     "cartpole:dt=-0.05", "lq:vx=0", "chain:masses=1e9", "chain:masses=2", "chain:masses=3.5",
     "chain:masses=4", "quadrotor:dt=nan", "cstr:dt=inf", "double_integrator:w_u=0", "vehicle:mass=1e400",
     "vehicle:nosuch=1", "vehicle:mass", "vehicle:=1", "vehicle:mass=1700"]
)  # fmt: skip

ints = st.sampled_from(["-1", "0", "1", "2", "3", "x", "1.5", "", "1e3", "99999999999999999999"])
floats = st.sampled_from(["0", "-1", "1e-9", "1e300", "-1e300", "nan", "inf", "-inf", "", "x", "0.5"])
texts = st.sampled_from(
    ["", " ", "lq", "vehicle", "ipopt", "zero", "closed-form", "all", "1-3", "0-3", "1-1000000000", "a=b",
     "tol=1e-300", "max_iter=x", "rmpc:ckpt.pt", "mlp:ckpt.pt", "onnx:ckpt.pt", "casadi:ckpt.pt",
     "rmpc:" + str(PRETRAINED), "solver:ipopt", "vehicle:mass=-1", "lq:nosuch=1", "rk4:substeps=0",
     "sine:amplitude=nan", "random:low=2,high=1", "trace:budgets.txt", "policy_error,bellman", "\x00",
     "0.1,0,0,0", "1,2", "nan,0,0,0", "é", "-", "--", "tcp://", "nope"]
)  # fmt: skip
paths = st.sampled_from([*FILES, "ds", "ds/dataset.json", "ds/parts", "outputs", ".", "/", "/dev/null"])


#: values a user would plausibly give, so that examples get past parsing into the real work
PLAUSIBLE = {
    "--problem": ["lq", "vehicle", "double_integrator"], "--horizons": ["1-2", "2", "1,3"],
    "--horizon": ["1-2", "2"], "--cycles": ["1", "1,2"],
    "--checks": ["policy_error", "bellman", "bounds", "closed_loop", "constraints", "falsify", "all"],
    "--guarantee": ["eps=0.01,mu=0.05,delta=0.05", "eps=0,mu=1,delta=0", "mu=0.1", "eps=x"],
    "--falsify-budget": ["2", "3"],
    "--policy": ["zero", "closed-form", "solver:ipopt", "rmpc:ckpt.pt", "rmpc:" + str(PRETRAINED)],
    "--solver": ["ipopt", "fatrop", "sqpmethod"], "--mpc-solver": ["ipopt"], "--dataset": ["ds"],
    "--x0": ["0.1,0,0,0", "0,0,0,0"], "--ref": ["0.1,0.2", "0"], "--input": ["points.jsonl"],
    "--points": ["points.jsonl"], "--sampler": ["sampler.toml"], "--initial-states-file": ["x0.jsonl"],
    "--eval-dataset": ["ds"], "--imitation-dataset": ["ds"], "--resume": ["ckpt.pt"],
    "--budget-profile": ["constant", "trace:budgets.txt"], "--plant": ["model", "lq:mass=1700"],
    "--arch": ["gru=4,head=4x1", "small"], "--reference": ["sine", "sine:amplitude=1,period=5"],
    "--problems": [SUITE_PROBLEM, "lq", "vehicle:mass=-1", "http.server:test", ".."],
    "--policies": ["rmpc-balanced", "mlp,stepmlp", "nonesuch"], "--dir": ["cache", "cache/closed-loops"],
    "--scheduler": ["bogus", "tcp://127.0.0.1:1", ""], "--readme": ["points.jsonl", "outputs/README.md"],
}  # fmt: skip


def option_value(param: click.Parameter) -> st.SearchStrategy[str]:
    """Two draws in three a plausible value (the option's own default where none is listed), so most
    examples reach the command's code; the third a hostile one."""
    plausible = PLAUSIBLE.get(param.opts[0])
    if not plausible and isinstance(param.default, (int, float)) and not isinstance(param.default, bool):
        plausible = [str(param.default)]
    hostile = _hostile(param)
    if not plausible:
        return hostile
    return st.integers(0, 2).flatmap(lambda i: hostile if i == 2 else st.sampled_from(plausible))


def _hostile(param: click.Parameter) -> st.SearchStrategy[str]:
    kind = param.type
    if isinstance(kind, click.Choice):
        return st.sampled_from([*kind.choices, "nonesuch", ""])
    if isinstance(kind, (click.types.IntParamType, click.IntRange)):
        return ints
    if isinstance(kind, (click.types.FloatParamType, click.FloatRange)):
        return floats
    if isinstance(kind, click.Path):
        return paths
    return st.one_of(texts, paths, floats)


def subcommand(words: list[str]) -> click.Command:
    cmd: click.Command = main
    ctx = click.Context(main)
    for word in words:
        if isinstance(cmd, click.Group) and word in cmd.list_commands(ctx):
            cmd = cmd.get_command(ctx, word)
    return cmd


@st.composite
def invocation(draw) -> list[str]:
    name = draw(st.sampled_from(sorted(BASE)))
    base = BASE[name]
    cmd = subcommand(base)
    options = [p for p in cmd.params if isinstance(p, click.Option) and p.opts[0] != "--help"]
    extra: list[str] = []
    for param in draw(st.lists(st.sampled_from(options), max_size=4)) if options else []:
        flag = param.opts[0]
        if param.is_flag:
            extra.append(flag)
            continue
        value = draw(option_value(param).filter(lambda v, f=flag: v not in EXPENSIVE.get(f, set())))
        if flag in OUTPUT_OPTIONS:
            value = draw(st.sampled_from(["outputs/o", "outputs/o/", "ds", "points.jsonl", "nowhere/x/y"]))
        extra += [flag, value]
    if draw(st.integers(0, 4)) == 4:  # not 0: hypothesis draws the low end more often
        extra.insert(draw(st.integers(0, len(extra))), draw(texts))  # a stray token
    if name.startswith("problems"):
        extra += draw(st.lists(PARAMETER_SPECS, max_size=2))
    if name == "dataset cache clear":
        keys = st.sampled_from(["", "..", "/", "ab", "a/b", "ab" * 32, "zz", "*"])
        extra += draw(st.lists(keys, max_size=2))
    return [*base, *extra, *LAST.get(name, [])]


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 3) | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=8,
)


def mutate(data: bytes, draw) -> bytes:
    """A valid file with a few bytes changed, cut short, or left alone."""
    how = draw(st.sampled_from(["keep", "flip", "truncate"]))
    if how == "keep" or not data:
        return data
    if how == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    at = draw(st.integers(0, len(data) - 1))
    return data[:at] + bytes([data[at] ^ draw(st.integers(1, 255))]) + data[at + 1 :]


@st.composite
def file_contents(draw, name: str, valid: dict[str, bytes]) -> bytes:
    if name in valid and draw(st.integers(0, 3)) > 0:  # mostly the valid file, often altered
        return mutate(valid[name], draw)
    if name.endswith(".jsonl") and draw(st.booleans()):
        lines = draw(st.lists(json_values, max_size=4))
        good = {"x0": [0.1, 0, 0, 0], "ref": [0.1, 0.2]}
        return "\n".join(json.dumps(v) for v in [*lines, good]).encode()
    if name.endswith(".json") and draw(st.booleans()):
        return json.dumps(draw(json_values)).encode()
    return draw(st.binary(max_size=64))


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory) -> dict[str, bytes]:
    """Valid versions of the files the fuzz mutates: a tiny lq dataset and a checkpoint."""
    root = tmp_path_factory.mktemp("valid")
    build_dataset(root / "ds", "lq", horizons=[1, 2], samples=2, part_size=1, workers=1, progress=False)
    files = {
        f"ds/{p.relative_to(root / 'ds')}": p.read_bytes() for p in (root / "ds").rglob("*") if p.is_file()
    }
    files["ckpt.pt"] = PRETRAINED.read_bytes()
    files["points.jsonl"] = b'{"x0": [0.1, 0, 0, 0], "ref": [0.1, 0.2]}\n'
    files["x0.jsonl"] = b'{"x0": [0.1, 0, 0, 0]}\n'
    files["sampler.toml"] = b'[reference]\nfamily = "sine"\n'
    files["budgets.txt"] = b"0.1\n0.2\n"
    committed = REPO / "reports" / "suite"
    record = json.loads((committed / "run.json").read_text())
    record["problems"] = [SUITE_PROBLEM]
    ours = (f"-{SUITE_PROBLEM}", f"-{SUITE_PROBLEM}-")
    record["stages"] = {k: v for k, v in record["stages"].items() if k.endswith(ours[0]) or ours[1] in k}
    files["suite/run.json"] = json.dumps(record).encode()
    for name in SUITE_FILES[1:]:
        source = committed / Path(name).relative_to("suite")
        files[name] = PRETRAINED.read_bytes() if name.endswith(".pt") else source.read_bytes()
    files[CACHE_FILES[0]] = json.dumps({"kind": "closed-loops", "key": "ab" * 32, "parts": []}).encode()
    files[CACHE_FILES[1]] = b"my own notes\n"
    return files


#: per command, whether each example got past click's parsing (:func:`invoke`)
TALLY: dict[str, list[bool]] = defaultdict(list)
#: the share of examples that must reach the command's own code, so the fuzz tests more than the parser.
#: Measured: 76% of the 100 derandomized examples; 66%, 77% and 95% of 100 random ones, 74% of 400
#: (``reproduce`` never gets past: its profile is always unknown, by design, see the module doc)
MIN_PAST_PARSING = 0.5


def invoke(cli: click.Command, args: list[str]) -> tuple[Result, bool]:
    """``cli args`` in a CliRunner, and whether the run got past click's parsing: no
    ``click.UsageError`` (a bad option, value, choice or command) was raised and shown. The output
    cannot tell: click prints ``Usage:`` for some usage errors only (not for an option missing its
    value), and the harness's own refusals are ``Error: ...`` with exit 2 as well."""
    shown: list[str] = []
    original = click.exceptions.UsageError.show

    def show(self: click.exceptions.UsageError, file: Any = None) -> None:
        shown.append(self.format_message())
        original(self, file)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(click.exceptions.UsageError, "show", show)
        result = CliRunner().invoke(cli, args)
    return result, not shown


def share_past_parsing(tally: dict[str, list[bool]]) -> float:
    """The share of all tallied examples that got past parsing (NaN with none)."""
    total = sum(len(v) for v in tally.values())
    return sum(sum(v) for v in tally.values()) / total if total else float("nan")


def check_share(tally: dict[str, list[bool]], minimum: float = MIN_PAST_PARSING) -> float:
    """Fail unless at least ``minimum`` of the examples got past parsing; returns the share."""
    share = share_past_parsing(tally)
    counts = {name: f"{sum(v)}/{len(v)}" for name, v in sorted(tally.items())}
    assert share >= minimum, f"{share:.0%} of examples got past parsing (< {minimum:.0%}): {counts}"
    return share


def snapshot(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in root.rglob("*")
        if p.is_file() and not p.is_symlink()
    }


def allowed(path: str, args: list[str]) -> bool:
    """New files may appear under the output paths given (or the defaults when none is)."""
    outs = [args[i + 1] for i, a in enumerate(args[:-1]) if a in OUTPUT_OPTIONS]
    roots = [o.rstrip("/") for o in outs] + ["checkpoints", "reports", "outputs", "policies/pretrained"]
    stems = [str(Path(o).with_suffix("")) for o in outs]
    return any(
        path == r or path.startswith(r + "/") or path.startswith(s) for r in roots for s in [*stems, r]
    )


@settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.function_scoped_fixture,
    ],
    derandomize=not os.environ.get("HARNESS_FUZZ_RANDOM"),
)
@given(data=st.data())
def test_cli_never_crashes_and_writes_only_its_outputs(data, valid_files, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    for name in [*FILES[:-1], *[k for k in valid_files if k.startswith("ds/")], *SUITE_FILES, *CACHE_FILES]:
        target = root / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data.draw(file_contents(name, valid_files), label=name))
    (root / CACHE_ENTRY).with_name("cd" * 32).symlink_to(root / "suite", target_is_directory=True)
    (root / "outputs").mkdir()
    args = data.draw(invocation(), label="args")
    before = snapshot(root)
    home, cache = os.getcwd(), os.environ.get("RMPC_HARNESS_CACHE")
    os.chdir(root)
    os.environ["RMPC_HARNESS_CACHE"] = str(root / "cache")  # never the user's, nor another example's
    try:
        result, parsed = invoke(main, ["-q", *args])
    finally:
        os.chdir(home)
        if cache is None:
            os.environ.pop("RMPC_HARNESS_CACHE", None)
        else:
            os.environ["RMPC_HARNESS_CACHE"] = cache
    trace = f"harness {' '.join(args)}\n{result.output}"
    name = max((n for n in BASE if args[: len(BASE[n])] == BASE[n]), key=len)
    TALLY[name].append(parsed)
    assert result.exit_code in (0, 1, 2), trace
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        f"{trace}\n{type(result.exception).__name__}: {result.exception}"
    )
    assert "Traceback" not in result.output, trace
    after = snapshot(root)
    changed = [name for name, content in before.items() if after.get(name) != content]
    assert not changed, f"{trace}\nmodified or removed: {changed}"
    strays = [name for name in after if name not in before and not allowed(name, args)]
    assert not strays, f"{trace}\nwritten outside its outputs: {strays}"
    shutil.rmtree(root, ignore_errors=True)


def test_most_fuzz_examples_reach_the_commands_own_code():
    """The fuzz above proves little if its examples all stop at click's parser: count them."""
    if not TALLY:
        pytest.fail("the fuzz test did not run first in this process (run the whole module)")
    share = check_share(TALLY)
    counts = {name: f"{sum(v)}/{len(v)}" for name, v in sorted(TALLY.items())}
    print(f"{share:.1%} of {sum(len(v) for v in TALLY.values())} fuzz examples got past parsing: {counts}")


#: invocations click itself refuses: an unknown option, a missing value, a bad choice, an unknown command
REFUSED = {
    "solve": ["solve", "--nonesuch", "1"],
    "verify": ["verify", "--checks"],
    "bench": ["bench", "--from-json"],
    "dataset": ["dataset", "nonesuch"],
    "export": ["export", "--format", "nonesuch"],
}


def test_share_check_fails_when_every_example_is_a_usage_error():
    """Planted defect: examples that all stop at click's parser give share 0 and fail the check, both
    for real refused invocations and for a stub command that always raises ``click.UsageError``."""

    @click.command()
    def stub() -> None:
        raise click.UsageError("planted: every example is a usage error")

    tally: dict[str, list[bool]] = defaultdict(list)
    for name, args in REFUSED.items():
        result, parsed = invoke(main, ["-q", *args])
        assert result.exit_code == 2, (args, result.output)
        tally[name].append(parsed)
    for _ in range(FUZZ_EXAMPLES):
        result, parsed = invoke(stub, [])
        assert result.exit_code == 2
        tally["stub"].append(parsed)
    assert share_past_parsing(tally) == 0.0, dict(tally)
    with pytest.raises(AssertionError, match="0% of examples got past parsing"):
        check_share(tally)


def test_runs_of_the_commands_own_code_count_as_past_parsing(tmp_path):
    """Positive control of the classifier: a success (exit 0), and the harness's own one-line refusal
    (exit 2, as a usage error's: the command ran and rejected a value), both count as past parsing."""
    ok, ok_parsed = invoke(main, ["-q", "problems"])
    refused, refused_parsed = invoke(
        main, ["-q", "verify", "--policy", "zero", "--problem", "lq", "--checks", "bounds",
               "--guarantee", "eps=0.01,mu=2,delta=0.05", "--out", str(tmp_path)],
    )  # fmt: skip
    assert ok.exit_code == 0 and refused.exit_code == 2 and "0 < mu < 1" in refused.output
    assert check_share({"problems": [ok_parsed], "verify": [refused_parsed]}, minimum=1.0) == 1.0
