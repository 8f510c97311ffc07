"""Training that cannot silently die: health records, stalls, clipping, the loss scale, recipes."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from harness.policies.checkpoint import load_checkpoint
from harness.policies.health import STALL_WINDOW, Health, saturation
from harness.policies.recipes import RECIPE_OPTIONS, dump_recipe, load_recipe, parse_recipe, shipped
from harness.policies.rmpc import Arch
from harness.policies.training import (
    LEGACY,
    PolicyError,
    Trainer,
    TrainSettings,
    cost_scale,
    imitation_objective,
)

from harness.cli import main
from harness.problems import get_problem

DI = {"name": "double_integrator", "params": {}}
TINY = Arch(hidden=8, head=(8,), activation="relu")


def settings(**kw):
    base = dict(problem=DI, arch=TINY, horizons=(5,), lr=1e-2, batch=32, seed=1, objective="balanced")
    return TrainSettings(**{**base, **kw})


def test_saturation_counts_outputs_whose_tanh_derivative_vanished():
    low, high = np.array([-2.0]), np.array([2.0])
    u = np.array([[0.0], [1.9], [2.0], [-2.0]])  # tanh 0, 0.95, 1, -1
    assert saturation(u, low, high) == 0.5


def test_health_calls_frozen_controls_a_stall_and_moving_ones_ok():
    low, high = np.array([-1.0]), np.array([1.0])
    frozen, moving = Health(low, high), Health(low, high)
    u = np.linspace(-0.5, 0.5, 10)[:, None]
    for k in range(STALL_WINDOW + 1):
        frozen.measure(u)
        moving.measure(u + 1e-3 * k)
    assert frozen.verdict() == "stalled" and "moved at most" in frozen.explain()
    assert moving.verdict() == "ok" and moving.explain() == ""


def test_health_calls_outputs_pinned_to_the_bounds_a_stall_even_when_they_flip():
    low, high = np.array([-1.0]), np.array([1.0])
    health = Health(low, high)
    for k in range(STALL_WINDOW + 1):
        rec = health.measure(np.full((10, 1), (-1.0) ** k))  # bang-bang, flipping every record
    assert rec["moved"] == 1.0 and rec["saturated"] == 1.0  # the whole range, every record
    assert health.verdict() == "stalled" and "saturated" in health.explain()
    once = Health(low, high)
    once.measure(np.ones((10, 1)))
    assert once.verdict() == "saturated" and once.explain().startswith("warning")


def recipe_file(tmp_path, name="r.toml", **train):
    text = dump_recipe(
        parse_recipe({"problem": "double_integrator", "family": "rmpc-balanced", "train": train}, name)
    )
    path = tmp_path / name
    path.write_text(text)
    return path


def run_recipe(tmp_path, recipe, *extra):
    out = tmp_path / "p.pt"
    args = [
        "train",
        "--recipe",
        str(recipe),
        "--out",
        str(out),
        "--eval-every",
        "10",
        "--threads",
        "1",
        *extra,
    ]
    res = CliRunner().invoke(main, ["--quiet", *args])
    records = [json.loads(line) for line in out.with_suffix(".jsonl").read_text().splitlines()]
    return res, records


def test_a_planted_saturating_recipe_is_reported_stalled_and_a_sound_one_is_not(tmp_path):
    common = {"arch": "gru=8,head=8x1", "horizon": 5, "batch": 32, "iterations": 80}
    bad = recipe_file(tmp_path, "bad.toml", **common, lr=1.0, **{"grad-clip": 0})
    res, records = run_recipe(tmp_path, bad)
    assert res.exit_code == 1, res.output
    assert "stalled:" in res.output and "lower the lr" in res.output
    assert records[-1]["status"] == "stalled" and records[-1]["saturated"] >= 0.9
    assert all("grad_norm" in r for r in records)
    good = recipe_file(tmp_path, "good.toml", **common, lr=1e-2)
    res, records = run_recipe(tmp_path, good)
    assert res.exit_code == 0, res.output
    assert "stalled" not in res.output and all("status" not in r for r in records)


def test_gradient_clipping_bounds_the_step_and_is_logged():
    clipped, free = Trainer(settings(grad_clip=1e-3)), Trainer(settings(grad_clip=0.0))
    clipped.step(), free.step()
    assert clipped.grad_norms == pytest.approx(free.grad_norms)  # the same first batch and net
    assert clipped.grad_norms[0] > 1e-3
    norm = torch.linalg.vector_norm(torch.cat([p.grad.flatten() for p in clipped.net.parameters()]))
    assert float(norm) == pytest.approx(1e-3, rel=1e-4)
    assert clipped.measure()["clipped"] == 1.0 and "clipped" not in free.measure()


def test_the_loss_scale_is_the_cost_of_the_centred_controls_and_is_stored():
    trainer = Trainer(settings())
    pb = get_problem(DI)
    x0, ref = trainer.probe
    assert trainer.settings.loss_scale == pytest.approx(cost_scale(pb, x0, ref))
    assert trainer.settings.loss_scale == pytest.approx(
        float(np.mean(pb.cost(x0, np.zeros((*ref.shape[:2], 1)), ref)))
    )
    stored = trainer.checkpoint().config["training"]
    assert stored["loss_scale"] == trainer.settings.loss_scale and stored["grad_clip"] == 1.0


def test_a_run_stored_before_clipping_and_scaling_resumes_as_it_was_trained():
    stored = settings().as_dict()
    for key in ("grad_clip", "loss_scale"):
        del stored[key]
    old = TrainSettings.from_dict(stored)
    assert (old.grad_clip, old.loss_scale) == (LEGACY["grad_clip"], LEGACY["loss_scale"]) == (0.0, 1.0)
    assert Trainer(old).settings.loss_scale == 1.0


def test_a_warm_start_imitates_first_then_minimises_the_cost(tmp_path, di_dataset):
    trainer = Trainer(settings(dataset=str(di_dataset), imitation_iterations=3))
    phases = []
    for _ in range(5):
        phases.append(trainer.imitating())
        trainer.step()
    assert phases == [True, True, True, False, False]
    x0, ref, rows = trainer.imitation_batch()
    assert float(trainer.imitation_loss(x0, ref, rows).detach()) >= 0
    with pytest.raises(PolicyError, match="needs a dataset"):
        settings(imitation_iterations=3)
    with pytest.raises(PolicyError, match="paper or balanced"):
        settings(objective="imitation", dataset=str(di_dataset), imitation_iterations=3)


@pytest.fixture(scope="module")
def di_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "di"
    res = CliRunner().invoke(
        main,
        [
            "--quiet",
            "build-dataset",
            "--problem",
            "double_integrator",
            "--horizons",
            "1-5",
            "--samples",
            "8",
            "--workers",
            "1",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.parametrize(
    "table, message",
    [
        (
            {"problem": "double_integrator", "family": "rmpc-balanced", "train": {"out": "/etc/passwd"}},
            "may not set out",
        ),
        (
            {"problem": "double_integrator", "family": "rmpc-balanced", "train": {"sampler": "x.toml"}},
            "may not set",
        ),
        (
            {"problem": "double_integrator", "family": "rmpc-balanced", "train": {"imitation-dataset": "d"}},
            "may not",
        ),
        ({"problem": "pkg.mod:Class", "family": "rmpc-balanced"}, "registered problem"),
        ({"problem": "double_integrator", "family": "gpt"}, "family must be"),
        ({"problem": "double_integrator", "family": "mlp", "code": "import os"}, "unknown key"),
        ({"problem": "double_integrator", "family": "mlp", "train": {"lr": [1]}}, "number or a string"),
        ({"problem": "double_integrator", "family": "mlp", "imitation": {"out": "x"}}, "not 'out'"),
        ({"problem": "double_integrator", "family": "mlp", "train": {"imitation-iterations": 5}}, "samples"),
    ],
)
def test_a_recipe_names_option_values_only(table, message):
    with pytest.raises(PolicyError, match=message):
        parse_recipe(table, "r.toml")


def test_recipe_options_are_train_options_without_paths():
    from harness.commands.train import train

    names = {p.name for p in train.params}
    assert {o.replace("-", "_") for o in RECIPE_OPTIONS} <= names
    assert not {"out", "log_path", "sampler", "imitation_dataset", "eval_dataset", "resume"} & set(
        RECIPE_OPTIONS
    )


def test_train_refuses_a_recipe_for_another_problem_and_lets_the_command_line_win(tmp_path):
    recipe = recipe_file(tmp_path, lr=1.0, iterations=2, arch="gru=8,head=8x1", horizon=3)
    res = CliRunner().invoke(main, ["train", "--recipe", str(recipe), "--problem", "vehicle"])
    assert res.exit_code == 2 and "is for double_integrator, not vehicle" in res.output
    res = CliRunner().invoke(main, ["train", "--recipe", str(recipe), "--lr", "abc"])
    assert res.exit_code == 2
    res, _ = run_recipe(tmp_path, recipe, "--lr", "0.001")
    assert res.exit_code == 0, res.output
    from harness.policies.checkpoint import load_checkpoint

    training = load_checkpoint(tmp_path / "p.pt").config["training"]
    assert training["lr"] == 0.001 and training["batch"] == 256
    assert training["horizons"] == [3] and training["objective"] == "balanced"
    bad = tmp_path / "bad.toml"
    bad.write_text('problem = "double_integrator"\nfamily = "rmpc-balanced"\n[train]\nlr = "fast"\n')
    res = CliRunner().invoke(main, ["train", "--recipe", str(bad)])
    assert res.exit_code == 2 and "lr = 'fast'" in res.output


def test_a_warm_start_recipe_without_its_dataset_says_how_to_build_it(tmp_path):
    path = tmp_path / "w.toml"
    path.write_text(
        'problem = "double_integrator"\nfamily = "rmpc-balanced"\n[train]\nimitation-iterations = 100\n'
        "[imitation]\nsamples = 400\nseed = 11\n"
    )
    res = CliRunner().invoke(main, ["train", "--recipe", str(path)])
    assert res.exit_code == 2
    assert (
        "harness build-dataset --problem double_integrator --out DATA --samples 400 --seed 11" in res.output
    )


def test_every_shipped_recipe_loads_under_the_name_the_suite_looks_it_up_by():
    for name in shipped():
        recipe = load_recipe(name)
        assert recipe.source.endswith(f"{name}.toml") and name == f"{recipe.problem}-{recipe.family}"
        get_problem(recipe.problem)


def test_the_suite_summary_of_a_stalled_training_log_says_stalled(tmp_path):
    from harness.experiments.records import training_summary

    log = tmp_path / "t.jsonl"
    first, last = '{"iteration": 10, "wall_s": 1.0}', '{"iteration": 20, "wall_s": 2.0, "status": "stalled"}'
    log.write_text(f"{first}\n{last}\n")
    assert training_summary(log) == {"train_s": 2.0, "iterations": 20, "train_status": "stalled"}
    log.write_text('{"iteration": 20, "wall_s": 2.0, "status": "rm -rf"}\n')
    assert "damaged" in training_summary(log)["train_note"]
    log.write_text('{"iteration": 20, "wall_s": 2.0}\n')
    assert "train_status" not in training_summary(log)


def test_the_warm_start_ends_with_fresh_adam_moments_and_a_new_warm_up(di_dataset):
    from harness.policies.training import learning_rate

    s = settings(dataset=str(di_dataset), imitation_iterations=3, warmup=4, lr=1e-2)
    assert [learning_rate(s, i) for i in range(8)] == pytest.approx(
        [1e-2 * k / 4 for k in (1, 2, 3)] + [1e-2 * k / 4 for k in (1, 2, 3, 4)] + [1e-2]
    )
    trainer = Trainer(s)
    for _ in range(3):
        trainer.step()
    moments = trainer.optimizer.state[next(iter(trainer.net.parameters()))]["step"]
    assert float(moments) == 3
    trainer.step()  # the first rollout step: counted from 1 again
    assert float(trainer.optimizer.state[next(iter(trainer.net.parameters()))]["step"]) == 1


def test_visited_states_become_points_and_pooled_datasets_train(tmp_path, di_dataset):
    """One DAgger round: the states a policy visits, labelled by build-dataset --points, pooled."""
    from harness.policies import load_policy

    from harness.dataset import load_dataset
    from harness.experiments.visits import visited_points, write_points
    from harness.simulation import from_first, model_step, policy_controller, simulate

    policy = load_policy("rmpc:pretrained/double_integrator", "double_integrator")
    points = visited_points(policy, None, states=2, steps=4, horizon=5, seed=3)
    assert [p["id"] for p in points] == [f"visit-3-{i}-{k}" for i in range(2) for k in range(1, 5)]
    # the points are the closed loop's own states and reference windows
    from harness.sampling import make_sampler

    # (each window is N_max = 15 steps long, though the loop ran at 5: a policy trained on the
    # points takes N_max steps of reference)
    x0, ref = make_sampler(policy.problem, None, n_ref=4 + 15).draw(np.random.default_rng(3), 2)
    run = simulate(policy_controller(policy), model_step(policy.problem), x0, from_first(ref), 4, 5)
    assert np.allclose(points[5]["x0"], run.x[1, 2]) and np.allclose(points[5]["ref"], ref[1, 2:17])
    write_points(points, tmp_path / "v.jsonl")
    res = CliRunner().invoke(
        main,
        ["--quiet", "build-dataset", "--problem", "double_integrator", "--points", str(tmp_path / "v.jsonl"),
         "--horizons", "1-5", "--workers", "1", "--out", str(tmp_path / "visited")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(load_dataset(tmp_path / "visited").x0) == len(points)
    pooled = Trainer(settings(objective="imitation", dataset=(str(di_dataset), str(tmp_path / "visited"))))
    assert len(pooled.data.x0) == 8 + len(points)
    pooled.step()
    training = pooled.checkpoint().config["training"]
    stored = TrainSettings.from_dict({k: v for k, v in training.items() if k not in ("iteration", "wall_s")})
    assert stored.datasets == (str(di_dataset), str(tmp_path / "visited"))


def test_trajectory_tails_are_the_exact_optima_of_the_shorter_problems(di_dataset):
    """The principle of optimality, checked against the double integrator's QP oracle."""
    from harness.policies.training import Evaluator

    pb = get_problem(DI)
    plain = Evaluator.from_dataset(di_dataset, pb)
    tails = Evaluator.from_dataset(di_dataset, pb, tails=True)
    assert tails.base.sum() == len(plain.x0) == 8 and len(tails.x0) == 8 + 8 * sum(n - 1 for n in range(1, 6))
    rows = np.flatnonzero(~tails.base)
    checked = 0
    for m, u in tails.u0.items():
        mine = rows[np.isfinite(u[rows, 0])]
        if not len(mine):  # N = 5, the longest, is no other horizon's tail
            assert m == 5
            continue
        exact = pb.optimal_controls(tails.x0[mine], tails.ref[mine], m)[:, 0]
        np.testing.assert_allclose(u[mine], exact, atol=1e-6)
        checked += len(mine)
    assert checked == len(rows)  # every tail row has exactly one label
    trainer = Trainer(settings(objective="imitation", dataset=str(di_dataset), imitation_tails=True))
    x0, ref, batch_rows = trainer.imitation_batch()
    assert tails.base[batch_rows.numpy()].sum() == trainer.settings.batch - trainer.settings.batch // 2
    assert float(trainer.loss(x0, ref, batch_rows).detach()) >= 0


