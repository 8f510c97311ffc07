"""Algorithm 1 and its variants: J decreases, the balanced restart is the paper's objective
from a fresh state, skipping unstarted rows changes nothing, the lr schedule is a function of
the iteration, resume is exact, and ``harness train`` keeps its promises."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from harness.policies import load_policy
from harness.policies.base import PolicyError
from harness.policies.checkpoint import CheckpointError, save_checkpoint
from harness.policies.rmpc import Arch
from harness.policies.runs import train_runs
from harness.policies.training import (
    COSINE_FLOOR,
    Evaluator,
    Trainer,
    TrainSettings,
    learning_rate,
    masked_rollout_terms,
    rmpc_objective,
    rollout_terms,
)

from harness.cli import main
from harness.problems import DoubleIntegrator

TINY = Arch(hidden=8, head=(8,), activation="relu")
LQ = {"name": "lq", "params": {}}


def settings(**kw):
    base = dict(problem=LQ, arch=TINY, horizons=(5,), lr=1e-2, batch=32, seed=1)
    return TrainSettings(**{**base, **kw})


def held_out_cost(trainer, seed=99):
    x0, ref = trainer.sampler.draw(np.random.default_rng(seed), 256)
    with torch.no_grad():
        return float(trainer.loss(torch.tensor(x0).float(), torch.tensor(ref).float(), None))


@pytest.mark.parametrize("kw", [{}, {"objective": "balanced"}, {"kind": "mlp", "horizons": (3, 5)}])
def test_training_decreases_the_objective_on_a_tiny_budget(kw):
    trainer = Trainer(settings(**kw))
    before = held_out_cost(trainer)
    trainer.run(60, quiet=True)
    after = held_out_cost(trainer)
    assert after < 0.8 * before, (before, after)


def test_balanced_restart_at_step_s_is_the_paper_objective_of_the_remaining_horizon():
    trainer = Trainer(settings())
    x0, ref = (torch.tensor(a).float() for a in trainer.sampler.draw(np.random.default_rng(0), 16))
    net, pb = trainer.net, trainer.problem
    with torch.no_grad():
        assert torch.equal(
            rmpc_objective(net, pb, x0, ref, torch.ones(16, dtype=torch.long)),
            rmpc_objective(net, pb, x0, ref, None),
        )
        restarted = rmpc_objective(net, pb, x0, ref, torch.full((16,), 3))
        assert torch.allclose(restarted, rmpc_objective(net, pb, x0, ref[:, 2:], None))


class Terminal(DoubleIntegrator):
    """The double integrator (its |v| <= 1 constraint) plus a terminal cost."""

    def terminal_cost(self, x_last, r_last, ops):
        return 10.0 * (x_last[..., 0] - r_last[..., 0]) ** 2


@pytest.mark.parametrize("problem", ["lq", "terminal"])
def test_skipping_unstarted_rows_gives_the_masked_rollout_and_its_gradients(problem):
    """Random starts (some rows never start before step N): per-row cost, penalty and gradient."""
    pb = {"lq": None, "terminal": Terminal()}[problem]
    trainer = Trainer(settings(problem=LQ if pb is None else {"name": "double_integrator", "params": {}}))
    pb = pb or trainer.problem
    x0, ref = (torch.tensor(a).float() for a in trainer.sampler.draw(np.random.default_rng(2), 64))
    x0 = 3 * x0  # far out: the double integrator's constraint is violated on some rows
    starts = torch.as_tensor(np.random.default_rng(3).integers(1, ref.shape[1] + 1, 64))
    starts[:3] = ref.shape[1]  # rows that only take the last step
    params = list(trainer.net.parameters())
    terms = [fn(trainer.net, pb, x0, ref, starts) for fn in (rollout_terms, masked_rollout_terms)]
    for new, old in zip(*terms, strict=True):
        torch.testing.assert_close(new, old, rtol=1e-6, atol=1e-6)
    assert problem == "lq" or float(terms[1][1].detach().max()) > 0  # the penalty term is exercised
    grads = [torch.autograd.grad((cost + 10 * pen + e.sum(-1)).mean(), params) for cost, pen, e in terms]
    for new, old in zip(*grads, strict=True):
        torch.testing.assert_close(new, old, rtol=1e-5, atol=1e-6)


def test_lr_schedule_warms_up_linearly_and_decays_by_a_cosine_to_its_floor():
    s = settings(lr=1e-2, lr_schedule="cosine", warmup=4, decay_iterations=20)
    lr = [learning_rate(s, it) for it in range(30)]

    def cosine(it):
        return COSINE_FLOOR + (1 - COSINE_FLOOR) * (1 + np.cos(np.pi * it / 20)) / 2

    assert lr[:4] == pytest.approx([1e-2 * (it + 1) / 4 * cosine(it) for it in range(4)])
    assert lr[10] == pytest.approx(1e-2 * (1 + COSINE_FLOOR) / 2)
    assert lr[20:] == pytest.approx([1e-2 * COSINE_FLOOR] * 10)  # past the planned iterations: the floor
    assert all(a > b for a, b in zip(lr[3:20], lr[4:21], strict=True))
    assert [learning_rate(settings(lr=3e-3), it) for it in (0, 7, 10**6)] == [3e-3] * 3


def test_settings_stored_before_lr_schedules_resume_with_a_constant_lr():
    stored = settings().as_dict()
    for key in ("lr_schedule", "warmup", "decay_iterations"):
        stored.pop(key)
    old = TrainSettings.from_dict(stored)
    assert (old.lr_schedule, old.warmup, old.decay_iterations) == ("constant", 0, 0)
    assert (
        TrainSettings.from_dict(settings(lr_schedule="cosine", decay_iterations=9).as_dict()).decay_iterations
        == 9
    )


@pytest.mark.parametrize("schedule", [{}, {"lr_schedule": "cosine", "warmup": 2, "decay_iterations": 6}])
def test_resume_reproduces_an_uninterrupted_run_exactly(tmp_path, schedule):
    straight = Trainer(settings(objective="balanced", **schedule))
    straight.run(8, quiet=True)
    first = Trainer(settings(objective="balanced", **schedule))
    first.run(3, quiet=True, checkpoint_path=tmp_path / "half.pt")
    resumed = Trainer.resume(tmp_path / "half.pt")
    assert resumed.iteration == 3
    resumed.run(8, quiet=True)
    for (name, a), b in zip(
        straight.net.state_dict().items(), resumed.net.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    assert resumed.rng.bit_generator.state == straight.rng.bit_generator.state


def test_a_deployable_checkpoint_without_optimizer_state_cannot_be_resumed(tmp_path):
    trainer = Trainer(settings())
    ckpt = trainer.checkpoint()
    ckpt.resume = {}
    save_checkpoint(tmp_path / "p.pt", ckpt)
    with pytest.raises(CheckpointError, match="resume"):
        Trainer.resume(tmp_path / "p.pt")
    assert load_policy(f"rmpc:{tmp_path / 'p.pt'}").max_cycles == 5


def test_evaluator_gives_zero_for_the_exact_policy_and_more_for_a_fresh_network(lq):
    trainer = Trainer(settings())
    x0, ref = trainer.sampler.draw(np.random.default_rng(5), 40)
    ev = Evaluator(x0, ref, {n: lq.optimal_controls(x0, ref, n)[:, 0] for n in (1, 3, 5)})
    assert all(e < 1e-12 for e in ev(load_policy("closed-form", lq)).values())
    errors = ev(trainer.policy())
    assert set(errors) == {1, 3, 5} and min(errors.values()) > 1e-3


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"objective": "fancy"}, "objective"),
        ({"kind": "mlp", "objective": "balanced"}, "balanced"),
        ({"horizons": (3, 5)}, "single"),
        ({"lr": -1.0}, "lr"),
        ({"lr_schedule": "fancy"}, "schedule"),
        ({"lr_schedule": "cosine"}, "decay_iterations"),
        ({"warmup": -1}, "warmup"),
    ],
)
def test_bad_settings_are_refused(kw, match):
    with pytest.raises(PolicyError, match=match):
        settings(**kw)


def test_train_runs_reports_a_diverged_run_as_a_typed_outcome(tmp_path, monkeypatch):
    trainers = [Trainer(settings(seed=s)) for s in (3, 4)]

    def diverge():
        raise PolicyError("training diverged at iteration 1 (loss nan)")

    monkeypatch.setattr(trainers[1], "step", diverge)
    outs = [tmp_path / "a.pt", tmp_path / "b.pt"]
    log = tmp_path / "log.jsonl"
    ok, bad = train_runs(trainers, outs, iterations=2, log_path=log, checkpoint_every=None, quiet=True)
    assert (ok.run, ok.seed, ok.failed, ok.result.iterations, ok.total_iterations) == (0, 3, False, 2, 2)
    assert ok.note.startswith("run 0 (seed 3): 2 iterations this session, 2 in total")
    assert ok.note.endswith(f"checkpoint {outs[0]}")
    assert bad.failed and bad.result is None and "diverged" in bad.error
    assert bad.note == f"run 1: {bad.error}; the last good weights are in {outs[1]}"
    assert {json.loads(line)["run"] for line in log.read_text().splitlines()} == {0}


# -- the command ------------------------------------------------------------------------------------

CLI_TINY = ["--problem", "lq", "--arch", "gru=4,head=4x1", "--horizon", "3", "--batch", "16", "-q"]


def train(*args):
    return CliRunner().invoke(main, ["-q", "train", *CLI_TINY[:-1], *args])


@pytest.fixture(scope="module")
def lq_dataset(tmp_path_factory):
    from harness.dataset import build_dataset

    out = tmp_path_factory.mktemp("data") / "lq"
    build_dataset(out, "lq", horizons=range(1, 4), samples=8, seed=3, workers=1, progress=False)
    return out


def test_cli_trains_logs_e_n_and_reports_it_per_s(tmp_path, lq_dataset):
    out = tmp_path / "p.pt"
    res = train(
        "--iterations", "6", "--eval-every", "3", "--eval-dataset", str(lq_dataset), "--out", str(out)
    )
    assert res.exit_code == 0, res.output
    assert "it/s" in res.output and "e_3=" in res.output
    records = [json.loads(line) for line in out.with_suffix(".jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [3, 6]
    assert all(set(r["e_N"]) == {"1", "2", "3"} and r["loss"] > 0 for r in records)
    policy = load_policy(f"rmpc:{out}")
    assert policy.max_cycles == 3 and policy.problem.name == "lq"


def test_cli_resume_continues_and_refuses_other_settings(tmp_path):
    out = tmp_path / "p.pt"
    assert train("--iterations", "2", "--out", str(out)).exit_code == 0
    res = CliRunner().invoke(main, ["-q", "train", "--resume", str(out), "--iterations", "4"])
    assert res.exit_code == 0, res.output
    assert "4 in total" in res.output
    clash = CliRunner().invoke(main, ["train", "--resume", str(out), "--arch", "paper"])
    assert clash.exit_code == 2 and "--arch" in clash.output
    clash = CliRunner().invoke(main, ["train", "--resume", str(out), "--lr-schedule", "cosine"])
    assert clash.exit_code == 2 and "--lr-schedule" in clash.output


def test_cli_cosine_schedule_decays_over_the_given_iterations(tmp_path):
    from harness.policies.checkpoint import load_checkpoint

    out = tmp_path / "p.pt"
    res = train(
        "--iterations", "4", "--lr", "1e-2", "--lr-schedule", "cosine", "--warmup", "2", "--out", str(out)
    )
    assert res.exit_code == 0, res.output
    stored = TrainSettings.from_dict(
        {k: v for k, v in load_checkpoint(out).config["training"].items() if k not in ("iteration", "wall_s")}
    )
    assert (stored.lr_schedule, stored.warmup, stored.decay_iterations) == ("cosine", 2, 4)
    res = CliRunner().invoke(main, ["-q", "train", "--resume", str(out), "--iterations", "6"])
    assert res.exit_code == 0 and "6 in total" in res.output  # more iterations: the plan stays at 4
    assert Trainer.resume(out).settings.decay_iterations == 4


@pytest.mark.parametrize("workers", ["1", "2"])
def test_cli_runs_use_consecutive_seeds_in_one_or_several_processes(tmp_path, workers):
    out = tmp_path / "p.pt"
    res = train("--iterations", "2", "--runs", "2", "--seed", "5", "--out", str(out), "--workers", workers)
    assert res.exit_code == 0, res.output
    records = [json.loads(line) for line in out.with_suffix(".jsonl").read_text().splitlines()]
    assert sorted((r["run"], r["seed"]) for r in records) == [(0, 5), (1, 6)]
    assert "run 0 (seed 5)" in res.output and "run 1 (seed 6)" in res.output
    runs = [load_policy(f"rmpc:{tmp_path / f'p-run{r}.pt'}") for r in (0, 1)]
    assert not torch.equal(runs[0].net.gru.weight_hh_l0, runs[1].net.gru.weight_hh_l0)


def test_cli_time_limit_stops_and_keeps_the_checkpoint(tmp_path):
    out = tmp_path / "p.pt"
    res = train("--iterations", "100000", "--time-limit", "0.5s", "--out", str(out))
    assert res.exit_code == 0 and "stopped: time-limit" in res.output
    assert load_policy(f"rmpc:{out}").max_cycles == 3


@pytest.mark.parametrize(
    "args, match",
    [
        (["--time-limit", "soon"], "--time-limit"),
        (["--policy", "mlp", "--objective", "balanced"], "balanced"),
        (["--arch", "gru=x"], "architecture"),
        (["--resume", "missing.pt"], "does not exist"),
        (["--eval-dataset", "no/such/dataset"], "no/such/dataset"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, args, match):
    res = train("--iterations", "1", "--out", str(tmp_path / "p.pt"), *args)
    assert res.exit_code == 2, res.output
    assert match in res.output and len(res.output.strip().splitlines()) == 1


def test_cli_refuses_an_eval_dataset_of_another_problem(tmp_path, lq_dataset):
    res = CliRunner().invoke(
        main, ["train", "--problem", "lq:mass=1650", "--eval-dataset", str(lq_dataset), "--iterations", "1"]
    )
    assert res.exit_code == 2 and "mass" in res.output


@pytest.mark.parametrize("kind, horizons", [("rmpc", (3,)), ("mlp", (2, 3))])
def test_imitation_fits_the_dataset_controls(lq_dataset, kind, horizons):
    trainer = Trainer(settings(kind=kind, horizons=horizons, objective="imitation", dataset=str(lq_dataset)))
    fit = Evaluator.from_dataset(lq_dataset, trainer.problem)
    before = fit(trainer.policy())
    trainer.run(60, quiet=True)
    after = fit(trainer.policy())
    for n in horizons:
        assert after[n] < 0.5 * before[n], (n, before, after)


def test_imitation_needs_a_dataset_with_the_horizons(tmp_path, lq_dataset):
    res = train("--iterations", "1", "--objective", "imitation", "--out", str(tmp_path / "p.pt"))
    assert res.exit_code == 2 and "needs a dataset" in res.output
    res = train(
        *["--iterations", "1", "--objective", "imitation", "--imitation-dataset", str(lq_dataset)],
        *["--policy", "mlp", "--horizon", "2,5", "--out", str(tmp_path / "p.pt")],
    )
    assert res.exit_code == 2 and "fewer than N = 5" in res.output
