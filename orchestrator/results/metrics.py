"""The metrics of a run (``metrics.json``, docs/processes.md), a deterministic function of a :class:`Recording`.

Only the object ``timing`` holds wall-clock figures. Statistics without samples are ``None``; nothing is
rounded. Conventions (the keys are described where the run folder is, docs/processes.md):

- the data end at ``steps_recorded`` (n): states 0..n, controls 0..n−1; missing samples are skipped;
- the keys of ``formation`` itself are over the keeping phase, t ≥ ``formation.keeping_from_s`` (the scenario's
  ``keeping_from_s``, 20 s for the paper), like ``per_follower``; ``whole_run`` is over every step;
- ``bytes_sent`` sums the encoded size of each broadcast (published once; the network fans it out);
- ``plan_age_steps``, ``reference_padding_fraction`` and ``stale_solves`` are over the agent's solves;
- ``rejected``/``discarded`` of an agent: the larger of its last telemetry count and its final status counter;
  the network's add the ``rejected``/``discarded`` counters of the network and plant processes;
- ``solver_fallbacks``: the agent's status counter, solves its configured solver failed and the fallback
  (IPOPT) solved again; a failure too (``solver_failures``) only if the fallback failed as well;
- ``budget_stops``: the agent's status counter, solves stopped at their wall-clock budget (realtime; the
  agent then ran its shifted plan, and the plant usually counts the step's control as a deadline miss);
- ``deadline_misses``: the agent's status counter ``deadline_misses`` plus the plant's
  ``deadline_misses/<id>``; ``failsafe_steps``: the plant's ``failsafe_steps/<id>``, steps its vehicle flew
  the failsafe (``plant.failsafe_after_steps`` misses in a row, realtime);
- age of information of a link at control step k = k − sent step of the newest plan delivered by k, from the
  first delivery on; a link is silent when it exceeded ``neighbour_timeout_s`` (a link that never delivered is
  silent for the whole run);
- ``mode_steps``: steps the agent spent in each mode of :func:`agents.reference.neighbour_mode`;
- ``faults.restarts``: every process the orchestrator started again (``--on-exit restart``): when it died, its
  downtime, and ``recovered_after_steps`` from its death until the formation is back in ``recovery_band_m``;
- ``near_misses`` counts episodes: a pair closer than ``collision_distance_m`` over consecutive steps counts
  once, within the window t ≥ ``separation_from_s`` of ``min_separation_m``;
- ``nan_count``: state (0..n), thrust and reference (0..n−1) values that are not finite, missing ones
  included;
- ``safety`` (issue 20, docs/safety.md), over the window of ``min_separation_m``: per pair ``closest_m``,
  ``closest_at_s``, ``near_misses`` (episodes) and ``within_2x_s`` (time closer than 2 × ``collision_distance_m``);
  ``within_2x_s`` of the run (any pair); ``constraint``: the separation rows' solves, rows, binding rows, solves
  that used their slack and its largest value, solves whose margin was capped; ``conflict_steps`` (a conflict with
  a held plan predicted) and ``braking_steps`` (the braking manoeuvre flown), over the whole run.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from itertools import combinations
from typing import Any

import numpy as np

from agents.reference import MODES, path_frames
from agents.trigger import REASONS
from orchestrator.results.record import Recording
from plant.model import POS

COUNTS = ("solves", "broadcasts", "bytes_sent", "solver_failures", "solver_fallbacks", "budget_stops",
          "deadline_misses", "failsafe_steps", "consistency_slack_used", "terminal_violations", "rejected",
          "discarded", "stale_solves")
_EPS = 1e-9


@dataclass(frozen=True)
class FormationErrors:
    """Formation errors of the followers at steps 0..n.

    Attributes:
        t_s: (n+1,) times (s).
        followers: follower ids, the columns of the arrays.
        distance_m: (n+1, F) ‖p_i − p_leader‖ (m).
        desired_m: (F,) ‖e_i‖ (m).
        distance_error_m: (n+1, F) ‖p_i − p_leader‖ − ‖e_i‖ (m).
        shape_error_m: (n+1, F) ‖p_i − p_leader − R_path(t) e_i‖ (m).
    """

    t_s: np.ndarray
    followers: tuple[int, ...]
    distance_m: np.ndarray
    desired_m: np.ndarray
    distance_error_m: np.ndarray
    shape_error_m: np.ndarray


def formation_errors(rec: Recording) -> FormationErrors:
    """Distance and shape errors of every follower over the recorded steps."""
    info, n = rec.info, rec.steps_recorded
    steps = np.arange(n + 1)
    frames = path_frames(steps, info.dt_s, info.leader_path, info.frame_min_speed_mps)
    pos = rec.states[: n + 1][:, :, list(POS)]
    rel = pos - pos[:, [rec.index(info.leader_id)], :]
    cols = [rec.index(f) for f in info.followers]
    offsets = np.array([info.offsets_m[f] for f in info.followers], dtype=float).reshape(-1, 3)
    distance = np.linalg.norm(rel[:, cols, :], axis=2)
    desired = np.linalg.norm(offsets, axis=1)
    rotated = np.einsum("kab,fb->kfa", frames, offsets)
    shape = np.linalg.norm(rel[:, cols, :] - rotated, axis=2)
    return FormationErrors(steps * info.dt_s, info.followers, distance, desired, distance - desired, shape)


def first_step(rec: Recording, t_s: float) -> int:
    """The first step k with k Δt ≥ t_s."""
    return max(0, int(np.ceil(t_s / rec.info.dt_s - _EPS)))


def _finite(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float).ravel()
    return values[np.isfinite(values)]


def _stat(values: np.ndarray, fn: Any, cast: type = float) -> Any:
    """``cast(fn(finite values))``, or None when there are none."""
    v = _finite(values)
    return cast(fn(v)) if v.size else None


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(v**2)))


def _error_stats(distance: np.ndarray, shape: np.ndarray) -> dict[str, float | None]:
    return {
        "distance_error_min_m": _stat(distance, np.min),
        "distance_error_max_m": _stat(distance, np.max),
        "distance_error_rms_m": _stat(distance, _rms),
        "shape_error_max_m": _stat(shape, np.max),
        "shape_error_rms_m": _stat(shape, _rms),
    }


def formation_metrics(rec: Recording, fe: FormationErrors) -> dict[str, Any]:
    """The ``formation`` object: keeping phase (its start ``keeping_from_s`` said), ``whole_run`` and
    ``per_follower`` (keeping phase)."""
    k0 = first_step(rec, rec.info.keeping_from_s)
    d, s = fe.distance_error_m[k0:], fe.shape_error_m[k0:]
    out: dict[str, Any] = {"keeping_from_s": float(rec.info.keeping_from_s), **_error_stats(d, s)}
    out["whole_run"] = _error_stats(fe.distance_error_m, fe.shape_error_m)
    out["per_follower"] = {str(f): _error_stats(d[:, i], s[:, i]) for i, f in enumerate(fe.followers)}
    return out


def _int_stats(values: np.ndarray, center: str, fn: Any) -> dict[str, Any]:
    v = _finite(values)
    if not v.size:
        return {"min": None, center: None, "max": None}
    return {"min": int(v.min()), center: float(fn(v)), "max": int(v.max())}


def _mean_max(values: np.ndarray, cast: type = float) -> dict[str, Any]:
    return {"mean": _stat(values, np.mean), "max": _stat(values, np.max, cast)}


def _last(values: np.ndarray) -> int:
    v = _finite(values)
    return int(v[-1]) if v.size else 0


def agent_metrics(rec: Recording, vid: int) -> dict[str, Any]:
    """One agent's entry of ``per_agent``."""
    n, v = rec.steps_recorded, rec.index(vid)
    tel = {name: arr[:n, v] for name, arr in rec.telemetry.items()}
    solves = np.flatnonzero(rec.triggered[:n, v] & rec.telemetry_seen[:n, v])
    reasons = Counter(str(r) for r in rec.reasons[:n, v][solves])
    ages = tel["plan_age_max"][solves]
    used = ages >= 0
    padding = tel["padding_fraction"][solves]
    return {
        "solves": int(solves.size),
        "broadcasts": int(np.sum(tel["broadcast_bytes"] > 0)),
        "bytes_sent": int(np.nansum(tel["broadcast_bytes"])),
        "solver_failures": int(np.nansum(tel["solver_failed"])),
        "solver_fallbacks": rec.counter("agent", vid, "solver_fallbacks"),
        "budget_stops": rec.counter("agent", vid, "budget_stops"),
        "deadline_misses": rec.counter("agent", vid, "deadline_misses")
        + rec.counter("plant", 0, f"deadline_misses/{vid}"),
        "failsafe_steps": rec.counter("plant", 0, f"failsafe_steps/{vid}"),
        "consistency_slack_used": int(np.nansum(tel["consistency_slack"])),
        "terminal_violations": int(np.nansum(tel["terminal_violation"])),
        "rejected": max(_last(tel["rejected"]), rec.counter("agent", vid, "rejected")),
        "discarded": max(_last(tel["discarded"]), rec.counter("agent", vid, "discarded")),
        "trigger_reasons": {**dict.fromkeys(REASONS, 0), **dict(sorted(reasons.items()))},
        "mode_steps": {m: int(np.sum(rec.modes[:n, v] == m)) for m in MODES},
        "inter_event_steps": _int_stats(np.diff(solves), "median", np.median),
        "plan_age_steps": {"mean": _stat(tel["plan_age_mean"][solves][used], np.mean),
                           "max": _stat(ages[used], np.max, int)},
        "reference_padding_fraction": _mean_max(padding),
        "stale_solves": int(np.sum(padding > 0.5)),
    }


