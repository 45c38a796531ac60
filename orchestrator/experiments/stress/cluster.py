"""Running the sweep on a Dask distributed cluster (``stress --scheduler ADDRESS``): the runs as tasks, as many
at a time as the cluster has worker threads, each stopping its run when the sweep is interrupted.

A task runs its run in a child process of the worker (:func:`run_on_worker`): the launcher needs a main thread
for its signal handlers, which a Dask task thread is not, and a worker started by a nanny is daemonic, so it may
not have multiprocessing children (a ``subprocess`` child is fine). The child makes the run exactly as a local
pool worker does (:func:`pool.execute_task`: own router, port and key prefix) and hands back its
:class:`pool.RunResult`, so ``stress.csv`` is built from the results, not by reading the run folders. Dask cannot
interrupt a running task: a Ctrl-C sets the sweep's Dask :class:`distributed.Event`, which every task polls; a
task that sees it sends its child SIGINT, which stops the run as Ctrl-C stops ``up``.

``distributed`` (the ``cluster`` extra) is imported only here, and this module only with ``--scheduler``.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import pickle
import signal
import subprocess
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from common.config import ConfigError
from orchestrator.experiments.stress import pool
from orchestrator.experiments.stress.pool import RunResult, RunTask

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 10.0  # how long the sweep waits for the scheduler to answer and show a worker (s)
STOP_POLL_S = 1.0  # how often a task looks at the sweep's stop event, and resends SIGINT once it is set (s)
EXTRA = "pip install 'edmpc-sil[cluster]'"


@contextlib.contextmanager
def connect(address: str) -> Iterator[Client]:
    """A client of the scheduler at ``address`` that has at least one worker, closed on exit.

    Raises:
        ConfigError: naming ``--scheduler`` when ``distributed`` is missing, or no scheduler with a worker
            answers at ``address`` within :data:`CONNECT_TIMEOUT_S`.
    """
    timeout_s = CONNECT_TIMEOUT_S
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("--scheduler", f"needs the distributed package: {EXTRA}") from None
    try:
        client = Client(address, timeout=timeout_s)  # the default client: distributed.wait finds it
    except ValueError as exc:
        raise ConfigError("--scheduler", f"{address!r} is not a scheduler address ({exc})") from None
    except (OSError, TimeoutError) as exc:  # refused, unresolvable or silent: nothing ran
        raise ConfigError("--scheduler", f"no Dask scheduler answers at {address} within {timeout_s:g} s "
                                         f"({type(exc).__name__}: {exc})") from None
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError:
            raise ConfigError("--scheduler", f"the Dask scheduler at {address} has no worker after "
                                             f"{timeout_s:g} s (start them with dask worker {address} "
                                             "--nthreads 1)") from None
        yield client
    finally:
        client.close()


def capacity(client: Client, jobs: int | None) -> int:
    """Runs at a time: the cluster's worker threads now (at least 1), at most ``jobs`` when given."""
    threads = max(1, sum(client.nthreads().values()))
    return threads if jobs is None else min(jobs, threads)


def run_on_worker(task: RunTask, stop_event: str) -> RunResult | None:
    """The Dask task: make the run in a child process, stopped when the sweep's event ``stop_event`` is set.

    Returns None for a task that starts once the sweep is stopping (it makes no run).
    """
    from distributed import Event

    stop = Event(stop_event)
    if stop.is_set():
        return None
    with subprocess.Popen([sys.executable, "-m", "orchestrator.experiments.stress.cluster", str(os.getpid())],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE) as child:
        assert child.stdin is not None and child.stdout is not None
        child.stdin.write(pickle.dumps(task))
        child.stdin.close()
        stopping = False
        while child.poll() is None:
            stopping = stopping or stop.wait(timeout=STOP_POLL_S)
            if stopping:
                # again each poll: the child ignores SIGINT until its run has put up its handlers
                child.send_signal(signal.SIGINT)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    child.wait(STOP_POLL_S)
        out = child.stdout.read()
    if child.returncode != 0 or not out:
        return RunResult(task.index, "failed", f"run process exited with code {child.returncode}", {}, 0.0)
    result: RunResult = pickle.loads(out)
    return result


def run_tasks(client: Client, tasks: Sequence[RunTask], jobs: int | None,
              on_result: Callable[[RunResult], None]) -> list[RunResult]:
    """Run the tasks on the cluster, :func:`capacity` at a time, calling ``on_result`` as each run ends.

    Like :func:`pool.run_tasks`, no more runs are submitted than can run, so nothing waits in the scheduler's
    queue when the sweep stops; the capacity is looked at again as each run ends (workers come and go).

    Raises:
        KeyboardInterrupt: on SIGINT or SIGTERM, once the runs under way are stopped (and, past
            :data:`pool.STOP_GRACE_S`, the tasks left cancelled); the results so far are in the exception's
            ``results`` attribute.
    """
    from distributed import Event, as_completed
    from distributed import wait as wait_futures

    results: list[RunResult] = []
    name = f"edmpc-stress-stop-{uuid.uuid4().hex}"  # one event per sweep: several sweeps may share a cluster
    stop = Event(name, client=client)
    queue = iter(tasks)
    pending: dict[Any, int] = {}

    def submit(tasks_: Sequence[RunTask]) -> list[Any]:
        futures = [client.submit(run_on_worker, t, name, pure=False) for t in tasks_]  # equal tasks: two runs
        pending.update(zip(futures, (t.index for t in tasks_), strict=True))
        return futures

    with pool.interruptible():
        try:
            running = as_completed(submit(list(itertools.islice(queue, capacity(client, jobs)))))
            for future in running:
                if (result := pool.result_of(future, pending.pop(future))) is not None:
                    results.append(result)
                    on_result(result)
                free = max(0, capacity(client, jobs) - len(pending))
                running.update(submit(list(itertools.islice(queue, free))))
        except KeyboardInterrupt as exc:
            stop.set()
            done, not_done = wait_futures(list(pending), timeout=pool.STOP_GRACE_S)
            if not_done:
                log.warning("%d runs did not stop within %.0f s: their tasks are cancelled (the event stays set: "
                            "they still stop their runs)", len(not_done), pool.STOP_GRACE_S)
                client.cancel(list(not_done))
            for future in done:  # the runs under way end as interrupted runs
                if (result := pool.result_of(future, pending[future])) is not None:
                    results.append(result)
            if not not_done:  # a task still going must still see the event
                stop.clear()  # the scheduler forgets it
            exc.results = results  # type: ignore[attr-defined]
            raise
    stop.clear()
    return results


def main(parent_pid: int) -> int:
    """The run process of a task: a pickled :class:`RunTask` on stdin, its pickled :class:`RunResult` on stdout.

    It stops its run on SIGINT, or when the worker ``parent_pid`` is gone, as a local pool worker does.
    """
    task: RunTask = pickle.loads(sys.stdin.buffer.read())
    result_out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # whatever the run prints goes to the worker's log
    pool.worker_init(parent_pid)
    result = pool.execute_task(task)
    with result_out:
        result_out.write(pickle.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