def test_tails_label_the_horizons_between_those_a_dataset_was_labelled_at(tmp_path):
    """Labels at N = 2, 4 alone give N = 1 and 3 through their tails (QP oracle), not dead rows."""
    from harness.policies.training import Evaluator

    from harness.dataset import build_dataset

    pb = get_problem(DI)
    build_dataset(tmp_path / "d", DI, horizons=[2, 4], samples=3, seed=0, workers=1, progress=False)
    tails = Evaluator.from_dataset(tmp_path / "d", pb, tails=True)
    assert sorted(tails.u0) == [1, 2, 3, 4]
    rows = np.flatnonzero(~tails.base)
    labelled = np.zeros(len(tails.x0), dtype=int)
    for m, u in tails.u0.items():
        mine = rows[np.isfinite(u[rows, 0])]
        if len(mine):
            np.testing.assert_allclose(
                u[mine], pb.optimal_controls(tails.x0[mine], tails.ref[mine], m)[:, 0], atol=1e-6
            )
        labelled[mine] += 1
    assert np.all(labelled[rows] == 1)  # every tail row has its label


def test_health_measures_only_the_horizons_a_bank_answers_for():
    low, high = np.array([-1.0]), np.array([1.0])
    health = Health(low, high)
    u = np.full((4, 15, 1), np.nan)
    for _ in range(STALL_WINDOW + 1):
        u[:, [4, 14]] = 1.0  # a 5,15 bank pinned to the bound, the other columns NaN
        rec = health.measure(u)
    assert rec["saturated"] == 1.0 and rec["moved"] == 0.0 and health.verdict() == "stalled"


