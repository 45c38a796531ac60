"""The sweep's tables: a row per grid point, ``stress.csv`` and the pivot tables of ``stress.md``."""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.experiments.stress.grid import GridPoint, StressConfig

STATUSES = ("completed", "diverged", "failed", "interrupted")  # interrupted: only when the sweep is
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


def by_group(rows: Sequence[Row]) -> dict[tuple[str, tuple[tuple[str, str], ...]], list[Row]]:
    """The rows per profile and sweep value (one section of stress.md, one row of figures)."""
    out: dict[tuple[str, tuple[tuple[str, str], ...]], list[Row]] = {}
    for r in rows:
        out.setdefault((r.point.profile, r.point.sweep), []).append(r)
    return out


def by_cell(rows: Sequence[Row]) -> dict[tuple[str, int, float], list[Row]]:
    """The rows per (controller, τ̄, loss): the seeds of one table cell."""
    out: dict[tuple[str, int, float], list[Row]] = {}
    for r in rows:
        out.setdefault((r.point.controller, r.point.max_delay_steps, r.point.loss), []).append(r)
    return out


def mean_of(rows: Sequence[Row], key: str) -> float | None:
    """The mean of a metrics column over the rows that have it (None if none has)."""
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
    cells = by_cell(rows)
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
            lines.append(f"- {controller}, loss {p:g}: holds (max |e| ≤ {tolerance_m:g} m) at every τ̄ tried, "
                         f"up to {taus[-1]} (the largest: where it breaks is not known)")
        else:
            held = [t for t in taus if t < tau]
            upto = f"holds up to τ̄ = {held[-1]}, " if held else ""
            lines.append(f"- {controller}, loss {p:g}: {upto}breaks at τ̄ = {tau}")
    return [*lines, ""]


def _mean_cell(key: str, digits: int) -> Callable[[Sequence[Row]], str]:
    return lambda rows: _num(mean_of(rows, key), digits)


def _load_cell(rows: Sequence[Row]) -> str:
    return f"{_num(mean_of(rows, 'solves'))} / {_num(mean_of(rows, 'broadcasts'))}"


def _staleness_cell(rows: Sequence[Row]) -> str:
    return " / ".join(_num(mean_of(rows, key), 1) for key in ("stale_solves", "discarded", "aoi_max_steps"))


PIVOTS: tuple[tuple[str, Callable[[Sequence[Row]], str]], ...] = (
    ("Keeping-phase max |distance error| (m), worst over seeds", _error_cell),
    ("Keeping-phase rms distance error (m), mean over seeds", _mean_cell("distance_error_rms_m", 3)),
    ("Solves / broadcasts (all agents), mean over seeds", _load_cell),
    ("Stale solves / discarded plans / max age of information (steps), mean over seeds", _staleness_cell),
)


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def write_markdown(path: Path, cfg: StressConfig, rows: Sequence[Row], seconds: float) -> Path:
    """Write ``stress.md``: the grid, then per profile and sweep value the pivot tables τ̄ × loss."""
    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    runs = len({r.run_dir for r in rows})
    lines = [
        f"# Stress sweep: scenario {cfg.scenario}", "",
        f"{_plural(len(rows), 'grid point')}, {_plural(runs, 'run')} ({counts['completed']} completed, "
        f"{counts['diverged']} diverged, {counts['failed']} failed"
        + (f", {counts['interrupted']} interrupted" if counts["interrupted"] else "")
        + f") in {seconds / 60:.1f} min "
        f"with {_plural(cfg.jobs, 'job')} at a time"
        + (f" on the Dask cluster at {cfg.scheduler}" if cfg.scheduler else "")
        + (", every run through the processes" if cfg.processes
           else ", lockstep sim runs on the in-memory harness (--processes: through the processes)") + ". "
        f"Controllers {', '.join(cfg.controllers)}; {'seed 0' if cfg.seeds == 1 else f'seeds 0–{cfg.seeds - 1}'}; "
        f"duration {'the scenario’s' if cfg.duration_s is None else f'{cfg.duration_s:g} s'}"
        + (f"; --set {' '.join(cfg.overrides)}" if cfg.overrides else "") + ".", "",
        "Cells: keeping-phase max |distance error| (m), worst over seeds; **bold ✗** marks a diverged run "
        "(error past divergence_m). τ̄ = 1 is the ideal network `none`; loss p composes `loss:p=p`.", "",
    ]
    for (profile, sweep), group in by_group(rows).items():
        title = f"## Profile `{profile}`" + "".join(f", {k} = {v}" for k, v in sweep)
        taus = sorted({r.point.max_delay_steps for r in group})
        losses = sorted({r.point.loss for r in group})
        cells = by_cell(group)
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

