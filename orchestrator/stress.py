"""Stress sweeps: a grid of real multi-process runs over delay laws, loss and any scenario field.

The grid is the cartesian product of ``--profiles`` (delay laws, each instantiated with the largest delay τ̄
of every ``--max-delay`` value: ``uniform`` → ``uniform:min=1,max=τ̄``), ``--max-delay``, ``--loss`` (a
``loss:p`` part composed with the delay law; 0 adds none), every ``--sweep KEY=V1;V2;...`` (TOML literals
applied like ``--set``), ``--controllers`` and ``--seeds N`` (seeds 0 … N−1). τ̄ = 1 is the ideal network
``none`` whatever the law. Each run goes through the processes with its own router, port and key prefix
(``execute``), ``--jobs`` at a time in a pool of worker processes; grid points that resolve to the same run
(``none`` reached from two laws) share it.

Writes into ``--out``: one folder per run, ``stress.csv`` (one row per grid point), ``stress.md`` (pivot
tables τ̄ × loss per controller, profile and sweep value) and ``stress.png`` (formation-error band and
communication load against τ̄ and loss). Diverged runs are results, marked in the tables; the exit code is 3
when a run failed (a process died or the run did not complete), 0 otherwise, 2 on a bad option.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import datetime as dt
import itertools
import logging
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from network import profiles as laws
from network.config import ConfigError, check
from network.runtime import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from orchestrator.scenario import CONTROLLERS, Scenario, load_scenario, parse_override, resolve

log = logging.getLogger(__name__)

DEFAULT_PROFILES = "uniform"
DEFAULT_MAX_DELAYS = "1,2,4,6,8,12"
DEFAULT_LOSSES = "0,0.1,0.3"
DEFAULT_CONTROLLERS = "edmpc,dmpc"
DEFAULT_SEEDS = 3
DEFAULT_TOLERANCE_M = 0.5
SPIKE_P = 0.2  # the spike probability of ``spikes`` when the item does not give one
RESERVED = {"network.profile": "--profiles/--max-delay/--loss", "controller": "--controllers",
            "seed": "--seeds"}  # keys that dedicated options own
COST = {"dmpc": 0, "edmpc": 1, "decoupled": 2}  # longest first: the pool ends with the short runs
STATUSES = ("completed", "diverged", "failed", "interrupted")  # interrupted: only when the sweep is
PARENT_POLL_S = 1.0  # how often a worker looks whether the sweep is still there (s)
STOP_GRACE_S = 60.0  # how long a worker whose sweep died waits for its run to stop before it exits (s)
_IDLE = threading.Event()  # in a worker: set while no run is in progress
_IDLE.set()


# ---------------------------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class ProfileTemplate:
    """A ``--profiles`` item: a delay law whose τ̄ parameters are filled in at each grid point.

    Attributes:
        text: the item as given, e.g. ``uniform``, ``spikes:p=0.1``, ``uniform+burst:p_gb=0.05,p_bg=0.3``.
        law: the delay law's registered name.
        params: the law's parameters fixed by the item (they win over τ̄).
        extra: further profile parts (loss or jitter laws), composed as given.
    """

    text: str
    law: str
    params: tuple[tuple[str, str], ...] = ()
    extra: tuple[str, ...] = ()

    def instantiate(self, tau_max: int) -> str:
        """The delay-law text at τ̄ = ``tau_max`` (``none`` at τ̄ = 1), with the extra parts.

        ``tau`` and ``max`` take τ̄, ``min`` and ``base`` 1, the spike probability :data:`SPIKE_P`, unless the
        item fixes them.
        """
        if tau_max <= 1 or self.law == "none":
            head = "none"
        else:
            cls = laws.LAWS[self.law]
            defaults = {"tau": tau_max, "max": tau_max, "min": 1, "base": 1, "p": SPIKE_P}
            given = dict(self.params)
            values = {f.name: given.get(f.name, defaults.get(f.name)) for f in dataclasses.fields(cls)}
            args = ",".join(f"{k}={v}" for k, v in values.items() if v is not None)
            head = f"{self.law}:{args}" if args else self.law
        return "+".join((head, *self.extra))


@dataclass(frozen=True)
class GridPoint:
    """One cell of the grid.

    Attributes:
        profile: the ``--profiles`` item it came from.
        max_delay_steps: τ̄, the largest delay the profile can draw (steps).
        loss: the ``loss:p`` probability composed with the delay law (0: none).
        sweep: ``(dotted key, TOML literal)`` per ``--sweep``, in option order.
        controller: ``edmpc``, ``dmpc`` or ``decoupled``.
        seed: the run's seed.
        delay_profile: the profile of every link (``--delay-profile`` syntax).
    """

    profile: str
    max_delay_steps: int
    loss: float
    sweep: tuple[tuple[str, str], ...]
    controller: str
    seed: int
    delay_profile: str

    @property
    def run_key(self) -> tuple[Any, ...]:
        """What makes the run: points with the same key share one run."""
        return (self.delay_profile, self.sweep, self.controller, self.seed)


@dataclass(frozen=True)
class StressConfig:
    """The ``stress`` command, parsed and checked.

    Attributes:
        scenario: scenario name or TOML path.
        profiles: the delay-law templates.
        max_delays: τ̄ values (steps ≥ 1), increasing.
        losses: loss probabilities in [0, 1], increasing.
        sweeps: ``(dotted key, (TOML literal, ...))`` per ``--sweep``.
        controllers: controllers to run.
        seeds: number of seeds (0 … seeds − 1).
        jobs: runs at a time.
        out: the sweep folder (None: ``runs/<UTC time>-stress-<scenario>``).
        duration_s: simulated seconds per run (None: the scenario's).
        overrides: ``--set`` assignments applied to every run.
        tolerance_m: keeping-phase max |distance error| above which the tables say the formation broke (m).
        run_plots: write every run's figures and report.
        quiet: no progress lines.
    """

    scenario: str = "paper"
    profiles: tuple[ProfileTemplate, ...] = (ProfileTemplate("uniform", "uniform"),)
    max_delays: tuple[int, ...] = (1, 2, 4, 6, 8, 12)
    losses: tuple[float, ...] = (0.0, 0.1, 0.3)
    sweeps: tuple[tuple[str, tuple[str, ...]], ...] = ()
    controllers: tuple[str, ...] = ("edmpc", "dmpc")
    seeds: int = DEFAULT_SEEDS
    jobs: int = 2
    out: Path | None = None
    duration_s: float | None = None
    overrides: tuple[str, ...] = ()
    tolerance_m: float = DEFAULT_TOLERANCE_M
    run_plots: bool = False
    quiet: bool = False

    def __post_init__(self) -> None:
        """Check the values that the option parser cannot."""
        check(bool(self.profiles), "--profiles", "needs at least one delay law")
        check(bool(self.max_delays) and all(t >= 1 for t in self.max_delays), "--max-delay",
              f"needs integers ≥ 1 (steps), got {self.max_delays}")
        check(bool(self.losses) and all(0.0 <= p <= 1.0 for p in self.losses), "--loss",
              f"needs probabilities in [0, 1], got {self.losses}")
        check(bool(self.controllers), "--controllers", "needs at least one controller")
        check(self.seeds >= 1, "--seeds", f"must be ≥ 1, got {self.seeds}")
        check(self.jobs >= 1, "--jobs", f"must be ≥ 1, got {self.jobs}")
        check(self.duration_s is None or self.duration_s > 0, "--duration",
              f"must be > 0 s, got {self.duration_s}")
        check(self.tolerance_m > 0, "--tolerance", f"must be > 0 m, got {self.tolerance_m}")

    @property
    def sweep_keys(self) -> tuple[str, ...]:
        """The swept dotted keys, in option order."""
        return tuple(key for key, _ in self.sweeps)


def _items(text: str) -> list[str]:
    """Split a ``--profiles`` list on ``;``, or on commas that do not separate a law's ``k=v`` parameters."""
    if ";" in text:
        return [t.strip() for t in text.split(";") if t.strip()]
    out: list[str] = []
    for token in (t.strip() for t in text.split(",")):
        if out and "=" in token and ":" not in token.split("=", 1)[0] and "+" not in token:
            out[-1] += "," + token
        elif token:
            out.append(token)
    return out


def parse_template(text: str) -> ProfileTemplate:
    """One ``--profiles`` item: ``LAW[:k=v,...][+PART...]``, LAW a registered delay law.

    Raises:
        ConfigError: naming ``--profiles``.
    """
    head, *extra = (p.strip() for p in text.split("+"))
    name, _, args = (s.strip() for s in head.partition(":"))
    cls = laws.LAWS.get(name)
    delay_laws = ", ".join(n for n, c in laws.LAWS.items() if issubclass(c, laws.DelayLaw))
    check(cls is not None and issubclass(cls, laws.DelayLaw), "--profiles",
          f"{text!r}: {name!r} is not a delay law (one of {delay_laws}); loss goes in --loss or after '+'")
    fields = {f.name for f in dataclasses.fields(cls)}
    params = []
    for item in filter(None, (a.strip() for a in args.split(","))):
        key, eq, value = (s.strip() for s in item.partition("="))
        check(bool(eq) and key in fields and bool(value), "--profiles",
              f"{text!r}: {item!r} is not KEY=VALUE with KEY one of {', '.join(sorted(fields)) or '(none)'}")
        params.append((key, value))
    template = ProfileTemplate(text, name, tuple(params), tuple(extra))
    for tau in (1, 2):  # a law's text must parse at every τ̄; 1 and 2 catch a bad extra part or parameter
        laws.parse_profile(template.instantiate(tau), "--profiles")
    return template


def _int_list(text: str, option: str) -> tuple[int, ...]:
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(option, f"expected comma-separated integers, got {text!r}") from None
    check(bool(values), option, f"expected at least one value, got {text!r}")
    return tuple(sorted(set(values)))


def _float_list(text: str, option: str) -> tuple[float, ...]:
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(option, f"expected comma-separated numbers, got {text!r}") from None
    finite = bool(values) and all(math.isfinite(v) for v in values)
    check(finite, option, f"expected finite numbers, got {text!r}")
    return tuple(sorted(set(values)))


def parse_sweep(text: str) -> tuple[str, tuple[str, ...]]:
    """``dotted.key=V1;V2;...`` into the key and its values (each a TOML literal, checked like ``--set``).

    Raises:
        ConfigError: naming ``--sweep``.
    """
    key, eq, raw = (s.strip() for s in text.partition("="))
    values = tuple(v.strip() for v in raw.split(";") if v.strip())
    check(bool(eq) and bool(key) and bool(values), "--sweep", f"{text!r} is not dotted.key=V1;V2;...")
    check(key not in RESERVED, "--sweep", f"{key!r} is set by {RESERVED.get(key)}")
    for value in values:
        try:
            parse_override(f"{key}={value}")
        except ConfigError as exc:
            raise ConfigError("--sweep", f"{text!r}: {str(exc).split(': ', 1)[-1]}") from None
    check(len(set(values)) == len(values), "--sweep", f"{text!r}: a value appears twice")
    return key, values


def config_from_args(ns: argparse.Namespace) -> StressConfig:
    """The :class:`StressConfig` of parsed options; checks the scenario against every grid point.

    Raises:
        ConfigError: naming the option.
    """
    controllers = tuple(c.strip() for c in ns.controllers.split(",") if c.strip())
    for c in controllers:
        check(c in CONTROLLERS, "--controllers", f"{c!r} is not one of {', '.join(CONTROLLERS)}")
    for assignment in ns.overrides:
        key = parse_override(assignment)[0]
        dotted = ".".join(key)
        check(dotted not in RESERVED, "--set", f"{dotted!r} is set by {RESERVED.get(dotted)}")
    sweeps = tuple(parse_sweep(s) for s in ns.sweep)
    keys = [k for k, _ in sweeps]
    check(len(set(keys)) == len(keys), "--sweep", f"a key is swept twice in {keys}")
    cfg = StressConfig(
        scenario=ns.scenario,
        profiles=tuple(parse_template(t) for t in _items(ns.profiles)),
        max_delays=_int_list(ns.max_delay, "--max-delay"),
        losses=_float_list(ns.loss, "--loss"),
        sweeps=sweeps,
        controllers=tuple(dict.fromkeys(controllers)),
        seeds=ns.seeds,
        jobs=ns.jobs,
        out=ns.out,
        duration_s=ns.duration,
        overrides=tuple(ns.overrides),
        tolerance_m=ns.tolerance,
        run_plots=ns.run_plots,
        quiet=ns.quiet,
    )
    check_scenarios(cfg, expand(cfg))
    return cfg


def _loss_text(p: float) -> str:
    return f"loss:p={p!r}"


def expand(cfg: StressConfig) -> list[GridPoint]:
    """Every grid point, in the order profile, τ̄, loss, sweep values, controller, seed (duplicates merged).

    A law without a τ̄ parameter (``none``) and τ̄ = 1 give one point per loss, whatever ``--max-delay``.
    """
    points: dict[tuple[Any, ...], GridPoint] = {}
    values = [[(key, v) for v in vals] for key, vals in cfg.sweeps]
    for template in cfg.profiles:
        for tau, p in itertools.product(cfg.max_delays, cfg.losses):
            law = template.instantiate(tau)
            text = law if p == 0 else f"{law}+{_loss_text(p)}"
            spec = laws.parse_profile(text, "--profiles")
            for sweep in itertools.product(*values):
                for controller, seed in itertools.product(cfg.controllers, range(cfg.seeds)):
                    point = GridPoint(template.text, spec.bounds()[1], p, tuple(sweep), controller, seed,
                                      text)
                    points.setdefault((template.text, *point.run_key), point)
    return list(points.values())


def scenario_of(cfg: StressConfig, point: GridPoint) -> Scenario:
    """The scenario of a grid point: ``--set``, then its sweep values, over its profile and controller."""
    overrides = cfg.overrides + tuple(f"{key}={value}" for key, value in point.sweep)
    return load_scenario(cfg.scenario, overrides, point.delay_profile, controller=point.controller,
                         seed=point.seed, duration_s=cfg.duration_s)


def check_scenarios(cfg: StressConfig, points: Sequence[GridPoint]) -> None:
    """Load and resolve the scenario of every distinct run, so a bad value fails before any run starts.

    Raises:
        ConfigError: naming the option the offending value came from (``--set``, ``--sweep``, ...).
    """
    def attempt(option: str, make: Callable[[], Scenario], what: str) -> None:
        try:
            resolve(make())
        except ConfigError as exc:
            raise ConfigError(option, f"{what}: {exc}") from None

    base = cfg.overrides
    attempt("--scenario" if not base else "--set", lambda: load_scenario(cfg.scenario, base), cfg.scenario)
    for controller in cfg.controllers:
        attempt("--controllers", lambda c=controller: load_scenario(cfg.scenario, base, controller=c),
                controller)
    for key, vals in cfg.sweeps:
        for v in vals:
            attempt("--sweep", lambda a=f"{key}={v}": load_scenario(cfg.scenario, (*base, a)), f"{key}={v}")
    seen: set[tuple[Any, ...]] = set()
    for point in points:
        if point.run_key not in seen:
            seen.add(point.run_key)
            option = "--sweep" if point.sweep else "--profiles"
            attempt(option, lambda p=point: scenario_of(cfg, p), _label(point))


# ----------------------------------------------------------------------------------------------- the runs
@dataclass(frozen=True)
class RunTask:
    """One distinct run of the sweep, handed to a worker process.

    Attributes:
        index: the run's number (0-based, submission order).
        scenario: the run's scenario.
        run_dir: its folder.
        run_id: its run id (key prefix ``edmpc/<run_id>``).
        plots: write its figures and report.
    """

    index: int
    scenario: Scenario
    run_dir: Path
    run_id: str
    plots: bool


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


METRIC_COLUMNS = (
    "distance_error_min_m", "distance_error_max_m", "distance_error_abs_max_m", "distance_error_rms_m",
    "shape_error_max_m", "solves", "broadcasts", "bytes_sent", "stale_solves", "discarded", "sent", "dropped",
    "aoi_mean_steps", "aoi_max_steps", "silent_links", "min_separation_m", "near_misses", "wall_s",
)


def row_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    """The CSV's metrics columns from ``metrics.json``: keeping-phase errors, load, staleness, AoI, safety.

    ``aoi_mean_steps`` is the largest per-link mean age of information, ``aoi_max_steps`` the largest
    per-link maximum; ``distance_error_abs_max_m`` = max(|min|, |max|). Empty metrics give an empty mapping.
    """
    if not metrics:
        return {}
    f, t, n = metrics["formation"], metrics["totals"], metrics["network"]
    lo, hi = f["distance_error_min_m"], f["distance_error_max_m"]
    aoi = list(n["age_of_information_steps"].values())
    means = [a["mean"] for a in aoi if a["mean"] is not None]
    maxes = [a["max"] for a in aoi if a["max"] is not None]
    return {
        "distance_error_min_m": lo,
        "distance_error_max_m": hi,
        "distance_error_abs_max_m": None if lo is None or hi is None else max(abs(lo), abs(hi)),
        "distance_error_rms_m": f["distance_error_rms_m"],
        "shape_error_max_m": f["shape_error_max_m"],
        "solves": t["solves"],
        "broadcasts": t["broadcasts"],
        "bytes_sent": t["bytes_sent"],
        "stale_solves": t["stale_solves"],
        "discarded": n["discarded"],
        "sent": n["sent"],
        "dropped": n["dropped"],
        "aoi_mean_steps": max(means, default=None),
        "aoi_max_steps": max(maxes, default=None),
        "silent_links": len(n["silent_links"]),
        "min_separation_m": metrics["min_separation_m"],
        "near_misses": metrics["near_misses"],
        "wall_s": metrics["timing"]["wall_s"],
    }


def _worker_init(parent_pid: int) -> None:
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
    """Make one run through the processes (in a worker process: the launcher needs its main thread)."""
    from orchestrator.run import RunRequest, execute

    t0 = time.monotonic()
    _IDLE.clear()
    try:
        outcome = execute(RunRequest(scenario=task.scenario, out=task.run_dir, run_id=task.run_id, quiet=True,
                                     plots=task.plots))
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


def _label(point: GridPoint) -> str:
    sweep = "".join(f" {k}={v}" for k, v in point.sweep)
    return (f"{point.controller} {point.profile} tau={point.max_delay_steps} loss={point.loss:g}{sweep} "
            f"seed={point.seed}")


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
        tasks.append(RunTask(index, scenario_of(cfg, point), out / "runs" / name, run_id, cfg.run_plots))
        by_key[point.run_key] = index
    return tasks, [by_key[p.run_key] for p in points]


class Progress:
    """One plain line per finished run: count, run, status, worst error, wall time and the time left."""

    def __init__(self, total: int, quiet: bool) -> None:
        """Start the clock for ``total`` runs."""
        self.total, self.quiet = total, quiet
        self.done = 0
        self.t0 = time.monotonic()

    def start(self, cfg: StressConfig, runs: int, points: int) -> None:
        """The line announcing the sweep."""
        if not self.quiet:
            print(f"stress: {runs} runs ({points} grid points), {cfg.jobs} at a time", flush=True)

    def update(self, label: str, result: RunResult) -> None:
        """Count a finished run and print its line."""
        self.done += 1
        if self.quiet:
            return
        elapsed = time.monotonic() - self.t0
        left = elapsed / self.done * (self.total - self.done)
        err = result.fields.get("distance_error_abs_max_m")
        err_text = f"max |e| {err:.3f} m" if err is not None else "no metrics"
        why = f" ({result.failure})" if result.failure else ""
        count = f"[{self.done:{len(str(self.total))}d}/{self.total}]"
        print(f"{count} {label}: {result.status}{why}, {err_text}, {result.elapsed_s:.0f} s; "
              f"{elapsed / 60:.1f} min elapsed, ~{left / 60:.1f} min left", flush=True)


def _result(future: Future[RunResult], index: int) -> RunResult:
    """A finished future's result; a worker that died (or a pool that broke) makes a failed run."""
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
    with _interruptible(), ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_worker_init,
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
                    result = _result(future, pending.pop(future))
                    results.append(result)
                    on_result(result)
                    if (task := next(queue, None)) is not None:
                        pending[pool.submit(execute_task, task)] = task.index
        except KeyboardInterrupt as exc:
            _stop_workers()
            for future, index in pending.items():  # the running ones end as interrupted runs
                results.append(_result(future, index))
            exc.results = results  # type: ignore[attr-defined]
            raise
    return results


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """SIGTERM (and SIGINT, unless the shell started the sweep with it ignored) raise KeyboardInterrupt."""

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, handler in previous.items():
        if handler is not signal.SIG_IGN:
            signal.signal(sig, interrupt)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# ------------------------------------------------------------------------------------------------ outputs
@dataclass(frozen=True)
class Row:
    """A row of ``stress.csv``: a grid point, its run's status and metrics.

    Attributes:
        point: the grid point.
        status: ``completed``, ``diverged``, ``failed`` (or ``interrupted`` with the sweep).
        run_dir: the run folder.
        failure: what failed, if anything.
        fields: the metrics columns (:func:`row_metrics`; empty for a run without metrics).
    """

    point: GridPoint
    status: str
    run_dir: Path
    failure: str
    fields: dict[str, Any]

    @property
    def error(self) -> float | None:
        """Keeping-phase max |distance error| (m), None without metrics."""
        return self.fields.get("distance_error_abs_max_m")


def csv_columns(sweep_keys: Iterable[str]) -> list[str]:
    """The columns of ``stress.csv``."""
    return ["profile", "delay_profile", "max_delay_steps", "loss", *sweep_keys, "controller", "seed",
            "status", *METRIC_COLUMNS, "run_dir", "failure"]


def write_csv(path: Path, rows: Sequence[Row], sweep_keys: Sequence[str]) -> Path:
    """Write ``stress.csv`` (one row per grid point; empty cells where a run has no metrics)."""
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(csv_columns(sweep_keys))
        for r in rows:
            p, sweep = r.point, dict(r.point.sweep)
            metrics = ["" if r.fields.get(c) is None else r.fields[c] for c in METRIC_COLUMNS]
            writer.writerow([p.profile, p.delay_profile, p.max_delay_steps, p.loss,
                             *(sweep[k] for k in sweep_keys), p.controller, p.seed, r.status, *metrics,
                             r.run_dir, r.failure])
    return path


def _groups(rows: Sequence[Row]) -> dict[tuple[str, tuple[tuple[str, str], ...]], list[Row]]:
    out: dict[tuple[str, tuple[tuple[str, str], ...]], list[Row]] = {}
    for r in rows:
        out.setdefault((r.point.profile, r.point.sweep), []).append(r)
    return out


def _cells(rows: Sequence[Row]) -> dict[tuple[str, int, float], list[Row]]:
    out: dict[tuple[str, int, float], list[Row]] = {}
    for r in rows:
        out.setdefault((r.point.controller, r.point.max_delay_steps, r.point.loss), []).append(r)
    return out


def _mean(rows: Sequence[Row], key: str) -> float | None:
    values = [r.fields[key] for r in rows if r.fields.get(key) is not None]
    return float(np.mean(values)) if values else None


def _error_cell(rows: Sequence[Row]) -> str:
    failed = sum(r.status in ("failed", "interrupted") for r in rows)
    errors = [r.error for r in rows if r.error is not None]
    if not errors:
        return "failed" if failed else "–"
    text = f"{max(errors):.3f}"
    if any(r.status == "diverged" for r in rows):
        text = f"**{text}** ✗"
    return text + (f" ({failed} failed)" if failed else "")


def _num(value: float | None, digits: int = 0) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _pivot(title: str, cells: dict[tuple[str, int, float], list[Row]], controller: str, taus: list[int],
           losses: list[float], cell: Callable[[Sequence[Row]], str]) -> list[str]:
    lines = [f"{title}", "", "| τ̄ (steps) | " + " | ".join(f"loss {p:g}" for p in losses) + " |",
             "| --- |" + " --- |" * len(losses)]
    for tau in taus:
        row = (cell(cells.get((controller, tau, p), [])) for p in losses)
        lines.append(f"| {tau} | " + " | ".join(row) + " |")
    return [*lines, ""]


def breaks_at(rows: Sequence[Row], tolerance_m: float) -> dict[tuple[str, float], int | None]:
    """Per (controller, loss): the smallest τ̄ at which a seed failed, diverged or exceeded ``tolerance_m``."""
    out: dict[tuple[str, float], int | None] = {}
    cells = _cells(rows)
    for controller, tau, p in sorted(cells):
        out.setdefault((controller, p), None)
        broke = any(r.status in ("failed", "diverged") or (r.error is not None and r.error > tolerance_m)
                    for r in cells[(controller, tau, p)])
        if broke and out[(controller, p)] is None:
            out[(controller, p)] = tau
    return out


def _breaks(rows: Sequence[Row], tolerance_m: float) -> list[str]:
    lines = []
    taus = sorted({r.point.max_delay_steps for r in rows})
    for (controller, p), tau in breaks_at(rows, tolerance_m).items():
        if tau is None:
            lines.append(f"- {controller}, loss {p:g}: holds (max |e| ≤ {tolerance_m:g} m) "
                         f"up to τ̄ = {taus[-1]}")
        else:
            held = [t for t in taus if t < tau]
            upto = f"holds up to τ̄ = {held[-1]}, " if held else ""
            lines.append(f"- {controller}, loss {p:g}: {upto}breaks at τ̄ = {tau}")
    return [*lines, ""]


def _mean_cell(key: str, digits: int) -> Callable[[Sequence[Row]], str]:
    return lambda rows: _num(_mean(rows, key), digits)


def _load_cell(rows: Sequence[Row]) -> str:
    return f"{_num(_mean(rows, 'solves'))} / {_num(_mean(rows, 'broadcasts'))}"


def _staleness_cell(rows: Sequence[Row]) -> str:
    return " / ".join(_num(_mean(rows, key), 1) for key in ("stale_solves", "discarded", "aoi_max_steps"))


PIVOTS: tuple[tuple[str, Callable[[Sequence[Row]], str]], ...] = (
    ("Keeping-phase max |distance error| (m), worst over seeds", _error_cell),
    ("Keeping-phase rms distance error (m), mean over seeds", _mean_cell("distance_error_rms_m", 3)),
    ("Solves / broadcasts (all agents), mean over seeds", _load_cell),
    ("Stale solves / discarded plans / max age of information (steps), mean over seeds", _staleness_cell),
)


def write_markdown(path: Path, cfg: StressConfig, rows: Sequence[Row], seconds: float) -> Path:
    """Write ``stress.md``: the grid, then per profile and sweep value the pivot tables τ̄ × loss."""
    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    runs = len({r.run_dir for r in rows})
    lines = [
        f"# Stress sweep: scenario {cfg.scenario}", "",
        f"{len(rows)} grid points, {runs} runs ({counts['completed']} completed, "
        f"{counts['diverged']} diverged, {counts['failed']} failed"
        + (f", {counts['interrupted']} interrupted" if counts["interrupted"] else "")
        + f") in {seconds / 60:.1f} min "
        f"with {cfg.jobs} jobs. "
        f"Controllers {', '.join(cfg.controllers)}; seeds 0–{cfg.seeds - 1}; "
        f"duration {'the scenario’s' if cfg.duration_s is None else f'{cfg.duration_s:g} s'}"
        + (f"; --set {' '.join(cfg.overrides)}" if cfg.overrides else "") + ".", "",
        "Cells: keeping-phase max |distance error| (m), worst over seeds; **bold ✗** marks a diverged run "
        "(error past divergence_m). τ̄ = 1 is the ideal network `none`; loss p composes `loss:p=p`.", "",
    ]
    for (profile, sweep), group in _groups(rows).items():
        title = f"## Profile `{profile}`" + "".join(f", {k} = {v}" for k, v in sweep)
        taus = sorted({r.point.max_delay_steps for r in group})
        losses = sorted({r.point.loss for r in group})
        cells = _cells(group)
        lines += [title, "", "Where the formation breaks (first τ̄ with a failed or diverged run or "
                  f"max |e| > {cfg.tolerance_m:g} m):", "", *_breaks(group, cfg.tolerance_m)]
        for controller in dict.fromkeys(r.point.controller for r in group):
            lines += [f"### {controller}", ""]
            for title_, cell in PIVOTS:
                lines += _pivot(title_, cells, controller, taus, losses, cell)
    failed = [r for r in rows if r.status in ("failed", "interrupted")]
    if failed:
        lines += ["## Failed runs", "", *(f"- `{r.run_dir}`: {r.failure}" for r in failed), ""]
    path.write_text("\n".join(lines))
    return path


def _plot_group(ax_err: Axes, ax_load: Axes, rows: Sequence[Row], divergence_m: float | None) -> None:
    cells = _cells(rows)
    controllers = list(dict.fromkeys(r.point.controller for r in rows))
    losses = sorted({r.point.loss for r in rows})
    markers, styles = "osD^v", ("-", "--", ":", "-.")
    for ci, controller in enumerate(controllers):
        for li, p in enumerate(losses):
            taus = sorted(t for c, t, q in cells if c == controller and q == p)
            errors = [[r.error for r in cells[(controller, t, p)] if r.error is not None] for t in taus]
            keep = [i for i, e in enumerate(errors) if e]
            x = np.array([taus[i] for i in keep], dtype=float)
            style = dict(color=f"C{ci}", linestyle=styles[li % 4], marker=markers[li % 5])
            if keep:
                lo = np.array([min(errors[i]) for i in keep])
                hi = np.array([max(errors[i]) for i in keep])
                mid = np.array([float(np.median(errors[i])) for i in keep])
                ax_err.fill_between(x, lo, hi, color=f"C{ci}", alpha=0.15, linewidth=0)
                ax_err.plot(x, mid, label=f"{controller}, loss {p:g}", **style)
            load = [_mean(cells[(controller, t, p)], "broadcasts") for t in taus]
            xs = [t for t, v in zip(taus, load, strict=True) if v is not None]
            ax_load.plot(xs, [v for v in load if v is not None], label=f"{controller}, loss {p:g}", **style)
    if divergence_m is not None:
        ax_err.axhline(divergence_m, color="C3", linewidth=0.8, linestyle=":", label="divergence_m")
    ax_err.set_yscale("log")
    ax_err.set_xlabel("τ̄ (steps)")
    ax_err.set_ylabel("keeping-phase max |distance error| (m)")
    ax_load.set_xlabel("τ̄ (steps)")
    ax_load.set_ylabel("broadcasts per run (all agents)")
    ax_load.set_ylim(bottom=0)
    taus = sorted({r.point.max_delay_steps for r in rows})
    for ax in (ax_err, ax_load):
        ax.set_xticks(taus)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)


