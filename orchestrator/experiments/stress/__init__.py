"""Stress sweeps: a grid of runs over delay laws, loss and any scenario field.

The grid is the cartesian product of ``--profiles`` (delay laws, each instantiated with the largest delay τ̄
of every ``--max-delay`` value: ``uniform`` → ``uniform:min=1,max=τ̄``), ``--max-delay``, ``--loss`` (a
``loss:p`` part composed with the delay law; 0 adds none), every ``--sweep KEY=V1;V2;...`` (TOML literals
applied like ``--set``), ``--controllers`` and ``--seeds N`` (seeds 0 … N−1). τ̄ = 1 is the ideal network
``none`` whatever the law. A lockstep run of the sim plant goes on the in-memory harness in a worker process
(``execute_in_memory``: the processes' nodes on an in-memory bus, the same metrics, one core a run); with
``--processes``, and for any other clock or plant, each run goes through the processes with its own router, port
and key prefix (``execute``). ``--jobs`` runs at a time in a pool of worker processes, or with ``--scheduler`` on
the workers of a Dask distributed cluster (``orchestrator.experiments.stress.cluster``); grid points that resolve
to the same run (``none`` reached from two laws) share it.

Writes into ``--out``: one folder per run, ``stress.csv`` (one row per grid point), ``stress.md`` (pivot
tables τ̄ × loss per controller, profile and sweep value) and ``stress.png`` (formation-error band and
communication load against τ̄ and loss). Diverged runs are results, marked in the tables; the exit code is 3
when a run failed (a process died or the run did not complete), 0 otherwise, 2 on a bad option.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from network.runtime import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from orchestrator.experiments.stress import pool
from orchestrator.experiments.stress.grid import (
    DEFAULT_CONTROLLERS,
    DEFAULT_JOBS,
    DEFAULT_LOSSES,
    DEFAULT_MAX_DELAYS,
    DEFAULT_PROFILES,
    DEFAULT_SEEDS,
    DEFAULT_TOLERANCE_M,
    StressConfig,
    config_from_args,
    expand,
    point_label,
)
from orchestrator.experiments.stress.plots import write_plot
from orchestrator.experiments.stress.tables import Row, write_csv, write_markdown
from orchestrator.results import stamped_folder
from orchestrator.results.progress import Display, SweepStatus, eta_s, format_sweep
from orchestrator.scenarios import CONTROLLER_HELP, scenario_help


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``stress`` options (their defaults are the full sweep of docs/stress.md)."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--scenario", default="paper", metavar="NAME|gen:SHAPE:N|FILE.toml", help=scenario_help())
    parser.add_argument("--profiles", default=DEFAULT_PROFILES, metavar="LAW[:k=v][+PART],...",
                        help="delay laws instantiated with each τ̄, e.g. uniform,spikes:p=0.1,reorder "
                             f"(default: {DEFAULT_PROFILES}; ';' also separates items)")
    parser.add_argument("--max-delay", default=DEFAULT_MAX_DELAYS, metavar="LIST",
                        help=f"τ̄ values in steps; 1 is the ideal network none "
                             f"(default: {DEFAULT_MAX_DELAYS})")
    parser.add_argument("--loss", default=DEFAULT_LOSSES, metavar="LIST",
                        help=f"loss probabilities composed as +loss:p=P; 0 adds none "
                             f"(default: {DEFAULT_LOSSES})")
    parser.add_argument("--sweep", action="append", default=[], metavar="dotted.key=V1;V2;...",
                        help="also sweep a scenario field over TOML literals separated by ';' (repeatable)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="dotted.key=VALUE",
                        help="override a scenario field in every run (repeatable)")
    parser.add_argument("--controllers", default=DEFAULT_CONTROLLERS,
                        help=f"comma-separated; each {CONTROLLER_HELP} (default: {DEFAULT_CONTROLLERS})")
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, metavar="N",
                        help=f"seeds 0 … N−1 (default: {DEFAULT_SEEDS})")
    parser.add_argument("--jobs", type=int, metavar="J",
                        help=f"runs at a time (default: one a core, {pool.usable_cores()} here, when every run goes "
                             f"in memory, else {DEFAULT_JOBS}; with --scheduler, at most J, default every worker "
                             "thread of the cluster)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on the workers of this Dask distributed scheduler, e.g. tcp://HOST:8786 "
                             "(needs the cluster extra; --out on a filesystem the workers share)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="simulated seconds per run (default: the scenario's, 60 for paper)")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="sweep folder (default: runs/<UTC time>-stress-<scenario>)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE_M, metavar="M",
                        help="max |distance error| above which stress.md says the formation broke "
                             f"(default: {DEFAULT_TOLERANCE_M} m)")
    parser.add_argument("--processes", action="store_true",
                        help="make every run through the processes (router, network, plant, an agent each) as up "
                             "does; by default a lockstep sim run goes on the in-memory harness: the same nodes "
                             "and metrics, about half the CPU")
    parser.add_argument("--run-plots", action="store_true", help="write every run's figures and report.md")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def default_out(scenario: str) -> Path:
    """``runs/<UTC time>-stress-<scenario>``."""
    return stamped_folder(f"stress-{Path(scenario).stem}")


class Progress:
    """The sweep's progress: a line per finished run (status, worst error, wall time) and the runs done, running
    and left with the time left, as a bar under those lines on a terminal, at the end of each line elsewhere."""

    def __init__(self, total: int, jobs: int, quiet: bool, display: Display | None = None) -> None:
        """Start the clock for ``total`` runs, ``jobs`` at a time."""
        self.total, self.jobs, self.quiet = total, jobs, quiet
        self.display = display or Display()
        self.durations: list[float] = []  # of the finished runs (s)
        self.t0 = time.monotonic()

    def status(self) -> SweepStatus:
        """Runs done, running and left, and the estimate of the time left."""
        done = len(self.durations)
        running = min(self.jobs, self.total - done)  # run_tasks keeps ``jobs`` runs going while any is left
        waiting = self.total - done - running
        return SweepStatus(done, running, self.total, time.monotonic() - self.t0,
                           eta_s(self.durations, running, waiting, self.jobs))

    def start(self, points: int) -> None:
        """The line announcing the sweep of ``points`` grid points (and, on a terminal, the bar)."""
        if self.quiet:
            return
        self.display.line(f"stress: {self.total} runs ({points} grid points), {self.jobs} at a time")
        if self.display.interactive:
            self._bar()

    def update(self, label: str, result: pool.RunResult) -> None:
        """Count a finished run and print its line."""
        self.durations.append(result.elapsed_s)
        if self.quiet:
            return
        err = result.fields.get("distance_error_abs_max_m")
        err_text = f"max |e| {err:.3f} m" if err is not None else "no metrics"
        why = f" ({result.failure})" if result.failure else ""
        count = f"[{len(self.durations):{len(str(self.total))}d}/{self.total}]"
        line = f"{count} {label}: {result.status}{why}, {err_text}, {result.elapsed_s:.0f} s"
        if self.display.interactive:
            self.display.line(line)
            self._bar()
        else:
            self.display.line(f"{line}; {format_sweep(self.status())}")

    def close(self) -> None:
        """End the bar's line."""
        self.display.close()

    def _bar(self) -> None:
        s = self.status()
        self.display.status(f"{s.done}/{s.total} runs done, {format_sweep(s)}", s.fraction, final=True)