def totals(per_agent: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The per-agent counts summed (trigger reasons too)."""
    out: dict[str, Any] = {name: sum(a[name] for a in per_agent.values()) for name in COUNTS}
    reasons: Counter[str] = Counter()
    for a in per_agent.values():
        reasons.update(a["trigger_reasons"])
    out["trigger_reasons"] = {**dict.fromkeys(REASONS, 0), **dict(reasons)}
    return out


def link_ages(rec: Recording, src: int, dst: int) -> np.ndarray:
    """Age of information (steps) of link src→dst at control steps 0..n−1; NaN before the first delivery."""
    n = rec.steps_recorded
    newest = np.full(n, -np.inf)
    for r in rec.links.values():
        if r.src == src and r.dst == dst and 0 <= r.delivered_step < n:
            newest[r.delivered_step] = max(newest[r.delivered_step], r.sent_step)
    newest = np.maximum.accumulate(newest)
    return np.where(np.isfinite(newest), np.arange(n) - newest, np.nan)


def network_metrics(rec: Recording, agents_total: dict[str, Any]) -> dict[str, Any]:
    """The ``network`` object."""
    info, n = rec.info, rec.steps_recorded
    records = rec.link_records()
    delays = np.array([r.delivered_step - r.sent_step for r in records if r.delivered_step >= 0], dtype=float)
    links = sorted(set(info.links) | {(r.src, r.dst) for r in records})
    aoi, silent = {}, {}
    for src, dst in links:
        name, ages = f"{src}->{dst}", link_ages(rec, src, dst)
        aoi[name] = _mean_max(ages, int)
        longest = aoi[name]["max"] * info.dt_s if aoi[name]["max"] is not None else n * info.dt_s
        if longest > info.neighbour_timeout_s + _EPS:
            silent[name] = longest
    others = ("network", "plant")
    in_flight = rec.counter("network", 0, "in_flight")
    return {
        "sent": len(records) + in_flight,
        "in_flight": in_flight,
        "delivered": int(delays.size),
        "dropped": len(records) - int(delays.size),
        "out_of_range": rec.counter("network", 0, "out_of_range"),  # plans a ranged safety link did not carry
        "rejected": agents_total["rejected"] + sum(rec.counter(r, 0, "rejected") for r in others),
        "discarded": agents_total["discarded"] + sum(rec.counter(r, 0, "discarded") for r in others),
        "delay_steps": _int_stats(delays, "mean", np.mean),
        "age_of_information_steps": aoi,
        "silent_links": silent,
    }


def pair_distances(rec: Recording) -> tuple[list[tuple[int, int]], np.ndarray, int]:
    """The vehicle pairs (ids), their distances (steps k0..n, pairs) (m) and k0, the first step of the window
    t ≥ separation_from_s."""
    n, k0 = rec.steps_recorded, first_step(rec, rec.info.separation_from_s)
    pos = rec.states[k0 : n + 1][:, :, list(POS)]
    ids = rec.info.vehicle_ids
    pairs = list(combinations(range(pos.shape[1]), 2))
    dist = np.stack([np.linalg.norm(pos[:, i] - pos[:, j], axis=1) for i, j in pairs], axis=1) \
        if pairs and len(pos) else np.zeros((len(pos), len(pairs)))
    return [(ids[i], ids[j]) for i, j in pairs], dist, k0


def _episodes(close: np.ndarray) -> int:
    """Runs of True along axis 0 (each pair's consecutive close steps count once), summed."""
    return int(close[0].sum() + (close[1:] & ~close[:-1]).sum()) if len(close) else 0


def separation_metrics(rec: Recording) -> tuple[float | None, int]:
    """``min_separation_m`` and ``near_misses`` (episodes) over t ≥ separation_from_s."""
    pairs, dist, _ = pair_distances(rec)
    if not pairs or not len(dist):
        return None, 0
    return _stat(dist, np.min), _episodes(dist < rec.info.collision_distance_m)


def safety_metrics(rec: Recording) -> dict[str, Any]:
    """The ``safety`` object (module docstring): per-pair closest approach, near misses and time within 2 ×
    the collision distance; the separation constraint's activity and slack; conflicts and braking."""
    info, n = rec.info, rec.steps_recorded
    pairs, dist, k0 = pair_distances(rec)
    finite = np.where(np.isfinite(dist), dist, np.inf)
    near = finite < 2 * info.collision_distance_m
    per_pair = {}
    for c, (a, b) in enumerate(pairs):
        k = int(np.argmin(finite[:, c])) if len(finite) else 0
        per_pair[f"{a}-{b}"] = {
            "closest_m": _stat(dist[:, c], np.min),
            "closest_at_s": (k0 + k) * info.dt_s if len(finite) and np.isfinite(finite[k, c]) else None,
            "near_misses": _episodes(finite[:, c:c + 1] < info.collision_distance_m),
            "within_2x_s": float(near[:, c].sum() * info.dt_s),
        }
    tel, seen = rec.telemetry, rec.telemetry_seen[:n]
    solved = rec.triggered[:n] & seen
    rows = np.nan_to_num(tel["separation_rows"][:n])
    with_rows = solved & (rows > 0)
    slack = np.nan_to_num(tel["separation_slack_m"][:n])
    return {
        "per_pair": per_pair,
        "within_2x_s": float(near.any(axis=1).sum() * info.dt_s) if pairs else 0.0,
        "constraint": {
            "solves": int(with_rows.sum()),
            "rows": int(rows[with_rows].sum()),
            "active_rows": int(np.nan_to_num(tel["separation_active"][:n])[with_rows].sum()),
            "slack_solves": int((with_rows & (slack > 0)).sum()),
            "slack_max_m": float(slack[with_rows].max(initial=0.0)),
            "margin_capped_solves": int((with_rows & (np.nan_to_num(tel["margin_capped"][:n]) > 0)).sum()),
        },
        "conflict_steps": int((seen & (np.nan_to_num(tel["conflict_m"][:n], nan=-1.0) >= 0)).sum()),
        "braking_steps": int((rec.modes[:n] == "braking").sum()),
    }


def _p95(v: np.ndarray) -> float:
    return float(np.percentile(v, 95))


def timing_metrics(rec: Recording) -> dict[str, Any]:
    """The ``timing`` object: the runner's wall-clock figures and the agents' solve times."""
    n = rec.steps_recorded
    solve_ms = {}
    for vid in rec.info.vehicle_ids:
        v = rec.index(vid)
        ms = rec.telemetry["solve_ms"][:n, v][rec.triggered[:n, v] & rec.telemetry_seen[:n, v]]
        solve_ms[str(vid)] = {"median": _stat(ms, np.median), "p95": _stat(ms, _p95),
                              "max": _stat(ms, np.max)}
    plain = {k: (float(v) if isinstance(v, (int, float, np.number)) else v) for k, v in rec.timing.items()}
    return {"wall_s": plain.get("wall_s"), "startup_s": plain.get("startup_s"), "solve_ms": solve_ms,
            "transport_ms_per_step": plain.get("transport_ms_per_step")}


def nan_count(rec: Recording) -> int:
    """Non-finite (or missing) values among states 0..n and thrusts and references 0..n−1."""
    n = rec.steps_recorded
    arrays = (rec.states[: n + 1], rec.thrust[:n], rec.reference[:n])
    return int(sum(np.sum(~np.isfinite(a)) for a in arrays))


def estimation_metrics(rec: Recording) -> dict[str, Any] | None:
    """How far what the agents measured was from the truth (the PX4 plant: PX4's EKF against the plant's state),
    per vehicle and over all: position error ‖p̂ − p‖ (rms, max), velocity error (rms), |ψ̂ − ψ| (max, deg);
    None where the agents measured the truth."""
    n = rec.steps_recorded
    est, true = rec.measured[:n + 1], rec.states[:n + 1]
    seen = np.isfinite(est).all(axis=2) & np.isfinite(true).all(axis=2)
    if not seen.any():
        return None

    def one(mask: np.ndarray) -> dict[str, float]:
        dp = np.linalg.norm(est[..., [0, 2, 4]] - true[..., [0, 2, 4]], axis=2)[mask]
        dv = np.linalg.norm(est[..., [1, 3, 5]] - true[..., [1, 3, 5]], axis=2)[mask]
        dyaw = np.degrees(np.abs(est[..., 10] - true[..., 10]))[mask]
        return {"position_error_rms_m": float(np.sqrt(np.mean(dp ** 2))), "position_error_max_m": float(dp.max()),
                "velocity_error_rms_mps": float(np.sqrt(np.mean(dv ** 2))), "yaw_error_max_deg": float(dyaw.max())}

    per = {str(vid): one(seen & (np.arange(seen.shape[1]) == j)) for j, vid in enumerate(rec.info.vehicle_ids)
           if seen[:, j].any()}
    return {**one(seen), "per_vehicle": per}


def compute_metrics(rec: Recording) -> dict[str, Any]:
    """The ``metrics.json`` object (docs/processes.md; see the module docstring for the conventions)."""
    info, n = rec.info, rec.steps_recorded
    fe = formation_errors(rec)
    per_agent = {str(vid): agent_metrics(rec, vid) for vid in info.vehicle_ids}
    total = totals(per_agent)
    min_sep, near = separation_metrics(rec)
    thrust = rec.thrust[:n][rec.telemetry_seen[:n]]
    keeping = _finite(np.abs(fe.distance_error_m[first_step(rec, info.keeping_from_s) :]))
    return {
        "duration_s": n * info.dt_s,
        "steps": n,
        "controller": info.controller,
        "formation": formation_metrics(rec, fe),
        "per_agent": per_agent,
        "totals": total,
        "network": network_metrics(rec, total),
        "min_separation_m": min_sep,
        "near_misses": near,
        "thrust_bound_violations": int(
            np.sum((thrust < info.thrust_min_n - 1e-6) | (thrust > info.thrust_max_n + 1e-6))
        ),
        "nan_count": nan_count(rec),
        "safety": safety_metrics(rec),
        "diverged": bool(keeping.size and keeping.max() > info.divergence_m),
        "faults": {"restarts": [{**r, "recovered_after_steps": recovery_steps(fe, r["died_step"], info)}
                                for r in rec.restarts]},
        "timing": timing_metrics(rec),
    } | ({"estimation": est} if (est := estimation_metrics(rec)) is not None else {})


RECOVERY_HOLD_S = 2.0  # how long the formation must stay in the band to count as recovered


def recovery_steps(fe: FormationErrors, from_step: int, info: Any) -> int | None:
    """Steps from ``from_step`` until every follower's |distance error| is within ``info.recovery_band_m`` and
    stays there for ``RECOVERY_HOLD_S`` (None: not within the recording)."""
    hold = max(1, round(RECOVERY_HOLD_S / info.dt_s))
    inside = np.all(np.abs(fe.distance_error_m) <= info.recovery_band_m, axis=1)
    for k in range(from_step, len(inside) - hold + 1):
        if inside[k:k + hold].all():
            return k - from_step
    return None
