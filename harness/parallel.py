"""One way to run work in parallel: a local process pool or a ``dask.distributed`` cluster.

Both are ``concurrent.futures.Executor``s, so dataset builds, data checks and closed-loop
runs submit the same tasks either way. Tasks are plain module-level functions of plain
values; workers keep built solvers in :func:`cached_solver` so each NLP is built once per
process, not once per task.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from typing import Any

from harness.errors import HarnessError
from harness.problems import Problem, get_problem
from harness.solvers import Solver, Starts, get_solver


class SchedulerError(HarnessError, ConnectionError):
    """A Dask scheduler address that cannot be used (bad scheme, nobody listening)."""


class InlineExecutor(Executor):
    """Runs each task at submit time in this process (``workers=1``: no start-up, easy debugging)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as err:  # handed to the caller through the future, as a pool would
            future.set_exception(err)
        return future


def connect(address: str, timeout: str | None = None) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address``; :class:`SchedulerError` (one line)
    when it cannot be used. A Client makes itself dask's default scheduler before it connects, and a
    failed one never undoes that: the process's dask config is restored here, so a later dask call
    in the same process (a library user's, another test's) is not sent to a Client that never was."""
    import dask
    from distributed import Client
    from distributed.comm import parse_address
    from distributed.comm.registry import get_backend

    before = dask.config.get("scheduler", None)
    try:
        # an unknown scheme is refused before a Client starts its event-loop thread: right after a
        # failed Client that thread may still be stopping, and a new one then trips an internal assert
        get_backend(parse_address(address)[0])
        return Client(address, **({"timeout": timeout} if timeout else {}))
    except (OSError, ValueError, TypeError) as err:
        dask.config.set(scheduler=before)
        why = str(err).partition("\n")[0] or type(err).__name__
        raise SchedulerError(f"cannot use the Dask scheduler {address!r}: {why}") from None


@contextmanager
def executor(workers: int | None = None, scheduler: str | None = None) -> Iterator[Executor]:
    """An executor for ``workers`` local processes (default: all cores) or a Dask ``scheduler``.

    ``scheduler`` is an address such as ``tcp://host:8786`` (or a ``LocalCluster``'s); the
    cluster's own workers are used and ``workers`` is ignored. ``workers=1`` runs in-process.
    Local pools start their workers with "spawn", so a script that uses them needs the usual
    ``if __name__ == "__main__":`` guard.
    """
    if scheduler:
        client = connect(scheduler)
        with client:
            yield client.get_executor()
        return
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1:
        yield InlineExecutor()
        return
    # "spawn": CasADi and torch hold threads and handles that a fork would copy half-way.
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=exit_with_parent,
        initargs=(os.getpid(),),
    )
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def exit_with_parent(parent: int, every_s: float = 0.5) -> None:
    """Pool initializer: end this worker when its parent is gone (a killed build leaves no orphans)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


_SOLVERS: dict[str, Solver] = {}
_PROBLEMS: dict[str, Problem] = {}


def cached_problem(problem_spec: str | dict[str, Any] | Problem) -> Problem:
    """:func:`~harness.problems.get_problem` once per spec and process: it scans the installed
    entry points on every call (10-40 ms, as long as a few solves). A Problem is returned as is."""
    if isinstance(problem_spec, Problem):
        return problem_spec
    key = json.dumps(problem_spec, sort_keys=True)
    if key not in _PROBLEMS:
        _PROBLEMS[key] = get_problem(problem_spec)
    return _PROBLEMS[key]


def cached_solver(
    problem_spec: dict[str, Any],
    solver: str,
    options: dict[str, Any] | None = None,
    starts: dict[str, Any] | None = None,
) -> Solver:
    """The solver for ``(problem, solver, options)`` built once per process (NLPs are costly).

    ``starts`` is a :class:`harness.solvers.Starts` as a dict (JSON: tasks carry it); None: the
    problem's default starts."""
    key = json.dumps([problem_spec, solver, options or {}, starts], sort_keys=True)
    if key not in _SOLVERS:
        pb = cached_problem(problem_spec)
        chosen = "default" if starts is None else Starts(**starts)
        _SOLVERS[key] = get_solver(solver, pb, options, chosen)
    return _SOLVERS[key]


def run_tasks(ex: Executor, fn: Callable[[Any], Any], tasks: dict[Any, Any]) -> Iterator[tuple[Any, Any]]:
    """``(key, fn(task))`` for every task, in order of completion.

    In-process executors run one task per step, so the caller can save each result before
    the next one starts (a kill then loses at most one task). Pools and clusters get every
    task at once and queue them themselves.
    """
    if isinstance(ex, InlineExecutor):
        for key, task in tasks.items():
            yield key, fn(task)
        return
    futures = {ex.submit(fn, task): key for key, task in tasks.items()}
    for future in as_completed(futures):
        yield futures[future], future.result()