def sweep(cfg: StressConfig) -> tuple[list[Row], int]:
    """Run the grid of ``cfg``, write stress.csv, stress.md and stress.png; return the rows and exit code.

    ``stress.csv`` is rewritten as each run ends, so an interrupted or killed sweep leaves what it made.
    """
    if cfg.scheduler is None:
        return _sweep(cfg, lambda tasks: cfg.jobs or pool.default_jobs(tasks),
                      lambda tasks, jobs, on_result: pool.run_tasks(tasks, jobs, on_result))
    from orchestrator.experiments.stress import cluster

    with cluster.connect(cfg.scheduler) as client:  # before anything is written
        out = (cfg.out or default_out(cfg.scenario)).resolve()  # a worker's folder is not ours
        capacity = cluster.capacity(client, cfg.jobs)
        return _sweep(dataclasses.replace(cfg, out=out), lambda _tasks: capacity,
                      lambda tasks, _jobs, on_result: cluster.run_tasks(client, tasks, cfg.jobs, on_result))


def _sweep(cfg: StressConfig, jobs_for: Callable[[Sequence[pool.RunTask]], int],
           run_tasks: pool.Runner) -> tuple[list[Row], int]:
    """:func:`sweep` with the runs at a time given by ``jobs_for`` (of the planned runs: for the progress and
    stress.md, and the pool), the runs made by ``run_tasks``."""
    points = expand(cfg)
    out = cfg.out or default_out(cfg.scenario)
    out.mkdir(parents=True, exist_ok=True)
    tasks, run_of = pool.plan_tasks(cfg, points, out)
    cfg = dataclasses.replace(cfg, jobs=jobs_for(tasks))
    labels = [""] * len(tasks)
    for point, index in zip(points, run_of, strict=True):
        labels[index] = labels[index] or point_label(point)
    progress = Progress(len(tasks), cfg.jobs, cfg.quiet)
    progress.start(len(points))
    by_index: dict[int, pool.RunResult] = {}

    def rows() -> list[Row]:
        return [Row(p, by_index[i].status, tasks[i].run_dir, by_index[i].failure, by_index[i].fields)
                for p, i in zip(points, run_of, strict=True) if i in by_index]

    def on_result(result: pool.RunResult) -> None:
        by_index[result.index] = result
        progress.update(labels[result.index], result)
        write_csv(out / "stress.csv", rows(), cfg.sweep_keys)

    interrupted = False
    try:
        results = run_tasks(tasks, cfg.jobs, on_result)
    except KeyboardInterrupt as exc:
        results, interrupted = getattr(exc, "results", []), True
    finally:
        progress.close()
    by_index.update({r.index: r for r in results})
    final = rows()
    divergence = tasks[0].scenario.divergence_m if tasks else None
    paths = [write_csv(out / "stress.csv", final, cfg.sweep_keys),
             write_markdown(out / "stress.md", cfg, final, time.monotonic() - progress.t0)]
    if final:
        paths.append(write_plot(out / "stress.png", final, divergence, cfg.tolerance_m))
    if not cfg.quiet:
        print("\n".join(str(p) for p in paths), flush=True)
    if interrupted:
        finished = sum(r.status != "interrupted" for r in results)
        print(f"interrupted: {finished} of {len(tasks)} runs finished", file=sys.stderr)
        return final, EXIT_INTERRUPTED
    failed = sorted({(str(r.run_dir), r.failure) for r in final if r.status in ("failed", "interrupted")})
    for run_dir, failure in failed:
        print(f"failed: {run_dir}: {failure}", file=sys.stderr)
    return final, EXIT_FAILED if failed else EXIT_OK


def run(ns: argparse.Namespace) -> int:
    """``stress``: parse and check the options, run the sweep; 0, 3 if a run failed (2: bad option)."""
    return sweep(config_from_args(ns))[1]
