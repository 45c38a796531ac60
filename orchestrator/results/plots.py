"""The figures of a run (the paper's Figs. 2-6 plus shape error and trigger events) and of a comparison.

Figures are drawn on standalone Agg canvases (no pyplot state), so plotting is safe in any process.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from agents.reference import leader_path_state
from orchestrator.results.metrics import REASONS, formation_errors
from orchestrator.results.record import Recording
from plant.model import POS

logger = logging.getLogger(__name__)

PAPER_BAND_M = (-0.21, 0.19)  # the paper's formation distance error range (Section 5)
REASON_COLOURS = dict(zip(REASONS, ("C7", "C2", "C3", "C4", "C1", "C0", "C6"), strict=True))

# file name: (title, how to read it)
FIGURES: dict[str, tuple[str, str]] = {
    "trajectories_3d.png": (
        "3-D trajectories (Fig. 2)",
        "each vehicle's path from its start (dot); dashed: the leader's reference path.",
    ),
    "top_view.png": (
        "Top view (Fig. 3)",
        "x-y paths; dashed: the leader's reference path, which the followers should trace shifted by their "
        "offsets.",
    ),
    "thrusts.png": (
        "Motor thrusts (Fig. 4)",
        "F1..F4 of each vehicle; dotted red: the thrust bounds (hover is m g / 4 per motor).",
    ),
    "states.png": ("Six degrees of freedom (Fig. 5)", "x, y, z (m) and φ, θ, ψ (rad) of every vehicle."),
    "formation_distance.png": (
        "Formation distances (Fig. 6)",
        "top: ‖p_i − p_leader‖ per follower, dashed the desired ‖e_i‖; bottom: the distance error, scaled to "
        "the keeping phase (after the vertical line), grey its spread over the followers, dotted the paper's "
        "[−0.21, 0.19] m.",
    ),
    "shape_error.png": (
        "Shape error",
        "‖p_i − p_leader − R_path(t) e_i‖ per follower: unlike the distance error it also sees a rotated or "
        "lagging formation.",
    ),
    "triggers.png": (
        "Trigger events and solve times",
        "top: one row per agent, a mark at every solve coloured by its trigger reason; bottom: the wall time "
        "of each solve.",
    ),
}
COMPARISON_FIGURES: dict[str, tuple[str, str]] = {
    "compare_distance_error.png": (
        "Formation distance error",
        "per controller the band between the smallest and the largest follower error; top: the whole run, the "
        "fly-in included; bottom: the keeping phase alone (after the vertical line), scaled to it, each band's "
        "edges drawn, dotted the paper's [−0.21, 0.19] m.",
    ),
    "compare_shape_error.png": (
        "Shape error",
        "per controller the largest follower shape error over time; top: the whole run; bottom: the keeping phase, "
        "scaled to it.",
    ),
    "compare_top_view.png": ("Top views", "x-y paths of every vehicle, one panel per controller."),
}


def _figure(rows: int = 1, cols: int = 1, size: tuple[float, float] = (9, 5)) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False) if rows * cols else np.empty((0, 0))


def _times(rec: Recording) -> np.ndarray:
    return np.arange(rec.steps_recorded + 1) * rec.info.dt_s


def _positions(rec: Recording) -> np.ndarray:
    return rec.states[: rec.steps_recorded + 1][:, :, list(POS)]


def _reference_path(rec: Recording) -> np.ndarray:
    return leader_path_state(_times(rec), rec.info.leader_path)[:, list(POS)]


def _top_view(rec: Recording, ax: Axes) -> None:
    pos, ref = _positions(rec), _reference_path(rec)
    for v, vid in enumerate(rec.info.vehicle_ids):
        ax.plot(pos[:, v, 0], pos[:, v, 1], color=f"C{v}", lw=1.0, label=f"vehicle {vid}")
        ax.plot(pos[:1, v, 0], pos[:1, v, 1], "o", color=f"C{v}", ms=4)
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=0.7, label="leader reference")
    ax.set(xlabel="x (m)", ylabel="y (m)", aspect="equal")


def _legend_outside(ax: Axes, **kwargs: object) -> None:
    """The legend to the right of the axes, where it covers no data (the starts of the vehicles, say)."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize="small", **kwargs)


def plot_trajectories_3d(rec: Recording) -> Figure:
    """Fig. 2: the vehicles' paths in space and the leader's reference path."""
    fig, _ = _figure(0, 0, (8.0, 7.0))
    ax = fig.add_subplot(projection="3d")
    pos, ref = _positions(rec), _reference_path(rec)
    for v, vid in enumerate(rec.info.vehicle_ids):
        ax.plot(pos[:, v, 0], pos[:, v, 1], pos[:, v, 2], color=f"C{v}", lw=1.0, label=f"vehicle {vid}")
        ax.scatter(pos[:1, v, 0], pos[:1, v, 1], pos[:1, v, 2], color=f"C{v}", s=12)
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=0.7, label="leader reference")
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title="Trajectories")
    ax.legend(fontsize="small")
    return fig


def plot_top_view(rec: Recording) -> Figure:
    """Fig. 3: the x-y paths of all vehicles and the leader's reference path."""
    fig, axes = _figure(size=(8.0, 7.0))
    _top_view(rec, axes[0, 0])
    _legend_outside(axes[0, 0])
    axes[0, 0].set_title("Top view")
    return fig


def plot_thrusts(rec: Recording) -> Figure:
    """Fig. 4: motor thrusts per vehicle with the bounds."""
    ids = rec.info.vehicle_ids
    fig, axes = _figure(len(ids), 1, (9.0, 1.8 * len(ids) + 1))
    t = _times(rec)[:-1]
    for v, vid in enumerate(ids):
        ax = axes[v, 0]
        for m in range(4):
            ax.plot(t, rec.thrust[: len(t), v, m], lw=0.8, label=f"F{m + 1}")
        for bound in (rec.info.thrust_min_n, rec.info.thrust_max_n):
            ax.axhline(bound, color="r", ls=":", lw=0.8)
        ax.set(ylabel=f"{vid}: F (N)")
    axes[0, 0].legend(ncol=4, fontsize="small")
    axes[-1, 0].set_xlabel("t (s)")
    return fig


