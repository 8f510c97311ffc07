"""``harness tune``: a search that writes a recipe train can use, prunes dead trials, and runs on Dask."""

from __future__ import annotations

import json
import os

import optuna
import pytest
from click.testing import CliRunner
from harness.policies.recipes import load_recipe

from harness.cli import main
from harness.dataset import build_dataset, load_dataset
from harness.experiments import tuning


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two small double-integrator datasets at N_max = 15: one to imitate, one held out."""
    root = tmp_path_factory.mktemp("tune")
    for name, seed in (("train", 0), ("eval", 5)):
        kwargs = {"horizons": range(1, 16), "samples": 6, "seed": seed, "workers": 1, "progress": False}
        build_dataset(root / name, "double_integrator", **kwargs)
    return root


def only_study(folder):
    """The one study a tune run keeps in its folder (its name is keyed on the settings)."""
    storage = tuning.study_storage(folder)
    (name,) = optuna.get_all_study_names(storage)
    return optuna.load_study(study_name=name, storage=storage)


def tune(data, out, *extra):
    args = [
        "--quiet", "tune", "--problem", "double_integrator", "--iterations", "30", "--eval-every", "10",
        "--eval-dataset", str(data / "eval"), "--imitation-dataset", str(data / "train"), "--out", str(out),
        "--initial-states", "2", "--steps", "10", *extra,
    ]  # fmt: skip
    return CliRunner().invoke(main, args)


def test_tune_writes_a_recipe_that_train_uses(data, tmp_path):
    import torch

    out = tmp_path / "di.toml"
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # planted: a trial must not inherit the caller's threads
    try:
        res = tune(data, out, "--trials", "3")
    finally:
        torch.set_num_threads(before)
    assert res.exit_code == 0, res.output
    recipe = load_recipe(out)
    assert recipe.problem == "double_integrator" and recipe.family == "rmpc-balanced"
    assert recipe.found["trials"] == 3 and 0 <= recipe.found["max_e_N"] < 1
    study = only_study(tmp_path / "di.study")
    best = min((t for t in study.trials if t.value is not None), key=lambda t: t.value)
    assert recipe.found["score"] == round(best.value, 6) and recipe.found["trial"] == best.number
    # the first trial is the prior every family starts from (all of it: imitation data, constraints)
    assert study.trials[0].params == tuning.PRIOR and study.trials[1].params != tuning.PRIOR
    # a trial trains on one thread, as the suite does (torch's default is every core)
    assert {t.user_attrs["threads"] for t in study.trials} == {1}
    # the score is the worst of the three gates, each as a share of its threshold
    e, gap, excess = (best.user_attrs[k] for k in ("max_e_N", "bellman_gap", "cost_excess"))
    assert best.value == pytest.approx(max(e / 0.02, gap / 0.05, excess / 0.05)) and gap >= 0
    report = tmp_path / "di.study" / "reports" / f"trial-{best.number}" / "report.json"
    report = json.loads(report.read_text())
    assert report["header"]["policy"].startswith("filter(")  # the double integrator has path constraints
    rows = report["checks"]["closed_loop"]["cycles"]
    assert [r["c"] for r in rows] == [7, 11, 15]  # the suite's cycle counts that verify gates
    # exact MPC's loops were solved before the first trial, outside every trial's budget
    first = json.loads((tmp_path / "di.study" / "reports" / "trial-0" / "report.json").read_text())
    sources = first["checks"]["closed_loop"]["mpc_source"]
    assert all(source.startswith("cache ") for source in sources), sources
    assert excess == pytest.approx(max(abs(r["ratio"] - 1) for r in rows))
    args = ["--quiet", "train", "--recipe", str(out), "--iterations", "5", "--out", str(tmp_path / "p.pt")]
    if recipe.warm_start:
        args += ["--imitation-dataset", str(data / "train")]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output


def test_the_bellman_gap_is_verifys_and_ranks_a_worse_rollout_worse(data):
    """The score's Bellman term is the verify check's mean gap (its planted control: the zero policy,
    whose rollout costs far more than V*, scores far worse than the exact solver)."""
    from harness.policies import load_policy

    from harness.problems import get_problem

    pb = get_problem("double_integrator")
    held_out = load_dataset(data / "eval", problem=pb)
    exact = tuning.bellman_gap(load_policy("solver:ipopt", pb), held_out, pb)
    zero = tuning.bellman_gap(load_policy("zero", pb), held_out, pb)
    assert abs(exact) < 1e-6 and zero > 0.5


def test_the_budget_counts_every_run_of_a_study(data, tmp_path):
    """A rerun (after a crash, or of a campaign) spends only what is left of the study's budget."""
    out = tmp_path / "b.toml"
    for _ in range(2):
        res = tune(data, out, "--budget", "1s")  # a trial takes longer: the first one spends it
        assert res.exit_code == 0, res.output
    study = only_study(tmp_path / "b.study")
    assert len(study.trials) == 1 and tuning.spent_s(study) >= 1
    assert load_recipe(out).found["spent_s"] >= 1


