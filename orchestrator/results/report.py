"""Markdown reports: ``report.md`` of a run and ``comparison.md`` of several controllers on one scenario."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from network import trace
from orchestrator.results.plots import COMPARISON_FIGURES, FIGURES, overlay_plots, plot_all
from orchestrator.results.record import Recording

logger = logging.getLogger(__name__)

ERROR_COLUMNS = {
    "distance_error_min_m": "distance error min (m)",
    "distance_error_max_m": "distance error max (m)",
    "distance_error_rms_m": "distance error rms (m)",
    "shape_error_max_m": "shape error max (m)",
    "shape_error_rms_m": "shape error rms (m)",
}


def table_cell(value: Any) -> str:
    """A table cell: ``–`` for None, four significant digits for floats."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown_table(header: list[str], rows: list[list[Any]]) -> list[str]:
    """A markdown table (its lines and a blank one), every cell through :func:`table_cell`."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return [*lines, *("| " + " | ".join(table_cell(c) for c in row) + " |" for row in rows), ""]


def _slash(stats: dict[str, Any], keys: tuple[str, ...]) -> str:
    return " / ".join(table_cell(stats[k]) for k in keys)


def _formation(rec: Recording, m: dict[str, Any]) -> list[str]:
    f = m["formation"]
    rows = [[f"keeping phase (t ≥ {rec.info.keeping_from_s:g} s)", *(f[k] for k in ERROR_COLUMNS)],
            ["whole run", *(f["whole_run"][k] for k in ERROR_COLUMNS)]]
    for i, stats in f["per_follower"].items():
        rows.append([f"follower {i} (keeping)", *(stats[k] for k in ERROR_COLUMNS)])
    return ["## Formation", "", *markdown_table(["", *ERROR_COLUMNS.values()], rows)]


AGENT_COLUMNS = [
    "What the columns count (per agent; steps are sampling periods of the scenario's Δt):",
    "",
    "- bytes: the encoded size of its broadcasts, each counted once (the network fans it out to the out-neighbours).",
    "- triggers: its solves by reason: initial (its first solve, at step 0), first_plan (a follower's first solve, "
    "once every in-neighbour's first plan has come), deviation (the measured state left the stored prediction by "
    "more than the trigger level: O of (7), or edmpc-measured's measured level), neighbour (edmpc-measured: a newer "
    "in-neighbour plan moved the reference), max_interval (H_max steps since the last solve, or the plan ran out: "
    "(8)), periodic (DMPC: every step).",
    "- inter-event: steps between two of its solves.",
    "- plan age: at each solve, how many steps old the newest plan held from each in-neighbour is.",
    "- padding: at each solve, the share (0–1) of its horizon's reference samples that came from a neighbour plan's "
    "padding (the held terminal point beyond its prediction) rather than its prediction; stale solves: solves "
    "with that share above one half.",
    "- slack used: solves whose consistency constraint (10) had to be relaxed (a counted slack) to be feasible.",
    "- terminal violations: solves whose soft terminal constraints (the set Ω_ε and the bound ‖e(s)‖ ≤ εT/(s − t_k)) "
    "were violated (their exact L1 penalty was active).",
    "- rejected / discarded: messages it dropped as invalid / as not newer than the plan it held from that sender.",
]


def _agents(m: dict[str, Any]) -> list[str]:
    header = ["agent", "solves", "broadcasts", "bytes", "triggers", "inter-event min / median / max",
              "plan age mean / max", "padding mean / max", "stale solves", "solver failures", "slack used",
              "terminal violations", "rejected / discarded"]
    rows = []
    for i, a in {**m["per_agent"], "total": m["totals"]}.items():
        reasons = ", ".join(f"{r} {n}" for r, n in a["trigger_reasons"].items() if n) or "–"
        per_agent = i != "total"
        rows.append([
            i, a["solves"], a["broadcasts"], a["bytes_sent"], reasons,
            _slash(a["inter_event_steps"], ("min", "median", "max")) if per_agent else "",
            _slash(a["plan_age_steps"], ("mean", "max")) if per_agent else "",
            _slash(a["reference_padding_fraction"], ("mean", "max")) if per_agent else "",
            a["stale_solves"], a["solver_failures"], a["consistency_slack_used"], a["terminal_violations"],
            f"{a['rejected']} / {a['discarded']}",
        ])
    return ["## Agents", "", *markdown_table(header, rows), *AGENT_COLUMNS, ""]


def _network(m: dict[str, Any]) -> list[str]:
    n = m["network"]
    rows = [[n["sent"], n["delivered"], n["dropped"], n.get("in_flight", 0), n["rejected"], n["discarded"],
             _slash(n["delay_steps"], ("min", "mean", "max"))]]
    lines = ["## Network", "", *markdown_table(["sent", "delivered", "dropped", "in flight at the end", "rejected",
                                         "discarded", "delay min / mean / max (steps)"], rows),
             "Sent counts link messages (one per broadcast per out-neighbour): sent = delivered + dropped + in "
             "flight at the end (sent in the last steps, due after the run's end).", ""]
    aoi = [[link, s["mean"], s["max"], n["silent_links"].get(link)]
           for link, s in n["age_of_information_steps"].items()]
    header = ["link", "age of information mean (steps)", "max (steps)", "longest silence (s)"]
    return lines + markdown_table(header, aoi)


def _safety_and_timing(m: dict[str, Any]) -> list[str]:
    keys = ("min_separation_m", "near_misses", "thrust_bound_violations", "nan_count", "diverged")
    safety = [[m[k] for k in keys]]
    t = m["timing"]
    solve = [[i, _slash(s, ("median", "p95", "max"))] for i, s in t["solve_ms"].items()]
    return [
        "## Separation and sanity", "",
        *markdown_table(["min separation (m)", "near misses", "thrust bound violations", "NaN values", "diverged"],
                safety),
        *_pairs(m),
        "## Timing (wall clock)", "",
        f"wall {table_cell(t['wall_s'])} s, start-up {table_cell(t['startup_s'])} s, "
        f"transport {table_cell(t['transport_ms_per_step'])} ms per step.", "",
        *markdown_table(["agent", "solve ms median / p95 / max"], solve),
    ]


def _pairs(m: dict[str, Any]) -> list[str]:
    """The ``safety`` object (issue 20): closest approach per pair, time within 2 × the collision distance, the
    separation constraint's activity and slack, conflicts and braking (docs/safety.md)."""
    s = m.get("safety")
    if s is None:  # metrics of a folder older than the object
        return []
    rows = [[pair, p["closest_m"], p["closest_at_s"], p["near_misses"], p["within_2x_s"]]
            for pair, p in sorted(s["per_pair"].items(), key=lambda item: item[1]["closest_m"] or float("inf"))]
    c = s["constraint"]
    return [
        *markdown_table(["pair", "closest (m)", "at (s)", "near misses", "within 2x collision distance (s)"], rows),
        f"Some pair within 2x the collision distance for {table_cell(s['within_2x_s'])} s. Separation constraint: "
        f"{c['solves']} solves with {c['rows']} rows, {c['active_rows']} binding; slack used in {c['slack_solves']} "
        f"solves (largest {table_cell(c['slack_max_m'])} m); margin capped in {c['margin_capped_solves']} solves. "
        f"Conflicts predicted on {s['conflict_steps']} agent-steps, braking flown on {s['braking_steps']}.", "",
    ]


