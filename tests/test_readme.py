"""The READMEs tell the truth: the two commands first, a CLI reference equal to --help, and every
summary of a committed report or log generated from that file."""

import json
from pathlib import Path

from tools.readme import PRETRAINED_BLOCKS, render

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PRETRAINED_README = ROOT / "policies" / "pretrained" / "README.md"


def test_readme_opens_with_the_two_commands():
    lines = README.read_text().splitlines()
    block = lines[lines.index("```sh") + 1 : lines.index("```sh") + 3]
    assert [line.split()[:2] for line in block] == [["make", "run"], ["make", "test"]]


def test_cli_reference_is_current():
    text = README.read_text()
    assert render(text) == text, "README CLI reference is stale: run `python -m tools.readme`"
    for command in (
        "solve",
        "build-dataset",
        "dataset info",
        "train",
        "export",
        "verify",
        "bench",
        "reproduce",
    ):
        assert f"### `harness {command}`" in text


def test_scaling_block_reads_the_newest_benchmark_run(tmp_path):
    import json

    from tests.test_bench_report import every_target_kind, synthetic
    from tools.readme import scaling_block

    runs = tmp_path / "reports" / "benchmarks"
    assert "No benchmark run under `benchmarks/` yet" in scaling_block(runs)
    runs.mkdir(parents=True)
    (runs / "20260101-000000.json").write_text(json.dumps(every_target_kind()))
    (runs / "20260102-000000.json").write_text(json.dumps(synthetic(load=(1.5, 1.0, 1.0))))
    newest = scaling_block(runs)  # the later name: one policy timing, no sweeps, a busy machine
    assert "from `reports/benchmarks/20260102-000000.json`" in newest and "**Warning" in newest
    assert "Not in this run: dataset_samples, verify_states, train_batch, train_width" in newest
    (runs / "20260103-000000.json").write_text(json.dumps(every_target_kind()))
    block = scaling_block(runs)
    (verify,) = [line for line in block.splitlines() if line.startswith("| verify wall time against")]
    assert verify.startswith("| verify wall time against initial states | 1, 2, 4 |")
    assert verify.endswith("| 0.50 | 1.41 s + 655.11 ms per initial state | 0.50 |")
    assert "Not in this run" not in block and "Warning" not in block


def test_pretrained_readme_is_generated_from_the_committed_logs():
    text = PRETRAINED_README.read_text()
    assert render(text, PRETRAINED_BLOCKS) == text, "stale: run `python -m tools.readme`"
    assert "<!-- objectives:start -->" in text and "<!-- training:start -->" in text


def test_results_section_is_regenerated_from_the_committed_run():
    """The claims and the verify checks in reports/reproduce/report.md follow from the run's committed
    files (training logs, verify report, bench JSON, run.json), and the README repeats them."""
    from harness.experiments.markers import block as marked
    from harness.experiments.reproduce import RESULTS, SUMMARY, read_run, results_block, summary_lines
    from harness.io import read_json

    out = ROOT / "reports" / "reproduce"
    again = "stale: run `harness reproduce --report-only --out reports/reproduce --readme README.md`"
    committed = marked((out / "report.md").read_text(), SUMMARY)
    assert committed == "\n".join(summary_lines(read_run(out), read_json(out / "run.json"))), again
    assert marked(README.read_text(), RESULTS) == results_block(out / "report.md", README), again


def test_verify_pretrained_block_shows_failures_first_with_signed_deviations(tmp_path):
    """A plant row that fails far on the cheap side is listed first, in bold, with its sign."""
    from tools.readme import VERIFY_PRETRAINED, verify_pretrained_block

    report = json.loads(VERIFY_PRETRAINED.read_text())
    report["checks"]["closed_loop"]["passed"] = False  # one more failure, from a model row at c = 9
    row = next(r for r in report["checks"]["closed_loop"]["cycles"] if r["c"] == 9)
    row.update(ratio=0.5, passed=False)
    summary = next(r for r in report["checks"]["closed_loop"]["summary"] if r["c"] == 9)
    summary.update(ratio=0.5, passed=False)
    path = tmp_path / "reports" / "verify-pretrained" / "report.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(report))
    block = verify_pretrained_block(path)
    checks = [line.split(" | ")[0].strip("| ") for line in block.splitlines() if line.endswith("|")]
    order = checks[2 : 2 + len(report["checks"])]
    passed = {name: s["passed"] for name, s in report["checks"].items()}
    assert sorted(order, key=lambda name: passed[name]) == order and not passed[order[0]]
    assert "L_policy/L_mpc - 1 = -50.00% at c = 9" in block
    (model,) = [line for line in block.splitlines() if line.startswith("| `model` | means |")]
    assert "**-50.00%**" in model


def test_recipes_block_lists_the_shipped_recipes_failures_first(tmp_path, monkeypatch):
    """The table is read from the recipe files: a planted failing recipe (score > 1) comes first, in
    bold, and an empty folder says that none is shipped."""
    import harness.policies.recipes as recipes

    from tools.readme import recipes_table

    monkeypatch.setattr(recipes, "RECIPES", tmp_path)
    assert recipes_table().startswith("No recipe is shipped yet")
    found = {"trials": 7, "pruned": 3, "budget_s": 1200, "spent_s": 1210, "train_s": 300.0}
    for family, score, excess in (("rmpc-balanced", 0.27, {"cost_excess": 0.0135}), ("mlp", 2.5, {})):
        recipe = recipes.Recipe(
            "vehicle",
            family,
            {"lr": 1e-3},
            found={"score": score, "max_e_N": 0.0044, "bellman_gap": 3e-4, **excess, **found},
        )
        (tmp_path / f"vehicle-{family}.toml").write_text(recipes.dump_recipe(recipe))
    rows = [line for line in recipes_table().splitlines() if line.startswith("| vehicle")]
    assert rows[0].startswith(
        "| vehicle | mlp | **2.50** | 0.44% | 0.03% | not scored | 7 (3) | 20 of 20 min"
    )
    assert rows[1].startswith("| vehicle | rmpc-balanced | 0.27 | 0.44% | 0.03% | 1.35% |")