def write_plot(path: Path, rows: Sequence[Row], divergence_m: float | None = None) -> Path:
    """Write ``stress.png``: per profile and sweep value, error band and broadcasts against τ̄.

    The band is the min–max over seeds around the median; one colour per controller, one line style per loss.
    """
    groups = _groups(rows)
    fig = Figure(figsize=(11, 4 * len(groups)), layout="constrained")
    axes = fig.subplots(len(groups), 2, squeeze=False)
    for (profile, sweep), (ax_err, ax_load) in zip(groups, axes, strict=True):
        title = f"{profile}" + "".join(f", {k}={v}" for k, v in sweep)
        _plot_group(ax_err, ax_load, groups[(profile, sweep)], divergence_m)
        ax_err.set_title(f"{title}: formation error")
        ax_load.set_title(f"{title}: communication load")
    FigureCanvasAgg(fig).print_png(str(path))
    return path


# -------------------------------------------------------------------------------------------- the command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``stress`` options (their defaults are the full sweep of the README)."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--scenario", default="paper", help="scenario name or TOML path (default: paper)")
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
                        help=f"comma-separated controllers (default: {DEFAULT_CONTROLLERS})")
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, metavar="N",
                        help=f"seeds 0 … N−1 (default: {DEFAULT_SEEDS})")
    parser.add_argument("--jobs", type=int, default=2, metavar="J", help="runs at a time (default: 2)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="simulated seconds per run (default: the scenario's, 60 for paper)")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="sweep folder (default: runs/<UTC time>-stress-<scenario>)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE_M, metavar="M",
                        help="max |distance error| above which stress.md says the formation broke "
                             f"(default: {DEFAULT_TOLERANCE_M} m)")
    parser.add_argument("--run-plots", action="store_true", help="write every run's figures and report.md")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def default_out(scenario: str) -> Path:
    """``runs/<UTC time>-stress-<scenario>``."""
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-stress-{Path(scenario).stem}"


def sweep(cfg: StressConfig) -> tuple[list[Row], int]:
    """Run the grid of ``cfg``, write stress.csv, stress.md and stress.png; return the rows and exit code.

    ``stress.csv`` is rewritten as each run ends, so an interrupted or killed sweep leaves what it made.
    """
    points = expand(cfg)
    out = cfg.out or default_out(cfg.scenario)
    out.mkdir(parents=True, exist_ok=True)
    tasks, run_of = plan_tasks(cfg, points, out)
    labels = [""] * len(tasks)
    for point, index in zip(points, run_of, strict=True):
        labels[index] = labels[index] or _label(point)
    progress = Progress(len(tasks), cfg.quiet)
    progress.start(cfg, len(tasks), len(points))
    by_index: dict[int, RunResult] = {}

    def rows() -> list[Row]:
        return [Row(p, by_index[i].status, tasks[i].run_dir, by_index[i].failure, by_index[i].fields)
                for p, i in zip(points, run_of, strict=True) if i in by_index]

    def on_result(result: RunResult) -> None:
        by_index[result.index] = result
        progress.update(labels[result.index], result)
        write_csv(out / "stress.csv", rows(), cfg.sweep_keys)

    interrupted = False
    try:
        results = run_tasks(tasks, cfg.jobs, on_result)
    except KeyboardInterrupt as exc:
        results, interrupted = getattr(exc, "results", []), True
    by_index.update({r.index: r for r in results})
    final = rows()
    divergence = tasks[0].scenario.divergence_m if tasks else None
    paths = [write_csv(out / "stress.csv", final, cfg.sweep_keys),
             write_markdown(out / "stress.md", cfg, final, time.monotonic() - progress.t0)]
    if final:
        paths.append(write_plot(out / "stress.png", final, divergence))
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
