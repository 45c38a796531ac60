"""``safety``: the separation table of issue 20 (docs/safety.md), run on the in-memory harness.

Every ``--scenarios`` × ``--controllers`` run once (seed 0), and with ``--stress`` the stress grid on ``paper``
(the ``stress`` command's: uniform delays, ``--max-delay`` × ``--loss`` × ``--seeds``) for every
``--stress-controllers``, all on
the in-memory harness (the same nodes as the processes, the same metrics in lockstep: docs/processes.md), one run
at a time. Separation is counted from the scenarios' ``separation_from_s`` (0 in the paper's). Writes
``safety.md`` (the tables) and ``safety.json`` (every run's figures) into ``--out``; every figure is read from
the run's ``compute_metrics`` (what ``metrics.json`` holds).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from orchestrator.experiments.stress.grid import StressConfig, _float_list, _int_list, expand, scenario_of
from orchestrator.results import stamped_folder
from orchestrator.results.report import markdown_table, table_cell
from orchestrator.scenarios import Scenario, load_scenario, resolve

TABLE_CONTROLLERS = "dmpc,edmpc,decoupled,edmpc-measured,edmpc-safe,edmpc-sensed"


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


def _one(sc: Scenario) -> dict[str, Any]:
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics

    return figures(compute_metrics(run_in_memory(resolve(sc))))


COLUMNS = ("min_separation_m", "near_misses", "within_2x_s", "distance_error_min_m", "distance_error_max_m",
           "broadcasts", "link_messages", "solve_ms_median", "slack_solves", "conflict_triggers", "braking_steps")


def table(rows: list[dict[str, Any]], keys: tuple[str, ...]) -> list[str]:
    """A markdown table of ``rows`` with the columns ``keys`` + :data:`COLUMNS`."""
    head = [*keys, *COLUMNS]
    return markdown_table(head, [[r[c] for c in head] for r in rows])


def run(ns: argparse.Namespace) -> int:
    """Run the table (and the stress grid); print and write ``safety.md``."""
    out = ns.out or stamped_folder("safety")
    controllers = [c.strip() for c in ns.controllers.split(",") if c.strip()]
    # a bad value raises ConfigError naming the option: the command line exits 2 with it
    plans = [(name, c, load_scenario(name, tuple(ns.overrides), controller=c))
             for name in ns.scenarios.split(",") for c in controllers]
    stress = StressConfig(max_delays=_int_list(ns.max_delay, "--max-delay"), losses=_float_list(ns.loss, "--loss"),
                          seeds=ns.seeds, controllers=tuple(c.strip() for c in ns.stress_controllers.split(",")),
                          overrides=tuple(ns.overrides)) if ns.stress else None
    rows = []
    for name, c, sc in plans:
        rows.append({"scenario": name, "controller": c, **_one(sc)})
        print(f"{name} {c}: min separation {table_cell(rows[-1]['min_separation_m'])} m, "
              f"{rows[-1]['near_misses']} near misses", flush=True)
    lines = ["# Separation (issue 20)", "", *table(rows, ("scenario", "controller"))]
    grid = []
    if stress is not None:
        for p in expand(stress):
            grid.append({"controller": p.controller, "tau_bar": p.max_delay_steps, "loss": p.loss, "seed": p.seed,
                         **_one(scenario_of(stress, p))})
            print(f"stress {p.controller} tau_bar {p.max_delay_steps} loss {p.loss} seed {p.seed}: "
                  f"{grid[-1]['near_misses']} near misses", flush=True)
        for c in stress.controllers:
            mine = [g for g in grid if g["controller"] == c]
            worst = min((g["min_separation_m"] for g in mine if g["min_separation_m"] is not None), default=None)
            lines += [f"Stress, {c}: {sum(g['near_misses'] > 0 for g in mine)} of {len(mine)} runs with a near "
                      f"miss, worst minimum separation {table_cell(worst)} m.", ""]
        lines += table(grid, ("controller", "tau_bar", "loss", "seed"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "safety.json").write_text(json.dumps({"table": rows, "stress": grid}, indent=1) + "\n")
    (out / "safety.md").write_text("\n".join(lines))
    print("\n".join(lines[:len(rows) + 4]))
    print(f"wrote {out / 'safety.md'}")
    return 0