def test_the_closed_loop_term_is_verifys_and_ranks_a_worse_loop_worse(data, tmp_path):
    """Its planted control: the zero policy's loops cost far more than exact MPC's."""
    from harness.policies import load_policy

    from harness.problems import get_problem

    pb = get_problem("double_integrator")
    held_out = load_dataset(data / "eval", problem=pb)
    loop = tuning.ClosedLoop(initial_states=2, steps=10)
    exact = tuning.closed_loop_excess(load_policy("solver:ipopt", pb), held_out, loop, tmp_path / "a")
    zero = tuning.closed_loop_excess(load_policy("zero", pb), held_out, loop, tmp_path / "b")
    assert exact < 1e-6 and zero > 0.5


def test_a_trial_left_running_by_a_killed_run_is_failed_on_rerun(data, tmp_path):
    """Only a trial of a process that is gone; its time is not counted, a live one is kept."""
    import socket
    import subprocess
    import sys
    import time

    out = tmp_path / "k.toml"
    res = tune(data, out, "--trials", "1")
    assert res.exit_code == 0, res.output
    study = only_study(tmp_path / "k.study")
    spent = tuning.spent_s(study)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    for pid in (int(dead.stdout), os.getpid()):  # planted: a killed run's trial, and a live one
        trial = study.ask()
        trial.set_user_attr("pid", pid)
        trial.set_user_attr("host", socket.gethostname())
    time.sleep(1)
    res = tune(data, out, "--trials", "2")
    assert res.exit_code == 0, res.output
    study = only_study(tmp_path / "k.study")
    states = [t.state for t in study.trials]
    assert states.count(optuna.trial.TrialState.RUNNING) == 1  # the live one
    assert (
        states.count(optuna.trial.TrialState.FAIL) == 1
        and states.count(optuna.trial.TrialState.COMPLETE) == 2
    )
    third = next(t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and t.number > 0)
    assert tuning.spent_s(study) == pytest.approx(
        spent + (third.datetime_complete - third.datetime_start).total_seconds()
    )  # the failed trial's second of downtime is not


def test_without_closed_loops_the_score_says_so_and_other_families_run_bare(data, tmp_path):
    out = tmp_path / "o.toml"
    res = tune(data, out, "--trials", "1", "--initial-states", "0")
    assert res.exit_code == 0 and "not scored" in res.output, res.output
    recipe = load_recipe(out)
    assert "cost_excess" not in recipe.found
    (trial,) = only_study(tmp_path / "o.study").trials
    assert trial.value == pytest.approx(
        max(trial.user_attrs["max_e_N"] / 0.02, trial.user_attrs["bellman_gap"] / 0.05)
    )
    res = tune(data, tmp_path / "s.toml", "--trials", "1", "--family", "stepmlp")
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "s.study" / "reports" / "trial-0" / "report.json").read_text())
    assert not report["header"]["policy"].startswith(("safe(", "filter("))  # the suite judges stepmlp bare


def test_a_study_is_named_by_the_code_that_scores_it(monkeypatch):
    first = tuning.search_code()
    assert len(first) == 64 and tuning.search_code() == first


