"""What a result was made on: the CPU, its load and the package versions, read in one place.

Reports, benchmarks, run records and the native kernel's build key all describe the machine the
same way, so a timing, a dataset and a checkpoint can be compared by the facts they record.
"""

from __future__ import annotations

import functools
import os
import platform
from collections.abc import Iterable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

#: the packages a result depends on, recorded in dataset manifests, checkpoints, run.json, reports
#: and benchmark runs
VERSIONED = ("rmpc-harness", "numpy", "scipy", "casadi", "torch", "pyarrow", "onnxruntime", "matplotlib")


@functools.cache
def cpu_name() -> str:
    """The CPU's marketing name (``platform.processor()`` is often empty on Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cores() -> int | None:
    return os.cpu_count()


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages: a timing is comparable only with its conditions."""
    return list(os.getloadavg())


def package_versions(names: Iterable[str]) -> dict[str, str]:
    """``{name: version}``; a package that is not installed says so instead of failing."""
    out = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def versions() -> dict[str, str]:
    """Python and :data:`VERSIONED`: what a result (dataset, checkpoint, run) was made with."""
    return dict(_versions())


@functools.cache
def _versions() -> tuple[tuple[str, str], ...]:
    """Looked up once per process (the loaded packages do not change; each build paid 20-70 ms)."""
    return tuple({"python": platform.python_version(), **package_versions(VERSIONED)}.items())
