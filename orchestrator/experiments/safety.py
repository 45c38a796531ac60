"""``safety``: the separation table of issue 20 (docs/safety.md), run on the in-memory harness.

Every ``--scenarios`` × ``--controllers`` run once (seed 0), and with ``--stress`` the stress grid on ``paper``
(the ``stress`` command's: uniform delays, ``--max-delay`` × ``--loss`` × ``--seeds``) for every
``--stress-controllers``. Each run is a run folder under ``--out``/``runs`` (metrics, data, manifest; no figures),
made on the in-memory harness (the same nodes as the processes, the same metrics in lockstep:
docs/processes.md) by the stress command's pool, ``--jobs`` at a time (one a core by default). Separation is
counted from the scenarios' ``separation_from_s`` (0 in the paper's). Writes ``safety.md`` (the tables) and
``safety.json`` (every run's figures and folder) into ``--out``; every figure is read from the run's
``metrics.json``.

Exit codes: 0; 2 a bad option (before any run); 3 a run failed (the others are still in the tables); 130
interrupted (SIGINT/SIGTERM: the runs that finished are written).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import check
from network.runtime import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from orchestrator.experiments.stress import pool
from orchestrator.experiments.stress.grid import (
    StressConfig,
    _float_list,
    _int_list,
    expand,
    scenario_of,
)
from orchestrator.results import stamped_folder
from orchestrator.results.report import markdown_table, table_cell
from orchestrator.scenarios import Scenario, load_scenario

TABLE_CONTROLLERS = "dmpc,edmpc,decoupled,edmpc-measured,edmpc-safe,edmpc-sensed"
FINISHED = ("completed", "diverged")  # a run whose metrics.json holds the whole run


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``safety`` command's options."""
    parser.add_argument("--scenarios", default="paper,paper-gust,crossing", help="comma-separated scenarios")
    parser.add_argument("--controllers", default=TABLE_CONTROLLERS, help="comma-separated controller presets")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="dotted.key=VALUE",
                        help="applied to every run (repeatable)")
    parser.add_argument("--stress", action="store_true", help="also the stress grid on paper")
    parser.add_argument("--stress-controllers", default="edmpc-measured,edmpc-safe",
                        help="the controllers of the stress grid")
    parser.add_argument("--max-delay", default="1,2,4,6,8", help="stress: tau_bar values (steps)")
    parser.add_argument("--loss", default="0,0.1,0.3", help="stress: loss probabilities")
    parser.add_argument("--seeds", type=int, default=3, help="stress: seeds 0 .. N-1")
    parser.add_argument("--jobs", type=int, metavar="J",
                        help=f"runs at a time, one core each (default: one a core, {pool.usable_cores()} here)")
    parser.add_argument("--out", type=Path, help="folder (default: runs/<UTC time>-safety)")


