"""Resumable stages: finished stages are reused, failures are recorded and stop the run."""

import json

import pytest

from harness.pipeline import Run, Stage, StageFailed


def test_stage_runs_records_and_is_reused(tmp_path):
    marker = tmp_path / "marker"
    stage = Stage(
        "solve", ["solve", "--problem", "lq", "--x0", "0.1,0,0,0", "--ref", "0.5,0.5", "--json"], [marker]
    )
    run = Run(tmp_path, {"profile": "test"})
    rec = run.run(stage, echo=lambda s: None)
    assert rec["returncode"] == 0 and rec["finished"] and rec["seconds"] >= 0
    saved = json.loads((tmp_path / "run.json").read_text())
    assert saved["stages"]["solve"]["command"].startswith("solve --problem lq")
    assert "numpy" in saved["versions"]
    # the output is missing, so a rerun runs it again; once present, it is reused
    assert not Run(tmp_path, {"profile": "test"}).done(stage)
    marker.write_text("x")
    again = Run(tmp_path, {"profile": "test"})
    assert again.done(stage)
    said = []
    again.run(stage, echo=said.append)
    assert said and "reused" in said[0]
    # another profile does not reuse this one's stages
    assert not Run(tmp_path, {"profile": "other"}).done(stage)


def test_changed_command_is_not_reused(tmp_path):
    marker = tmp_path / "marker"
    marker.write_text("x")
    run = Run(tmp_path, {"profile": "test"})
    run.run(
        Stage("s", ["solve", "--problem", "lq", "--x0", "0,0,0,0", "--ref", "1"], [marker]),
        echo=lambda s: None,
    )
    assert not run.done(Stage("s", ["solve", "--problem", "lq", "--x0", "0,0,0,0", "--ref", "2"], [marker]))


def test_failed_stage_is_recorded_and_raises(tmp_path):
    run = Run(tmp_path, {"profile": "test"})
    with pytest.raises(StageFailed, match="exit code 2"):
        run.run(
            Stage("bad", ["solve", "--problem", "boat", "--x0", "0", "--ref", "1"], []), echo=lambda s: None
        )
    rec = json.loads((tmp_path / "run.json").read_text())["stages"]["bad"]
    assert rec["returncode"] == 2 and "finished" not in rec