def plot_states(rec: Recording) -> Figure:
    """Fig. 5: the six degrees of freedom of every vehicle."""
    fig, axes = _figure(3, 2, (10.0, 8.0))
    t, states = _times(rec), rec.states[: rec.steps_recorded + 1]
    labels = ("x (m)", "φ (rad)", "y (m)", "θ (rad)", "z (m)", "ψ (rad)")
    for n, (index, label) in enumerate(zip((0, 6, 2, 8, 4, 10), labels, strict=True)):
        ax = axes[n // 2, n % 2]
        for v, vid in enumerate(rec.info.vehicle_ids):
            ax.plot(t, states[:, v, index], color=f"C{v}", lw=0.8, label=f"{vid}")
        ax.set(ylabel=label)
    axes[0, 0].legend(ncol=len(rec.info.vehicle_ids), fontsize="small")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    return fig


def _band(ax: Axes, t: np.ndarray, values: np.ndarray, colour: str, label: str | None = None) -> None:
    if values.shape[1]:
        lo, hi = np.fmin.reduce(values, axis=1), np.fmax.reduce(values, axis=1)
        ax.fill_between(t, lo, hi, color=colour, alpha=0.3, lw=0, label=label)


def _scale_to(ax: Axes, values: np.ndarray, also: tuple[float, ...] = ()) -> None:
    """The y-limits of ``ax`` around the finite ``values`` (and ``also``), with a fifth of their span either side:
    a panel scaled to the keeping phase, not to the fly-in."""
    v = np.concatenate([np.asarray(also, dtype=float), np.ravel(values)])
    v = v[np.isfinite(v)]
    if v.size:
        lo, hi = float(v.min()), float(v.max())
        pad = 0.2 * (hi - lo) or 0.05
        ax.set_ylim(lo - pad, hi + pad)


def plot_formation_distance(rec: Recording) -> Figure:
    """Fig. 6: follower-to-leader distances with the desired ones, and the distance error band."""
    fe = formation_errors(rec)
    fig, axes = _figure(2, 1, (9.0, 7.0))
    for f, vid in enumerate(fe.followers):
        colour = f"C{rec.index(vid)}"
        axes[0, 0].plot(fe.t_s, fe.distance_m[:, f], color=colour, lw=0.9, label=f"{vid}")
        axes[0, 0].axhline(fe.desired_m[f], color=colour, ls="--", lw=0.7)
        axes[1, 0].plot(fe.t_s, fe.distance_error_m[:, f], color=colour, lw=0.9, label=f"{vid}")
    _band(axes[1, 0], fe.t_s, fe.distance_error_m, "0.6", "spread")
    for bound in PAPER_BAND_M:
        axes[1, 0].axhline(bound, color="k", ls=":", lw=0.8)
    for ax in axes[:, 0]:
        ax.axvline(rec.info.keeping_from_s, color="k", lw=0.6)
    _scale_to(axes[1, 0], fe.distance_error_m[fe.t_s >= rec.info.keeping_from_s], PAPER_BAND_M)
    axes[0, 0].set(ylabel="‖p_i − p_leader‖ (m)", title="Formation distances")
    axes[1, 0].set(ylabel="distance error (m)", xlabel="t (s)")
    axes[0, 0].legend(title="follower", fontsize="small")
    return fig


def plot_shape_error(rec: Recording) -> Figure:
    """The shape error of every follower against the path frame."""
    fe = formation_errors(rec)
    fig, axes = _figure()
    for f, vid in enumerate(fe.followers):
        axes[0, 0].plot(fe.t_s, fe.shape_error_m[:, f], color=f"C{rec.index(vid)}", lw=0.9, label=f"{vid}")
    axes[0, 0].axvline(rec.info.keeping_from_s, color="k", lw=0.6)
    axes[0, 0].set(xlabel="t (s)", ylabel="shape error (m)", title="Shape error")
    axes[0, 0].legend(title="follower", fontsize="small")
    return fig


def plot_triggers(rec: Recording) -> Figure:
    """Solve events per agent coloured by trigger reason, and the solve times."""
    fig, axes = _figure(2, 1, (9.0, 6.0))
    n, ids = rec.steps_recorded, rec.info.vehicle_ids
    t = np.arange(n) * rec.info.dt_s
    labelled: set[str] = set()
    for v, vid in enumerate(ids):
        solved = rec.triggered[:n, v] & rec.telemetry_seen[:n, v]
        for reason in sorted(set(rec.reasons[:n, v][solved])):
            mask = solved & (rec.reasons[:n, v] == reason)
            axes[0, 0].scatter(t[mask], np.full(mask.sum(), v), marker="|", s=80,
                               color=REASON_COLOURS.get(reason, "k"), label=None if reason in labelled else reason)
            labelled.add(reason)  # each reason in the key once, whichever agent has it first (first_plan: none of
            # the leader's)
        axes[1, 0].plot(t[solved], rec.telemetry["solve_ms"][:n, v][solved], ".", ms=3, color=f"C{v}",
                        label=f"{vid}")
    handles = {h.get_label(): h for h in axes[0, 0].collections if not h.get_label().startswith("_")}
    ordered = {r: handles[r] for r in REASONS if r in handles}  # the key in REASONS' order
    if ordered:
        _legend_outside(axes[0, 0], handles=list(ordered.values()), labels=list(ordered), title="trigger reason")
    if axes[1, 0].lines:
        _legend_outside(axes[1, 0], title="agent", markerscale=3)
    axes[0, 0].set(yticks=range(len(ids)), yticklabels=[str(i) for i in ids], ylabel="agent", title="Solves",
                   ylim=(-0.5, len(ids) - 0.5))
    axes[1, 0].set(xlabel="t (s)", ylabel="solve time (ms)")
    return fig


PLOTTERS: dict[str, Callable[[Recording], Figure]] = {
    "trajectories_3d.png": plot_trajectories_3d,
    "top_view.png": plot_top_view,
    "thrusts.png": plot_thrusts,
    "states.png": plot_states,
    "formation_distance.png": plot_formation_distance,
    "shape_error.png": plot_shape_error,
    "triggers.png": plot_triggers,
}


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the legends beside the axes included
    logger.debug("wrote %s", path)
    return path


def plot_all(rec: Recording, out_dir: Path) -> list[Path]:
    """Write every figure of :data:`FIGURES` into ``out_dir``; return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [_save(plot(rec), out_dir / name) for name, plot in PLOTTERS.items()]


def _edged_band(ax: Axes, t: np.ndarray, values: np.ndarray, colour: str, label: str) -> None:
    """The band between the smallest and the largest of ``values`` (per row), lightly filled, its edges drawn:
    solid the largest, dashed the smallest (overlapping bands stay apart)."""
    lo, hi = np.fmin.reduce(values, axis=1), np.fmax.reduce(values, axis=1)
    ax.fill_between(t, lo, hi, color=colour, alpha=0.15, lw=0)
    ax.plot(t, hi, color=colour, lw=0.9, label=label)
    ax.plot(t, lo, color=colour, ls="--", lw=0.9)


def plot_compare_distance(recordings: dict[str, Recording]) -> Figure:
    """Per controller the band of the follower distance errors: the whole run, and the keeping phase alone."""
    fig, axes = _figure(2, 1, (9.0, 7.5))
    whole, keep = axes[0, 0], axes[1, 0]
    kept: list[np.ndarray] = []
    start, end = 0.0, 0.0
    for c, (name, rec) in enumerate(recordings.items()):
        fe = formation_errors(rec)
        start, end = rec.info.keeping_from_s, max(end, float(fe.t_s[-1]) if fe.t_s.size else 0.0)
        inside = fe.t_s >= start
        if fe.followers:
            _edged_band(whole, fe.t_s, fe.distance_error_m, f"C{c}", name)
            _edged_band(keep, fe.t_s[inside], fe.distance_error_m[inside], f"C{c}", name)
            kept.append(fe.distance_error_m[inside])
    for bound in PAPER_BAND_M:
        keep.axhline(bound, color="k", ls=":", lw=0.8, label="paper's range" if bound == PAPER_BAND_M[0] else None)
    whole.axvline(start, color="k", lw=0.6, label=f"keeping phase from {start:g} s")
    keep.set_xlim(start, max(end, start + 1e-9))
    _scale_to(keep, np.concatenate([k.ravel() for k in kept]) if kept else np.empty(0), PAPER_BAND_M)
    whole.set(ylabel="distance error (m)",
              title="Formation distance error, whole run: solid the largest, dashed the smallest follower error")
    keep.set(xlabel="t (s)", ylabel="distance error (m)", title=f"Keeping phase (t ≥ {start:g} s)")
    _legend_outside(whole)
    _legend_outside(keep, title="controller")
    return fig


def plot_compare_shape(recordings: dict[str, Recording]) -> Figure:
    """Per controller the largest follower shape error: the whole run, and the keeping phase scaled to it."""
    fig, axes = _figure(2, 1, (9.0, 7.0))
    kept: list[np.ndarray] = []
    start = 0.0
    for c, (name, rec) in enumerate(recordings.items()):
        fe = formation_errors(rec)
        start = rec.info.keeping_from_s
        if fe.followers:
            worst = np.fmax.reduce(fe.shape_error_m, axis=1)
            axes[0, 0].plot(fe.t_s, worst, color=f"C{c}", label=name)
            inside = fe.t_s >= start
            axes[1, 0].plot(fe.t_s[inside], worst[inside], color=f"C{c}", label=name)
            kept.append(worst[inside])
    axes[0, 0].axvline(start, color="k", lw=0.6, label=f"keeping phase from {start:g} s")
    _scale_to(axes[1, 0], np.concatenate(kept) if kept else np.empty(0), (0.0,))
    axes[0, 0].set(ylabel="largest shape error (m)", title="Shape error: whole run")
    axes[1, 0].set(xlabel="t (s)", ylabel="largest shape error (m)", title=f"Keeping phase (t ≥ {start:g} s)")
    _legend_outside(axes[0, 0])
    _legend_outside(axes[1, 0], title="controller")
    return fig


def plot_compare_top_views(recordings: dict[str, Recording]) -> Figure:
    """The x-y paths of every vehicle, one panel per controller."""
    fig, axes = _figure(1, max(1, len(recordings)), (5.0 * max(1, len(recordings)), 5.5))
    for c, (name, rec) in enumerate(recordings.items()):
        _top_view(rec, axes[0, c])
        axes[0, c].set_title(name)
    if recordings:
        _legend_outside(axes[0, -1])
    return fig


COMPARISON_PLOTTERS: dict[str, Callable[[dict[str, Recording]], Figure]] = {
    "compare_distance_error.png": plot_compare_distance,
    "compare_shape_error.png": plot_compare_shape,
    "compare_top_view.png": plot_compare_top_views,
}


def overlay_plots(recordings: dict[str, Recording], out_dir: Path) -> list[Path]:
    """Write the figures of :data:`COMPARISON_FIGURES` for several controllers' runs into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [_save(plot(recordings), out_dir / name) for name, plot in COMPARISON_PLOTTERS.items()]