def test_dataset_visit_takes_the_policys_problem_and_refuses_in_one_line(tmp_path):
    run = CliRunner().invoke
    out = tmp_path / "new" / "folder" / "v.jsonl"  # missing folders are made
    res = run(main, ["dataset", "visit", "--policy", "rmpc:pretrained/double_integrator", "--states", "1",
                     "--steps", "3", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(json.loads(out.read_text().splitlines()[0])["ref"]) == 15  # N_max, the default horizon
    zero = ["dataset", "visit", "--policy", "zero", "--problem", "double_integrator", "--states", "1"]
    res = run(main, [*zero, "--steps", "3", "--out", str(out)])
    assert res.exit_code == 0 and len(json.loads(out.read_text().splitlines()[0])["ref"]) == 15  # not 10^6
    for extra, message in (
        (["--out", str(tmp_path)], "is a directory"),
        (["--out", str(tmp_path / "v.jsonl"), "--seed", "-1"], "-1"),
        (
            [
                "--out",
                str(out),
                "--policy",
                "tests.policies_for_tests:raising",
                "--problem",
                "double_integrator",
            ],
            "raised",
        ),
        (["--out", str(out), "--policy", "tests.policies_for_tests:raising"], "cannot load policy"),
    ):
        args = [
            "dataset",
            "visit",
            "--policy",
            "rmpc:pretrained/double_integrator",
            "--states",
            "1",
            "--steps",
            "3",
        ]
        res = run(main, [*args, *extra])
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, res.output


def test_the_safety_layer_refuses_a_bank_without_every_horizon(tmp_path):
    from harness.policies import load_policy

    out = tmp_path / "m.pt"
    res = CliRunner().invoke(
        main, ["--quiet", "train", "--problem", "double_integrator", "--policy", "mlp", "--horizon", "5,15",
               "--arch", "gru=8,head=8x1", "--iterations", "2", "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    with pytest.raises(PolicyError, match="every c = 1..15"):
        load_policy(f"safe:mlp:{out}", "double_integrator")


class _Constant(torch.nn.Module):
    """A policy answering one learnable control for every state: the best fit of a jump in u0*."""

    def __init__(self) -> None:
        super().__init__()
        self.c = torch.nn.Parameter(torch.tensor(0.5))

    def forward(self, x0, ref):
        return self.c.expand(x0.shape[0], 1, 1)


@pytest.mark.parametrize("loss, fit", [("squared", 1 / 3), ("absolute", 0.0)])
def test_the_absolute_imitation_loss_fits_one_side_of_a_jump_and_the_squared_the_mean(loss, fit):
    """Labels 0, 0, 1 across a switching surface: the squared loss's best constant is their mean (e_N
    0.44), the absolute loss's their median (e_N 0.33, the least e_N a constant can have)."""
    net = _Constant()
    targets = {1: torch.tensor([[0.0], [0.0], [1.0]])}
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(2000):
        opt.zero_grad()
        x0, ref = torch.zeros(3, 2), torch.zeros(3, 1, 1)
        imitation_objective(net, x0, ref, targets, torch.ones(1), loss).backward()
        opt.step()
    assert float(net.c) == pytest.approx(fit, abs=0.01)


def test_a_run_stored_before_the_imitation_loss_option_resumes_with_the_squared_loss():
    stored = settings(objective="imitation", dataset="d").as_dict()
    del stored["imitation_loss"]
    assert TrainSettings.from_dict(stored).imitation_loss == "squared"
    assert settings().imitation_loss == "absolute"
    with pytest.raises(PolicyError, match="unknown imitation loss"):
        settings(imitation_loss="huber")


def _trained(tmp_path, name="base.pt", **kw):
    runner = CliRunner()
    args = ["train", "--problem", "double_integrator", "--policy", "rmpc", "--arch", "gru=8,head=8x1"]
    args += ["--horizon", "5", "--batch", "16", "--iterations", "3", "--eval-every", "100"]
    res = runner.invoke(main, [*args, "--out", str(tmp_path / name), *kw.get("extra", [])])
    return res


def test_a_run_initialised_from_a_checkpoint_starts_at_its_weights_and_records_it(tmp_path):
    assert _trained(tmp_path).exit_code == 0
    base = tmp_path / "base.pt"
    digest = hashlib.sha256(base.read_bytes()).hexdigest()
    s = settings(arch=Arch(8, (8,)), init_from={"path": str(base), "sha256": digest})
    theirs = load_checkpoint(base, "rmpc").weights
    mine = Trainer(s).net.state_dict()
    assert all(torch.equal(mine[k], theirs[k]) for k in theirs)
    fresh = Trainer(settings(arch=Arch(8, (8,)))).net.state_dict()
    assert not all(torch.equal(fresh[k], theirs[k]) for k in theirs)  # the positive control
    res = _trained(tmp_path, "tuned.pt", extra=["--init-from", str(base), "--objective", "paper"])
    assert res.exit_code == 0, res.output
    stored = load_checkpoint(tmp_path / "tuned.pt", "rmpc").config["training"]["init_from"]
    assert stored == {"path": str(base.absolute()), "sha256": digest}
    base.unlink()  # a resume continues its own weights and never reads the initial ones again
    res = CliRunner().invoke(main, ["train", "--resume", str(tmp_path / "tuned.pt"), "--iterations", "4"])
    assert res.exit_code == 0, res.output


def test_init_from_refuses_another_architecture_a_changed_file_and_a_missing_one(tmp_path):
    assert _trained(tmp_path).exit_code == 0
    base = tmp_path / "base.pt"
    digest = hashlib.sha256(base.read_bytes()).hexdigest()
    with pytest.raises(PolicyError, match="other arch"):
        Trainer(settings(arch=Arch(16, (8,)), init_from={"path": str(base), "sha256": digest}))
    with pytest.raises(PolicyError, match="path and sha256"):
        settings(init_from={"path": str(base)})
    with pytest.raises(PolicyError, match="changed since"):
        Trainer(settings(arch=Arch(8, (8,)), init_from={"path": str(base), "sha256": "0" * 64}))
    res = _trained(tmp_path, "x.pt", extra=["--init-from", str(tmp_path / "none.pt")])
    assert res.exit_code == 2 and "--init-from" in res.output and "Traceback" not in res.output


def test_train_refuses_init_from_with_resume_a_loss_without_imitation_and_a_dataset_twice(
    tmp_path, di_dataset
):
    assert _trained(tmp_path).exit_code == 0
    base = str(tmp_path / "base.pt")
    runner = CliRunner()
    res = runner.invoke(main, ["train", "--resume", base, "--iterations", "4", "--init-from", base])
    assert res.exit_code == 2 and "drop --init-from" in res.output
    res = _trained(tmp_path, "l.pt", extra=["--imitation-loss", "squared"])
    assert res.exit_code == 2 and "needs --imitation-dataset" in res.output
    twice = ["--objective", "imitation", "--imitation-dataset", str(di_dataset)]
    res = _trained(
        tmp_path, "t.pt", extra=[*twice, "--imitation-dataset", str(di_dataset / ".." / di_dataset.name)]
    )
    assert res.exit_code == 2 and "given twice" in res.output


def test_dataset_visit_writes_every_visited_state_after_the_first(tmp_path):
    out = tmp_path / "v.jsonl"
    res = CliRunner().invoke(
        main,
        ["dataset", "visit", "--policy", "rmpc:pretrained/double_integrator", "--states", "2", "--steps", "5",
         "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(out.read_text().splitlines()) == 2 * 5  # x_1..x_5 of each loop