def figures(m: dict[str, Any]) -> dict[str, Any]:
    """The table's figures of one run's metrics."""
    f, t, s = m["formation"], m["totals"], m["safety"]
    solve = [a["median"] for a in m["timing"]["solve_ms"].values() if a["median"] is not None]
    return {
        "min_separation_m": m["min_separation_m"], "near_misses": m["near_misses"],
        "within_2x_s": s["within_2x_s"],
        "distance_error_min_m": f["distance_error_min_m"], "distance_error_max_m": f["distance_error_max_m"],
        "broadcasts": t["broadcasts"], "link_messages": m["network"]["sent"],
        "solve_ms_median": sorted(solve)[len(solve) // 2] if solve else None,
        "slack_solves": s["constraint"]["slack_solves"], "slack_max_m": s["constraint"]["slack_max_m"],
        "conflict_triggers": t["trigger_reasons"].get("conflict", 0), "braking_steps": s["braking_steps"],
        "diverged": m["diverged"],
    }


COLUMNS = ("min_separation_m", "near_misses", "within_2x_s", "distance_error_min_m", "distance_error_max_m",
           "broadcasts", "link_messages", "solve_ms_median", "slack_solves", "conflict_triggers", "braking_steps")


@dataclass(frozen=True)
class SafetyRun:
    """One run of the table or of the stress grid.

    Attributes:
        labels: what its table row names (``scenario``, ``controller``; or ``controller``, ``tau_bar``, ``loss``,
            ``seed``).
        scenario: the run's scenario.
        stress: a run of the stress grid, not of the table.
    """

    labels: dict[str, Any]
    scenario: Scenario
    stress: bool

    @property
    def name(self) -> str:
        """The run folder's name after its number."""
        text = "-".join(str(v) for v in self.labels.values())
        return re.sub(r"[^A-Za-z0-9.]+", "_", f"{'stress-' if self.stress else ''}{text}")


def plan(ns: argparse.Namespace) -> list[SafetyRun]:
    """Every run of the command line, the table's first (a bad value raises ConfigError naming the option)."""
    check(ns.jobs is None or ns.jobs >= 1, "--jobs", f"must be ≥ 1, got {ns.jobs}")
    controllers = [c.strip() for c in ns.controllers.split(",") if c.strip()]
    runs = [SafetyRun({"scenario": name, "controller": c}, load_scenario(name, tuple(ns.overrides), controller=c),
                      False)
            for name in ns.scenarios.split(",") for c in controllers]
    if ns.stress:
        stress = StressConfig(max_delays=_int_list(ns.max_delay, "--max-delay"),
                              losses=_float_list(ns.loss, "--loss"), seeds=ns.seeds,
                              controllers=tuple(c.strip() for c in ns.stress_controllers.split(",")),
                              overrides=tuple(ns.overrides))
        runs += [SafetyRun({"controller": p.controller, "tau_bar": p.max_delay_steps, "loss": p.loss,
                            "seed": p.seed}, scenario_of(stress, p), True) for p in expand(stress)]
    return runs


def table(rows: list[dict[str, Any]], keys: tuple[str, ...]) -> list[str]:
    """A markdown table of ``rows`` with the columns ``keys`` + :data:`COLUMNS` (``–`` where a run failed)."""
    head = [*keys, *COLUMNS]
    return markdown_table(head, [[r.get(c) for c in head] for r in rows])


def stress_summary(grid: list[dict[str, Any]]) -> list[str]:
    """Per stress controller: how many runs had a near miss, and the worst minimum separation."""
    lines = []
    for c in dict.fromkeys(g["controller"] for g in grid):
        mine = [g for g in grid if g["controller"] == c and g["status"] in FINISHED]
        worst = min((g["min_separation_m"] for g in mine if g["min_separation_m"] is not None), default=None)
        lines += [f"Stress, {c}: {sum(g['near_misses'] > 0 for g in mine)} of {len(mine)} runs with a near "
                  f"miss, worst minimum separation {table_cell(worst)} m.", ""]
    return lines


def run(ns: argparse.Namespace) -> int:
    """Run the table (and the stress grid) ``--jobs`` at a time; print and write ``safety.md``."""
    runs = plan(ns)
    out = ns.out or stamped_folder("safety")
    out.mkdir(parents=True, exist_ok=True)
    tasks = [pool.RunTask(i, r.scenario, out / "runs" / f"{i:03d}-{r.name}", f"{out.name}-{i:03d}-{r.name}",
                          plots=False, in_memory=True) for i, r in enumerate(runs)]
    rows: dict[int, dict[str, Any]] = {}

    def on_result(result: pool.RunResult) -> None:
        task, r = tasks[result.index], runs[result.index]
        row = {**r.labels, "status": result.status, "run_dir": str(task.run_dir)}
        if result.status in FINISHED:
            row |= figures(json.loads((task.run_dir / "metrics.json").read_text()))
            said = (f"min separation {table_cell(row['min_separation_m'])} m, {row['near_misses']} near misses"
                    + (", diverged" if row["diverged"] else ""))
        else:
            said = f"{result.status}: {result.failure}"
        rows[result.index] = row
        print(f"{'stress ' if r.stress else ''}{' '.join(str(v) for v in r.labels.values())}: {said}", flush=True)

    interrupted = False
    try:
        pool.run_tasks(tasks, ns.jobs or pool.default_jobs(tasks), on_result)
    except KeyboardInterrupt as exc:
        interrupted = True
        for result in getattr(exc, "results", []):  # the runs stopped: interrupted, or finished just in time
            if result.index not in rows:
                on_result(result)
    done = [rows[i] for i in sorted(rows)]
    main = [row for i, row in sorted(rows.items()) if not runs[i].stress]
    grid = [row for i, row in sorted(rows.items()) if runs[i].stress]
    lines = ["# Separation (issue 20)", "", *table(main, ("scenario", "controller"))]
    if grid:
        lines += ["", *stress_summary(grid), *table(grid, ("controller", "tau_bar", "loss", "seed"))]
    failed = [row for row in done if row["status"] not in FINISHED]
    if failed:
        lines += ["", *(f"{row['status']}: {row['run_dir']}" for row in failed)]
    (out / "safety.json").write_text(json.dumps({"table": main, "stress": grid}, indent=1) + "\n")
    (out / "safety.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:len(main) + 4]))
    print(f"wrote {out / 'safety.md'}")
    if interrupted:
        print(f"interrupted: {sum(r['status'] in FINISHED for r in done)} of {len(runs)} runs finished",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    for row in failed:
        print(f"failed: {row['run_dir']}", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK
