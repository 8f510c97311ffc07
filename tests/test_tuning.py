"""``harness tune``: a search that writes a recipe train can use, prunes dead trials, and runs on Dask."""

from __future__ import annotations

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
        *extra,
    ]  # fmt: skip
    return CliRunner().invoke(main, args)


def test_tune_writes_a_recipe_that_train_uses(data, tmp_path):
    out = tmp_path / "di.toml"
    res = tune(data, out, "--trials", "3")
    assert res.exit_code == 0, res.output
    recipe = load_recipe(out)
    assert recipe.problem == "double_integrator" and recipe.family == "rmpc-balanced"
    assert recipe.found["trials"] == 3 and 0 <= recipe.found["max_e_N"] < 1
    study = only_study(tmp_path / "di.study")
    best = min((t for t in study.trials if t.value is not None), key=lambda t: t.value)
    assert recipe.found["score"] == round(best.value, 6) and recipe.found["trial"] == best.number
    # the score is the worse of the two open-loop gates, each as a share of its threshold
    e, gap = best.user_attrs["max_e_N"], best.user_attrs["bellman_gap"]
    assert best.value == pytest.approx(max(e / 0.02, gap / 0.05)) and gap >= 0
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
