"""The sweep's figure ``stress.png``: formation-error band and communication load against τ̄ and loss."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from orchestrator.experiments.stress.tables import Row, by_cell, by_group, mean_of


def _plot_group(ax_err: Axes, ax_load: Axes, rows: Sequence[Row], divergence_m: float | None,
                tolerance_m: float | None) -> None:
    cells = by_cell(rows)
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
            load = [mean_of(cells[(controller, t, p)], "broadcasts") for t in taus]
            xs = [t for t, v in zip(taus, load, strict=True) if v is not None]
            ax_load.plot(xs, [v for v in load if v is not None], label=f"{controller}, loss {p:g}", **style)
    if divergence_m is not None:
        ax_err.axhline(divergence_m, color="C3", linewidth=0.8, linestyle=":", label="divergence_m")
    if tolerance_m is not None:  # what stress.md's "where the formation breaks" judges by
        ax_err.axhline(tolerance_m, color="k", linewidth=0.8, linestyle="--", label=f"--tolerance {tolerance_m:g} m")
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


def plot_stress(rows: Sequence[Row], divergence_m: float | None = None, tolerance_m: float | None = None) -> Figure:
    """``stress.png``'s figure: per profile and sweep value, error band and broadcasts against τ̄.

    The band is the min–max over seeds around the median; one colour per controller, one line style per loss;
    dotted ``divergence_m``, dashed the ``--tolerance`` that stress.md judges by.
    """
    groups = by_group(rows)
    fig = Figure(figsize=(11, 4 * len(groups)), layout="constrained")
    axes = fig.subplots(len(groups), 2, squeeze=False)
    for (profile, sweep), (ax_err, ax_load) in zip(groups, axes, strict=True):
        title = f"{profile}" + "".join(f", {k}={v}" for k, v in sweep)
        _plot_group(ax_err, ax_load, groups[(profile, sweep)], divergence_m, tolerance_m)
        ax_err.set_title(f"{title}: formation error")
        ax_load.set_title(f"{title}: communication load")
    return fig


def write_plot(path: Path, rows: Sequence[Row], divergence_m: float | None = None,
               tolerance_m: float | None = None) -> Path:
    """Write ``stress.png`` (:func:`plot_stress`)."""
    FigureCanvasAgg(plot_stress(rows, divergence_m, tolerance_m)).print_png(str(path))
    return path

