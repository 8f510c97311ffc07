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