def test_a_stalled_trial_is_pruned_with_its_reason(data, monkeypatch, tmp_path):
    def saturating(trial, family, problem, imitation, iterations):
        trial.suggest_float("lr", 1e-4, 3e-2, log=True)
        return {"arch": "gru=8,head=8x1", "lr": 1.0, "grad-clip": 0.0, "batch": 32, "iterations": 80}

    monkeypatch.setattr(tuning, "suggest", saturating)
    out = tmp_path / "bad.toml"
    res = tune(data, out, "--trials", "1", "--iterations", "80")
    assert res.exit_code == 2 and "no trial finished" in res.output
    study = only_study(tmp_path / "bad.study")
    (trial,) = study.trials
    assert trial.state == optuna.trial.TrialState.PRUNED
    why = trial.user_attrs["pruned"]  # kept in the journal, and the progress line says it
    assert why.startswith(("stalled at iteration", "diverged", "training diverged")), why
    assert f"trial 0: pruned, {why}" in res.output
    assert not out.exists()


def test_trials_run_on_the_dask_workers(data, tmp_path):
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            out = tmp_path / "dask.toml"
            res = tune(data, out, "--trials", "2", "--scheduler", cluster.scheduler_address)
            assert res.exit_code == 0, res.output
            workers = set(client.run(os.getpid).values())
    study = only_study(tmp_path / "dask.study")
    pids = {t.user_attrs.get("pid") for t in study.trials}
    assert len(study.trials) >= 2 and pids <= workers and os.getpid() not in pids


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--budget", "abc"], "--budget must look like"),
        (["--trial-time", "-5"], "--trial-time must"),
        (["--eval-dataset", "/nonexistent"], "is not a dataset folder"),
    ],
)
def test_tune_refuses_bad_input_in_one_line_with_exit_2(data, tmp_path, extra, message):
    res = tune(data, tmp_path / "r.toml", *extra)
    assert res.exit_code == 2 and message in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "r.toml").exists()


def test_a_rerun_with_other_data_is_another_study_and_a_failed_trial_does_not_block_it(data, tmp_path):
    out = tmp_path / "r.toml"
    res = tune(data, out, "--trials", "1", "--iterations", "5")
    assert res.exit_code == 0, res.output
    res = tune(data, out, "--trials", "1", "--iterations", "6")  # other settings: a new study, one new trial
    assert res.exit_code == 0, res.output
    names = optuna.get_all_study_names(tuning.study_storage(tmp_path / "r.study"))
    assert len(names) == 2 and load_recipe(out).train["iterations"] == 6


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--problem", "double_integrator:v_max=2"], "at its defaults"),
        (["--seed", "-1"], "-1"),
        (["--out", "."], "is a directory"),
    ],
)
def test_tune_refuses_what_it_could_not_finish_before_searching(data, extra, message):
    res = tune(data, "r.toml", *extra)
    assert res.exit_code == 2 and message in res.output, res.output


def test_tune_refuses_to_score_on_the_imitated_data_and_points_it_cannot_rebuild(data, tmp_path):
    args = [
        "--quiet",
        "tune",
        "--problem",
        "double_integrator",
        "--iterations",
        "5",
        "--out",
        str(tmp_path / "r.toml"),
    ]
    same = CliRunner().invoke(
        main, [*args, "--eval-dataset", str(data / "eval"), "--imitation-dataset", str(data / "eval")]
    )
    assert same.exit_code == 2 and "held-out" in same.output
    points = tmp_path / "p.jsonl"
    points.write_text('{"x0": [0.0, 0.0], "ref": ' + str([[1.0]] * 15) + "}\n")
    built = tmp_path / "pts"
    build = [
        "--quiet",
        "build-dataset",
        "--problem",
        "double_integrator",
        "--points",
        str(points),
        "--workers",
        "1",
    ]
    assert CliRunner().invoke(main, [*build, "--out", str(built)]).exit_code == 0
    res = CliRunner().invoke(
        main, [*args, "--eval-dataset", str(data / "eval"), "--imitation-dataset", str(built)]
    )
    assert res.exit_code == 2 and "--points" in res.output


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--budget", "inf"], "positive finite"),
        (["--budget", "1e400"], "positive finite"),
        (["--study", "FILE"], "study folder --study"),
    ],
)
def test_tune_refuses_an_endless_budget_and_an_unusable_study_folder_before_any_trial(
    data, tmp_path, extra, message
):
    (tmp_path / "FILE").write_text("")
    extra = [str(tmp_path / "FILE") if a == "FILE" else a for a in extra]
    res = tune(data, tmp_path / "r.toml", "--trials", "1", *extra)
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, res.output
    assert not (tmp_path / "r.study").exists()


