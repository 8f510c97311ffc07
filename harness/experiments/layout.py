"""Where every stage of a run writes, and what each stage is called: one object per experiment kind.

Planning, reporting and publishing all ask the layout, so a folder or a stage name is decided in one
place: a report can never look for a file in a place the plan did not put it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path


def slug(spec: str) -> str:
    """A problem spec as a folder and stage name: ``chain:masses=5`` -> ``chain-masses=5``."""
    return re.sub(r"[^A-Za-z0-9_.=-]+", "-", spec).strip("-")


def run_path(base: Path, runs: int, r: int) -> Path:
    """Checkpoint of run ``r`` as ``harness train --runs`` names it."""
    return base if runs == 1 else base.with_name(f"{base.stem}-run{r}{base.suffix}")


@dataclass(frozen=True)
class Layout:
    """The files every run has: its record, its figures."""

    out: Path

    @property
    def record(self) -> Path:
        return self.out / "run.json"

    @property
    def figures(self) -> Path:
        return self.out / "figures"


@dataclass(frozen=True)
class ReproduceLayout(Layout):
    """``harness reproduce``: one dataset, a training run per objective, one verify, one bench."""

    DATASET_STAGE = "dataset"
    VERIFY_STAGE = "verify"
    BENCH_STAGE = "bench"

    @property
    def dataset(self) -> Path:
        return self.out / "dataset"

    @staticmethod
    def train_stage(objective: str) -> str:
        return f"train-{objective}"

    def checkpoint(self, objective: str) -> Path:
        return self.out / "train" / f"rmpc-{objective}.pt"

    def training_log(self, objective: str) -> Path:
        return self.checkpoint(objective).with_suffix(".jsonl")

    @property
    def verify(self) -> Path:
        return self.out / "verify"

    @property
    def verify_report(self) -> Path:
        return self.verify / "report.json"

    @property
    def bench(self) -> Path:
        return self.out / "bench"

    #: the bench stage's ``--name``: its JSON is ``bench/benchmarks/reproduce.json``
    BENCH_NAME = "reproduce"

    @property
    def bench_json(self) -> Path:
        return self.bench / "benchmarks" / f"{self.BENCH_NAME}.json"

    @property
    def report(self) -> Path:
        return self.out / "report.md"

    @property
    def claims(self) -> Path:
        return self.out / "claims.json"


@dataclass(frozen=True)
class SuiteLayout(Layout):
    """``harness suite``: per problem a dataset, per policy a training run and a verify, one timing;
    then the chain-scaling networks and their timing."""

    def problem_dir(self, spec: str) -> Path:
        return self.out / slug(spec)

    # -- stage names
    @staticmethod
    def dataset_stage(spec: str) -> str:
        return f"dataset-{slug(spec)}"

    @staticmethod
    def imitation_stage(spec: str) -> str:
        return f"dataset-train-{slug(spec)}"

    @staticmethod
    def train_stage(spec: str, policy: str) -> str:
        return f"train-{slug(spec)}-{policy}"

    @staticmethod
    def verify_stage(spec: str, policy: str) -> str:
        return f"verify-{slug(spec)}-{policy}"

    @staticmethod
    def timing_stage(spec: str) -> str:
        return f"timing-{slug(spec)}"

    @staticmethod
    def scaling_stage(spec: str, policy: str) -> str:
        return f"scaling-{slug(spec)}-{policy}"

    SCALING_TIMING = "timing-chain-scaling"

    # -- files
    def dataset(self, spec: str) -> Path:
        return self.problem_dir(spec) / "dataset"

    def imitation_dataset(self, spec: str) -> Path:
        """The training dataset of the recipes' warm starts (not the held-out ``dataset``)."""
        return self.problem_dir(spec) / "train-dataset"

    def checkpoint(self, spec: str, policy: str) -> Path:
        return self.problem_dir(spec) / "train" / f"{policy}.pt"

    def training_log(self, spec: str, policy: str) -> Path:
        return self.checkpoint(spec, policy).with_suffix(".jsonl")

    def verify(self, spec: str, policy: str) -> Path:
        return self.problem_dir(spec) / "verify" / policy

    def verify_report(self, spec: str, policy: str) -> Path:
        return self.verify(spec, policy) / "report.json"

    def timing(self, spec: str) -> Path:
        return self.problem_dir(spec) / "timing"

    def latency(self, spec: str) -> Path:
        return self.timing(spec) / "benchmarks" / "latency.json"

    @property
    def scaling(self) -> Path:
        return self.out / "chain-scaling"

    def scaling_checkpoint(self, spec: str, policy: str) -> Path:
        return self.scaling / slug(spec) / f"{policy}.pt"

    @property
    def scaling_latency(self) -> Path:
        return self.scaling / "benchmarks" / "latency.json"

    @property
    def leaderboard(self) -> Path:
        return self.out / "leaderboard.md"

    @property
    def leaderboard_json(self) -> Path:
        return self.out / "leaderboard.json"

    # -- what publish ships
    @staticmethod
    def published(dest: Path, spec: str) -> Path:
        """Where ``harness suite publish`` puts a problem's checkpoint (``rmpc:pretrained/NAME``)."""
        return dest / f"{slug(spec)}-rmpc.pt"

    @staticmethod
    def manifest(dest: Path) -> Path:
        return dest / "suite-policies.json"