def _figures(figures: dict[str, tuple[str, str]]) -> list[str]:
    lines = ["## Figures", ""]
    for name, (title, how) in figures.items():
        lines += [f"### {title}", "", f"![{title}]({name})", "", f"How to read `{name}`: {how}", ""]
    return lines


def _header(manifest: dict[str, Any], m: dict[str, Any]) -> list[str]:
    scenario = manifest.get("scenario")
    name = scenario.get("name") if isinstance(scenario, dict) else scenario
    keys = ("seed", "plant", "clock", "status", "git_commit")
    facts = ", ".join(f"{k} {table_cell(manifest.get(k))}" for k in keys if k in manifest)
    return [f"# Run {manifest.get('run_id', '')}", "",
            f"Scenario {table_cell(name)}, controller {m['controller']}, {m['steps']} steps "
            f"({m['duration_s']:g} s); {facts}.", "", *_recovered(manifest.get("recovered"))]


def _recovered(note: dict[str, Any] | None) -> list[str]:
    """The warning of a folder rebuilt from a killed run's journal (``report RUN_DIR``)."""
    if not note:
        return []
    n = note["steps_complete"]
    missing = ", ".join(note["missing_final_status"]) or "none"
    return [f"**Rebuilt from `{note['from']}`**: the orchestrator ended without completing this run. The journal "
            f"was whole up to {note['journal_ends_at']} ({note['journal_bytes']} bytes; {note['torn_bytes']} torn "
            f"bytes dropped, {note['skipped_records']} records skipped). Steps 0..{n} of {note['steps']} are "
            f"complete (t ≤ {note['t_complete_s']:g} s: every state of steps 0..{n}, every telemetry of steps "
            f"0..{n - 1}); the rest of the run is missing, and so are the final counters (rejected, discarded, "
            f"deadline misses) of the processes that never reported done: {missing}.", ""]


TRACE = "trace.md"