def test_tune_refuses_a_dataset_of_another_problem_before_any_trial(data, tmp_path):
    other = tmp_path / "lq"
    build_dataset(other, "lq", horizons=range(1, 4), samples=2, seed=0, workers=1, progress=False)
    args = [
        "--quiet",
        "tune",
        "--problem",
        "double_integrator",
        "--trials",
        "1",
        "--eval-dataset",
        str(other),
    ]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "r.toml")])
    assert res.exit_code == 2 and "not double_integrator" in res.output, res.output
    assert not (tmp_path / "r.study").exists()


def test_a_trial_cut_by_the_trial_time_is_pruned_and_warm_up_fits_the_run(data, tmp_path):
    """A recipe must train in --trial-time as it was scored; a warm-up is at most a tenth of the run."""
    res = tune(data, tmp_path / "t.toml", "--trials", "1", "--trial-time", "0.01s")
    assert res.exit_code == 2 and "no trial finished" in res.output
    (trial,) = only_study(tmp_path / "t.study").trials
    assert trial.state == optuna.trial.TrialState.PRUNED
    res = tune(data, tmp_path / "w.toml", "--trials", "2")
    assert res.exit_code == 0, res.output
    assert load_recipe(tmp_path / "w.toml").train["warmup"] <= 3  # 30 iterations


def test_options_the_data_cannot_train_prune_the_trial_instead_of_ending_the_search(
    data, tmp_path, monkeypatch
):
    """An mlp bank imitating a dataset labelled at N = 5, 10, 15 only, without tails (planted)."""
    build_dataset(
        tmp_path / "d5",
        "double_integrator",
        horizons=[5, 10, 15],
        samples=3,
        seed=1,
        workers=1,
        progress=False,
    )
    real = tuning.suggest

    def no_tails(trial, family, problem, imitation, iterations):
        return {**real(trial, family, problem, imitation, iterations), "imitation-tails": False}

    monkeypatch.setattr(tuning, "suggest", no_tails)
    args = ["--quiet", "tune", "--problem", "double_integrator", "--family", "mlp", "--trials", "1"]
    args += ["--iterations", "20", "--initial-states", "0", "--eval-dataset", str(data / "eval")]
    args += ["--imitation-dataset", str(tmp_path / "d5"), "--out", str(tmp_path / "m.toml")]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and "no trial finished" in res.output, res.output
    (trial,) = only_study(tmp_path / "m.study").trials
    assert trial.state == optuna.trial.TrialState.PRUNED


@pytest.mark.parametrize(
    "options, message",
    [
        ({"lr": 0.001, 'out = "/etc/x"\nbatch': 1}, "a key is not a name"),
        ({"lr": 0.001, "out": "/tmp/elsewhere.pt"}, "may not set out"),
        ("not a table", "has no options table"),
    ],
)
def test_a_recipe_from_a_tampered_journal_is_refused_not_written(data, tmp_path, options, message):
    """The journal is a data file: a trial's options there never reach the recipe unchecked."""
    out = tmp_path / "j.toml"
    res = tune(data, out, "--trials", "1")
    assert res.exit_code == 0, res.output
    written = out.read_bytes()
    study = only_study(tmp_path / "j.study")
    planted = study.ask()  # the best trial, with options a hostile file gave it
    for key, value in {"options": options, "max_e_N": 0.0, "bellman_gap": 0.0}.items():
        planted.set_user_attr(key, value)
    study.tell(planted, -1.0)
    res = tune(data, out, "--trials", "2")
    assert res.exit_code == 2 and message in res.output, res.output
    assert out.read_bytes() == written
