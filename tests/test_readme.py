"""The README tells the truth: the two commands first, and a CLI reference equal to --help."""

from pathlib import Path

from harness.readme import render

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_opens_with_the_two_commands():
    lines = README.read_text().splitlines()
    block = lines[lines.index("```sh") + 1 : lines.index("```sh") + 3]
    assert [line.split()[:2] for line in block] == [["make", "run"], ["make", "test"]]


def test_cli_reference_is_current():
    text = README.read_text()
    assert render(text) == text, "README CLI reference is stale: run `python -m harness.readme`"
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

    from harness.readme import scaling_block
    from tests.test_bench_report import issue15, synthetic

    runs = tmp_path / "reports" / "benchmarks"
    assert "No benchmark run under `benchmarks/` yet" in scaling_block(runs)
    runs.mkdir(parents=True)
    (runs / "20260101-000000.json").write_text(json.dumps(issue15()))
    (runs / "20260102-000000.json").write_text(json.dumps(synthetic(load=(1.5, 1.0, 1.0))))
    newest = scaling_block(runs)  # the later name: one policy timing, no sweeps, a busy machine
    assert "from `reports/benchmarks/20260102-000000.json`" in newest and "**Warning" in newest
    assert "Not in this run: dataset_samples, verify_states, train_batch, train_width" in newest
    (runs / "20260103-000000.json").write_text(json.dumps(issue15()))
    block = scaling_block(runs)
    (verify,) = [line for line in block.splitlines() if line.startswith("| verify wall time against")]
    assert verify.startswith("| verify wall time against initial states | 1, 2, 4 |")
    assert verify.endswith("| 0.50 | 1.41 s + 655.11 ms per initial state | 0.50 |")
    assert "Not in this run" not in block and "Warning" not in block
