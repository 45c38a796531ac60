"""Running the sweep: the distinct runs as tasks, ``--jobs`` at a time in a pool of worker processes, each
stopping its run when the sweep is interrupted or dies."""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from network.runtime import EXIT_INTERRUPTED
from orchestrator.experiments.stress.grid import DEFAULT_JOBS, GridPoint, StressConfig, scenario_of
from orchestrator.experiments.stress.tables import STATUSES, row_metrics
from orchestrator.processes.run import RunRequest, execute, execute_in_memory, in_memory_capable
from orchestrator.scenarios import Scenario

log = logging.getLogger(__name__)

COST = {"dmpc": 0, "edmpc": 1, "decoupled": 2}  # longest first: the pool ends with the short runs
PARENT_POLL_S = 1.0  # how often a worker looks whether the sweep is still there (s)
STOP_GRACE_S = 60.0  # how long a worker whose sweep died waits for its run to stop before it exits (s)
_IDLE = threading.Event()  # in a worker: set while no run is in progress
_IDLE.set()


@dataclass(frozen=True)
class RunTask:
    """One distinct run of the sweep, handed to a worker process.

    Attributes:
        index: the run's number (0-based, submission order).
        scenario: the run's scenario.
        run_dir: its folder.
        run_id: its run id (key prefix ``edmpc/<run_id>``).
        plots: write its figures and report.
        in_memory: make it on the in-memory harness in the worker itself, not through the processes (a
            lockstep run of the sim plant: the same nodes, the same metrics).
    """

    index: int
    scenario: Scenario
    run_dir: Path
    run_id: str
    plots: bool
    in_memory: bool = False


@dataclass(frozen=True)
class RunResult:
    """What a worker sends back: the run's status and the figures of its CSV row.

    Attributes:
        index: the task's index.
        status: ``completed``, ``diverged``, ``failed`` (or ``interrupted``).
        failure: what failed, if anything.
        fields: the metrics columns of the row (:func:`row_metrics`).
        elapsed_s: wall time of the whole run, start-up included (s).
    """

    index: int
    status: str
    failure: str
    fields: dict[str, Any]
    elapsed_s: float


Runner = Callable[[Sequence[RunTask], int, Callable[[RunResult], None]], list[RunResult]]  # makes a sweep's runs


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the system has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def default_jobs(tasks: Sequence[RunTask]) -> int:
    """Runs at a time when ``--jobs`` is not given: one a usable core when every run goes on the in-memory
    harness (a run takes one core and about 140 MB), else :data:`DEFAULT_JOBS` (a run through the processes
    holds about two cores, and a realtime one must keep to the wall clock)."""
    if tasks and all(t.in_memory for t in tasks):
        return usable_cores()
    return DEFAULT_JOBS


def worker_init(parent_pid: int) -> None:
    """Set a worker up: Ctrl-C is left to the run it makes, and it stops its run if the sweep dies.

    ``run_processes`` turns SIGINT/SIGTERM into an interrupted run that stops its processes; the sweep sends
    its workers SIGINT when it is interrupted itself.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    """Once the sweep process is gone (the worker is re-parented), stop the run in progress and exit."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)  # a bounded poll of a condition no event reports
    if not _IDLE.is_set():
        os.kill(os.getpid(), signal.SIGTERM)  # run_processes stops the run's processes
        _IDLE.wait(STOP_GRACE_S)
    os._exit(EXIT_INTERRUPTED)


def execute_task(task: RunTask) -> RunResult:
    """Make one run, through the processes or on the in-memory harness (in a worker process's main thread: the
    launcher and the signal handlers need it)."""
    t0 = time.monotonic()
    _IDLE.clear()
    request = RunRequest(scenario=task.scenario, out=task.run_dir, run_id=task.run_id, quiet=True,
                         plots=task.plots)
    try:
        if task.in_memory:
            with interruptible(even_ignored=True):
                outcome = execute_in_memory(request)
        else:
            outcome = execute(request)
    except Exception as exc:  # a run that raises is a failed run, not a failed sweep
        log.exception("run %s raised", task.run_dir)
        return RunResult(task.index, "failed", f"{type(exc).__name__}: {exc}", {}, time.monotonic() - t0)
    finally:
        _IDLE.set()
    status, failure = outcome.status, outcome.failure
    if status == "completed" and not outcome.metrics:
        status, failure = "failed", "nothing recorded"
    elif status not in STATUSES:
        status, failure = "failed", failure or f"run {status}"
    return RunResult(task.index, status, failure, row_metrics(outcome.metrics), time.monotonic() - t0)