def trace_table(logs: Path) -> list[str]:
    """The per-hop table of a traced run's ``logs/trace-*.csv`` (:func:`network.trace.hops`), as markdown."""
    return markdown_table(["hop", "count", "median (ms)", "p95 (ms)"],
                          [[h.name, h.count, h.median_ms, h.p95_ms] for h in trace.hops(trace.load(logs))])


def write_trace(run_dir: Path) -> Path:
    """``trace.md``: the per-hop table of a run made with ``up --trace``."""
    path = run_dir / TRACE
    lines = ["# Per-hop trace", "", "Every message of the run, published -> handed to its receiver -> handled "
             "(`network.trace`; the raw events are in `logs/trace-ROLE-ID.csv`).", "",
             *trace_table(run_dir / "logs")]
    path.write_text("\n".join(lines))
    return path


def write_report(run_dir: Path, recording: Recording, metrics: dict[str, Any], manifest: dict[str, Any], *,
                 make_plots: bool = True) -> Path:
    """Write ``report.md`` into ``run_dir`` (and, unless ``make_plots`` is false, the figures it embeds)."""
    run_dir = Path(run_dir)
    if make_plots:
        plot_all(recording, run_dir)
    lines = [*_header(manifest, metrics), *_formation(recording, metrics), *_agents(metrics),
             *_network(metrics), *_safety_and_timing(metrics), *_figures(FIGURES)]
    path = run_dir / "report.md"
    path.write_text("\n".join(lines))
    logger.info("wrote %s", path)
    return path


def _fraction(runs: dict[str, tuple[Recording, dict[str, Any]]]) -> list[str]:
    if "edmpc" not in runs or "dmpc" not in runs:
        return []
    e, d = runs["edmpc"][1]["totals"], runs["dmpc"][1]["totals"]
    parts = [f"{key} {e[key] / d[key]:.1%} of DMPC's ({e[key]} / {d[key]})"
             for key in ("solves", "broadcasts") if d[key]]
    return [f"EDMPC against DMPC: {', '.join(parts)}.", ""] if parts else []


TOTAL_ROWS = {"solves": "solves (all agents)", "broadcasts": "broadcasts (all agents)",
              "bytes_sent": "bytes broadcast (all agents)"}
RUN_ROWS = {"min_separation_m": "min separation (m)", "near_misses": "near misses (pairs closer than the collision "
            "distance)", "diverged": "diverged (keeping-phase error past divergence_m)"}


def _comparison_header(scenario: dict[str, Any] | None, runs: dict[str, tuple[Recording, dict[str, Any]]]) -> list[str]:
    """What the controllers were run on: the scenario, seed, duration, delay profile, plant and clock."""
    rec, m = next(iter(runs.values()))
    sc = scenario or {}
    facts = [f"scenario {sc.get('name', '–')}", f"seed {sc.get('seed', '–')}", f"{m['duration_s']:g} s",
             f"delay profile {sc.get('network', {}).get('profile', '–')}", f"plant {sc.get('plant', '–')}",
             f"clock {sc.get('clock', '–')}"]
    return ["# Comparison", "", f"{', '.join(facts)}; controllers {', '.join(runs)}. Errors are over the keeping "
            f"phase, t ≥ {rec.info.keeping_from_s:g} s; each run's own report.md is in its folder.", ""]


def write_comparison(out_dir: Path, runs: dict[str, tuple[Recording, dict[str, Any]]],
                     scenario: dict[str, Any] | None = None) -> Path:
    """Write ``comparison.md`` (what was run, a side-by-side table, overlaid plots) for controllers run on one
    scenario; ``scenario``: its resolved mapping, as the runs' manifests hold it."""
    out_dir = Path(out_dir)
    overlay_plots({name: rec for name, (rec, _) in runs.items()}, out_dir)
    metrics = {name: m for name, (_, m) in runs.items()}
    rows = [[f"{label}, keeping", *(m["formation"][key] for m in metrics.values())]
            for key, label in ERROR_COLUMNS.items()]
    for key, label in TOTAL_ROWS.items():
        rows.append([label, *(m["totals"][key] for m in metrics.values())])
    for key, label in RUN_ROWS.items():
        rows.append([label, *(m[key] for m in metrics.values())])
    rows.append(["time within 2x the collision distance (s)",
                 *(m.get("safety", {}).get("within_2x_s") for m in metrics.values())])
    lines = [*_comparison_header(scenario, runs), *markdown_table(["", *metrics], rows), *_fraction(runs),
             *_figures(COMPARISON_FIGURES)]
    path = out_dir / "comparison.md"
    path.write_text("\n".join(lines))
    logger.info("wrote %s", path)
    return path
