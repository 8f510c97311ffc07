"""Resumable stages: finished stages are reused, failures are recorded and stop the run."""

import json

import pytest

from harness.experiments.pipeline import Run, Stage, StageFailed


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


def _chain(tmp_path):
    """Two stages: a dataset built from a points file, then a check that reads that dataset."""
    points, data = tmp_path / "points.jsonl", tmp_path / "out" / "data"
    if not points.exists():
        points.write_text('{"x0": [0.1, 0, 0, 0], "ref": [[0.5]]}\n')
    build = ["build-dataset", "--problem", "lq", "--points", str(points), "--horizons", "1", "--workers", "1"]
    build += ["--out", str(data)]
    first = Stage("data", build, [data / "dataset.json"], inputs=[points], owned=[data])
    second = Stage("check", ["dataset", "check", str(data)], [data / "dataset.json"], inputs=[data])
    return points, data, [first, second]


def _run_all(out, stages, **kwargs):
    said = []
    run = Run(out, {"profile": "test"}, **kwargs)
    for stage in stages:
        run.run(stage, echo=said.append)
    return run, said


def test_changing_one_input_byte_reruns_that_stage_and_every_stage_after_it(tmp_path):
    points, data, stages = _chain(tmp_path)
    out = tmp_path / "out"
    run, _ = _run_all(out, stages)
    assert run.outcome == {"data": "ran", "check": "ran"}
    run, _ = _run_all(out, stages)
    assert run.outcome == {"data": "reused", "check": "reused"}
    built = (data / "dataset.json").read_text()
    points.write_text(points.read_text().replace("0.1", "0.2"))  # one byte
    run, said = _run_all(out, stages)
    assert run.outcome == {"data": "ran", "check": "ran"}
    assert any("inputs changed: " + str(points) in line for line in said)
    assert (data / "dataset.json").read_text() != built  # built afresh, not resumed from the old parts


def test_a_run_record_made_elsewhere_is_rerun_unless_reuse_is_asked(tmp_path):
    _, _, stages = _chain(tmp_path)
    out = tmp_path / "out"
    _run_all(out, stages)
    (out / ".run-origin").unlink()  # a fresh clone: run.json committed, its origin file is not
    run, said = _run_all(out, stages, reuse_committed=True)
    assert run.outcome == {"data": "reused committed", "check": "reused committed"}
    assert "committed reference run" in said[0]
    run, said = _run_all(out, stages)
    assert run.outcome == {"data": "ran", "check": "ran"}
    assert "committed reference run made elsewhere" in said[0]


def test_other_code_is_another_result(tmp_path, monkeypatch):
    _, _, stages = _chain(tmp_path)
    out = tmp_path / "out"
    _run_all(out, stages)
    import harness.experiments.pipeline as pipeline

    monkeypatch.setattr(pipeline, "code_digest", lambda: "edited")
    run, said = _run_all(out, stages)
    assert run.outcome["data"] == "ran" and "code or package versions changed" in " ".join(said)
