"""The offline search behind the shipped recipes: ``harness tune`` for every problem and family.

``python -m tools.recipe_campaign --work DIR [--problems P,..] [--families F,..] [--budget 20m]``
builds each problem's two datasets (a held-out one that scores the trials, never the suite's,
and the training one the warm start imitates, which the recipe's ``[imitation]`` table
rebuilds), then runs one study per (problem, family) with the same budget, and writes the best
recipe to ``policies/recipes/PROBLEM-FAMILY.toml``. Everything is resumable: a dataset build
continues, and a study continues its journal (in DIR) until its budget is spent; a finished one
runs no trial and writes its recipe again.
Studies run ``--jobs`` at a time, one torch thread each. Keep DIR until the campaign ends: a study
is named by its datasets' content hashes, and a rebuilt dataset (its rows record solve times) has
new ones, so its studies would start again. Wall time per study on 2 cores, 2 at once: 21-28 min
on the vehicle, 22-54 min on the chain (its first study solves exact MPC's loops first).
"""

from __future__ import annotations

import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import click
from harness.policies.recipes import FAMILIES, RECIPES


@dataclass(frozen=True)
class Data:
    """``harness build-dataset`` options of one dataset."""

    samples: int
    seed: int
    horizons: str

    def args(self) -> list[str]:
        return ["--samples", str(self.samples), "--seed", str(self.seed), "--horizons", self.horizons]


@dataclass(frozen=True)
class Campaign:
    """One problem's search: its datasets and the iterations of a trial."""

    eval: Data
    train: Data
    iterations: int = 3000


#: per problem. Labels cost per sample (ipopt, best of starts, 2 cores busy): N = 1..20 on
#: cart-pole 2 s, chain 9 s, CSTR 25 s; so the costliest are labelled at N = 5, 10, 15, 20 and
#: the warm start's tails (the principle of optimality) label the horizons between.
CAMPAIGNS = {
    "vehicle": Campaign(Data(100, 21, "1-15"), Data(400, 11, "1-15")),
    "double_integrator": Campaign(Data(100, 12, "1-15"), Data(400, 11, "1-15")),
    # cart-pole's labels at N = 5, 10, 15, 20 alone (1600 samples, with tails) gave the prior trial
    # 5.8% max e_N against 2.0% from as many samples at every N: its box needs every horizon
    "cartpole": Campaign(Data(100, 12, "1-20"), Data(1600, 16, "1-20"), iterations=5600),
    "cstr": Campaign(Data(40, 12, "5,10,15,20"), Data(200, 11, "5,10,15,20")),
    "chain": Campaign(Data(60, 12, "5,10,15,20"), Data(400, 11, "5,10,15,20")),
    "quadrotor": Campaign(Data(60, 12, "5,8,11,14,17,20"), Data(600, 13, "5,10,15,20")),
}


def harness(*args: str, log: Path) -> int:
    """Run one ``harness`` command with its output in ``log``; its exit code."""
    with log.open("a") as out:
        out.write(f"$ harness {' '.join(args)}\n")
        out.flush()
        cmd = [sys.executable, "-m", "harness", "--quiet", *args]
        return subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT).returncode


def build(problem: str, name: str, data: Data, work: Path, workers: int) -> Path:
    """The dataset, built or continued (exit 1, a local optimum left out, is a built dataset)."""
    out = work / "data" / f"{problem}-{name}"
    args = ["build-dataset", "--problem", problem, "--out", str(out), "--workers", str(workers), *data.args()]
    code = harness(*args, log=work / f"{problem}-{name}.log")
    if code not in (0, 1):
        log = work / f"{problem}-{name}.log"
        raise click.ClickException(f"building {out} failed (exit {code}); see {log}")
    return out


def study(problem: str, family: str, campaign: Campaign, work: Path, budget: str) -> str:
    """One study, written to the shipped recipe; a line on how it went."""
    out = RECIPES / f"{problem}-{family}.toml"
    start = time.monotonic()
    args = [
        "tune", "--problem", problem, "--family", family, "--budget", budget,
        "--iterations", str(campaign.iterations), "--threads", "1",
        "--eval-dataset", str(work / "data" / f"{problem}-eval"),
        "--imitation-dataset", str(work / "data" / f"{problem}-train"),
        "--study", str(work / "studies" / f"{problem}-{family}"), "--out", str(out),
    ]  # fmt: skip
    code = harness(*args, log=work / f"tune-{problem}-{family}.log")
    took = (time.monotonic() - start) / 60
    wrote = f", wrote {out.name}" if code == 0 else ""
    return f"{problem} {family}: exit {code} after {took:.0f} min{wrote}"


@click.command()
@click.option("--work", type=click.Path(path_type=Path), required=True, help="Datasets, studies and logs.")
@click.option("--problems", default=",".join(CAMPAIGNS), show_default=True, help="Comma-separated.")
@click.option("--families", default=",".join(FAMILIES), show_default=True, help="Comma-separated.")
@click.option("--budget", default="20m", show_default=True, help="Trial time of every study (the same).")
@click.option("--jobs", type=click.IntRange(1, 16), default=2, show_default=True, help="Studies at once.")
def main(work: Path, problems: str, families: str, budget: str, jobs: int) -> None:
    chosen, kinds = problems.split(","), families.split(",")
    if bad := [p for p in chosen if p not in CAMPAIGNS] + [f for f in kinds if f not in FAMILIES]:
        raise click.BadParameter(f"unknown: {', '.join(bad)}")
    work.mkdir(parents=True, exist_ok=True)
    for problem in chosen:
        for name in ("eval", "train"):
            build(problem, name, getattr(CAMPAIGNS[problem], name), work, jobs)
            click.echo(f"{problem}-{name}: built")
    todo = [(p, f) for f in kinds for p in chosen]  # family by family: the first one on every problem first
    with ThreadPoolExecutor(jobs) as pool:
        for line in pool.map(lambda pf: study(*pf, CAMPAIGNS[pf[0]], work, budget), todo):
            click.echo(line)


if __name__ == "__main__":
    main()