def _folder(index: int, point: GridPoint, sweep_index: int | None) -> str:
    law = re.sub(r"[^A-Za-z0-9]+", "_", point.profile).strip("_")
    sweep = f"-v{sweep_index}" if sweep_index is not None else ""
    tau, loss = point.max_delay_steps, f"{point.loss:g}"
    return f"{index:03d}-{point.controller}-{law}-t{tau}-l{loss}{sweep}-s{point.seed}"


def plan_tasks(cfg: StressConfig, points: Sequence[GridPoint], out: Path) -> tuple[list[RunTask], list[int]]:
    """The distinct runs (longest controllers first) and, per grid point, the index of its run."""
    combos = list(itertools.product(*[[(k, v) for v in vals] for k, vals in cfg.sweeps]))
    order = sorted(range(len(points)), key=lambda i: COST.get(points[i].controller, 9))
    tasks: list[RunTask] = []
    by_key: dict[tuple[Any, ...], int] = {}
    for i in order:
        point = points[i]
        if point.run_key in by_key:
            continue
        index = len(tasks)
        name = _folder(index, point, combos.index(point.sweep) if cfg.sweeps else None)
        run_id = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{out.name}-{name}")
        scenario = scenario_of(cfg, point)
        in_memory = not cfg.processes and in_memory_capable(scenario)
        tasks.append(RunTask(index, scenario, out / "runs" / name, run_id, cfg.run_plots, in_memory))
        by_key[point.run_key] = index
    return tasks, [by_key[p.run_key] for p in points]


def result_of(future: Future[RunResult] | Any, index: int) -> RunResult:
    """A finished future's (or Dask future's) result; a worker that died (or a pool that broke) makes a failed
    run."""
    try:
        return future.result()
    except Exception as exc:
        return RunResult(index, "failed", f"worker: {type(exc).__name__}: {exc}", {}, 0.0)


def _stop_workers() -> None:
    """Stop the workers' runs with SIGINT (a terminal's Ctrl-C reaches them, a SIGTERM to the sweep not)."""
    for child in multiprocessing.active_children():
        if child.pid is not None:
            try:
                os.kill(child.pid, signal.SIGINT)
            except ProcessLookupError:
                pass


def run_tasks(tasks: Sequence[RunTask], jobs: int, on_result: Callable[[RunResult], None]) -> list[RunResult]:
    """Run the tasks ``jobs`` at a time in worker processes, calling ``on_result`` as each run ends.

    Raises:
        KeyboardInterrupt: on SIGINT or SIGTERM, once the pending runs are cancelled and the running ones
            stopped; the results so far are in the exception's ``results`` attribute.
    """
    results: list[RunResult] = []
    context = multiprocessing.get_context("spawn")  # no fork of a process that may hold Zenoh threads
    with interruptible(), ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=worker_init,
                                               initargs=(os.getpid(),)) as pool:
        queue = iter(tasks)
        pending: dict[Future[RunResult], int] = {}
        try:
            # no more than ``jobs`` submitted at a time: nothing waits in the pool's queue when we stop
            for task in itertools.islice(queue, jobs):
                pending[pool.submit(execute_task, task)] = task.index
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    result = result_of(future, pending.pop(future))
                    results.append(result)
                    on_result(result)
                    if (task := next(queue, None)) is not None:
                        pending[pool.submit(execute_task, task)] = task.index
        except KeyboardInterrupt as exc:
            _stop_workers()
            for future, index in pending.items():  # the running ones end as interrupted runs
                results.append(result_of(future, index))
            exc.results = results  # type: ignore[attr-defined]
            raise
    return results


@contextlib.contextmanager
def interruptible(even_ignored: bool = False) -> Iterator[None]:
    """SIGTERM (and SIGINT, unless the shell started the sweep with it ignored) raise KeyboardInterrupt.

    ``even_ignored``: an ignored signal too, as a worker ignores SIGINT: an in-memory run has no processes of its
    own to take the signal (``run_processes`` sets up the same for a run through them).
    """

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, handler in previous.items():
        if even_ignored or handler is not signal.SIG_IGN:
            signal.signal(sig, interrupt)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

