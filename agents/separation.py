"""Separation from the other agents' held plans (issue 20, docs/safety.md): the OCP's extra rows, their
parameters, the conflict test and the braking manoeuvre of the last line of defence.

Pure functions and one small class; no transport. The OCP (``agents/ocp.py``) calls :class:`SeparationRows` to
add, at the stages s = 1 … S, one slack σ_s ≥ 0 (a control of stage s, penalised exactly, L1) and one row per
slot j:

    n_js · (p(s) − q_j(s)) − r_j(s) + σ_s ≥ 0,

linear in the decision variables, so the OCP stays a QP per SQP iteration. n_js is the unit vector from q_j(s),
agent j's held plan, to the own warm start at s: the half-plane is tangent to the ball ‖p − q_j(s)‖ < r_j(s) at
the point nearest the warm start, and lies outside it, so n·(p − q) ≥ r implies ‖p − q‖ ≥ r whatever the
linearisation point (conservative, never optimistic). An unused slot has n = 0, r = 0: the row reads σ_s ≥ 0.

r_j grows with what the agent measured of the tracking (:class:`TrackingErrors`): the separation holds between
plans, and the vehicles fly off their plans (on PX4 by 0.16–0.26 m, docs/safety.md).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.config import DefenceConfig, SensingConfig, SeparationConfig
from agents.reference import Plan
from plant.model import POS, VEL

ROW = 7  # parameters per slot and stage: n (3), q (3), r (1)


class SeparationRows:
    """The symbolic part: a parameter block and the rows of each constrained stage (``_build`` asks)."""

    def __init__(self, cfg: SeparationConfig) -> None:
        self.cfg = cfg
        self.params = ca.SX.sym("separation", ROW * cfg.slots * cfg.steps)

    def covers(self, k: int) -> bool:
        """Whether stage k carries separation rows (1 ≤ k ≤ steps)."""
        return 1 <= k <= self.cfg.steps

    def rows(self, k: int, position: ca.SX, slack: ca.SX) -> ca.SX:
        """The rows of stage k, each ≥ 0: n·(p − q) − r + σ_k, one per slot."""
        out = []
        for j in range(self.cfg.slots):
            b = ROW * ((k - 1) * self.cfg.slots + j)
            n, q, r = self.params[b:b + 3], self.params[b + 3:b + 6], self.params[b + 6]
            out.append(ca.dot(n, position - q) - r + slack)
        return ca.vertcat(*out)


@dataclass(frozen=True)
class Obstacle:
    """Another agent's held plan on the constrained steps, as the separation rows see it.

    Attributes:
        sender: its vehicle id.
        positions: (S, 3) its plan's positions at steps k+1 … k+S (m); past the plan's end its last sample.
        radius_m: (S,) r_j(s), the distance to keep from those positions (m).
        capped: whether the margin needed more than ``max_margin_m`` at some stage (the guarantee is void).
    """

    sender: int
    positions: np.ndarray
    radius_m: np.ndarray
    capped: bool


class TrackingErrors:
    """How far each vehicle flew from the plan it was kept clear by, measured by this agent over the last
    ``window_steps`` (``SeparationConfig.tracking_window_steps``).

    The own error is measured at every step, ‖p̄_i(k) − p*_i(k)‖ against the own plan in force. Another agent's
    is measured when its new plan arrives: the plan starts at j's measured state, ξ_j(t_k') = ξ̄_j(t_k'), and
    the plan held until then predicted ξ*_j(t_k'); the distance of their positions is how far j was from the
    plan this agent kept clear of (no wire change: every plan carries it). In the sim plant they stay below
    3 cm without a disturbance (2.3 cm at most on paper, measured); on PX4 they reach 0.16–0.26 m.
    """

    def __init__(self, window_steps: int) -> None:
        self.window_steps = window_steps
        self._seen: dict[int, deque[tuple[int, float]]] = {}

    def observe(self, vehicle: int, k: int, error_m: float) -> None:
        """An error of ``vehicle`` measured at step k (m)."""
        seen = self._seen.setdefault(vehicle, deque())
        seen.append((k, error_m))
        self._forget(seen, k)

    def observe_plan(self, held: Plan | None, new: Plan) -> None:
        """A new plan of another agent against the one held from it: the error at the new plan's start, where
        the held plan is the one j flew (the broadcast just before, ``seq`` − 1: after a lost one, the gap is
        the plan's age, which the age term covers) and the start falls within its genuine prediction (its
        padding is no plan that j flew)."""
        if held is not None and new.seq == held.seq + 1 and held.k <= new.k <= held.genuine_until():
            predicted = held.states[new.k - held.k, list(POS)]
            self.observe(new.sender, new.k, float(np.linalg.norm(new.states[0, list(POS)] - predicted)))

    def largest(self, vehicle: int, k: int) -> float:
        """The largest error of ``vehicle`` measured in the window ending at step k (m; 0 if none)."""
        seen = self._seen.get(vehicle)
        if not seen:
            return 0.0
        self._forget(seen, k)
        return max((e for _, e in seen), default=0.0)

    def _forget(self, seen: deque[tuple[int, float]], k: int) -> None:
        while seen and seen[0][0] <= k - self.window_steps:
            seen.popleft()


def deviation_shift(dp: np.ndarray, dv: np.ndarray, s: np.ndarray, carried_steps: int, dt_s: float) -> np.ndarray:
    """(len(s), 3): where a vehicle found Δp, Δv off a plan at step k will be off it at k + s: Δp + Δv min(s,
    ``carried_steps``) Δt. The velocity deviation is carried on for a few steps only: the vehicle's controller
    corrects it once it re-plans."""
    return dp + np.outer(np.minimum(s, carried_steps) * dt_s, dv)


def deviated(cfg: SeparationConfig, own: np.ndarray, state: np.ndarray, dt_s: float) -> np.ndarray:
    """The linearisation points of a solve with ``own_deviation``: the own warm start's positions at stages
    1 … S moved by where the vehicle is off the warm start now (:func:`deviation_shift`; ``own`` (S + 1, 12)
    from stage 0, ``state`` the measured ξ̄(k)). The warm start is the stored plan shifted (11): it starts where
    the plan said the vehicle would be, not where a gust has pushed it, so without this a pushed vehicle sees
    its conflict one solve late. The rows stay conservative about any point (module docstring)."""
    dp = state[list(POS)] - own[0, list(POS)]
    dv = state[list(VEL)] - own[0, list(VEL)]
    s = np.arange(1, cfg.steps + 1)
    return own[1:cfg.steps + 1][:, list(POS)] + deviation_shift(dp, dv, s, cfg.own_deviation_steps, dt_s)


def sensed_plan(cfg: SensingConfig, plan: Plan, k: int, sensed: np.ndarray, dt_s: float, ahead_steps: int) -> Plan:
    """``plan`` (another agent's, held) corrected by its vehicle's sensed state ξ̄_j(k) (:class:`SensingConfig`):
    from step k on, its positions move by Δp + Δv min(s, ``extrapolate_steps``) Δt at step k + s and its
    velocities by Δv while s < ``extrapolate_steps``, Δp, Δv the sensed position and velocity minus the plan's
    at k. It covers at least steps k … k + ``ahead_steps`` (past the plan's end, its last sample corrected).
    Its step, seq and genuine part are the plan's: the age term still counts how old its intent is."""
    i0 = k - plan.k
    if i0 < 0:
        return plan
    idx = plan.indices(np.arange(plan.k, plan.k + max(len(plan.states), i0 + ahead_steps + 1)))
    states = plan.states[idx].copy()
    dp = sensed[list(POS)] - states[i0, list(POS)]
    dv = sensed[list(VEL)] - states[i0, list(VEL)]
    s = np.arange(len(states) - i0)
    states[i0:, list(POS)] += deviation_shift(dp, dv, s, cfg.extrapolate_steps, dt_s)
    states[i0:, list(VEL)] += np.outer(s < cfg.extrapolate_steps, dv)
    return dataclasses.replace(plan, states=states, frames=plan.frames[idx])


def radius(cfg: SeparationConfig, age_steps: int, dt_s: float, consistency_m: float | None,
           tracking_m: float = 0.0) -> tuple[np.ndarray, bool]:
    """r_j(s), s = 1 … S, for a plan ``age_steps`` old: distance + min(cap, margin + min(Δ_j, g (a + s) Δt))
    + min(tracking cap, max(0, e_i + e_j − margin)), ``tracking_m`` = e_i + e_j the measured tracking errors
    (the fixed margin covers them up to its size: in the sim plant they stay below 3 cm); and whether a cap cut
    it (SeparationConfig)."""
    s = np.arange(1, cfg.steps + 1)
    drift = cfg.age_growth_mps * (age_steps + s) * dt_s
    if consistency_m is not None:
        drift = np.minimum(drift, consistency_m)  # (10) bounds how far j's new plans move from its broadcast
    margin = cfg.margin_m + drift
    beyond = max(0.0, tracking_m - cfg.margin_m)
    tracking = min(beyond, cfg.max_tracking_m)
    capped = bool(np.any(margin > cfg.max_margin_m)) or beyond > cfg.max_tracking_m
    return cfg.distance_m + np.minimum(margin, cfg.max_margin_m) + tracking, capped


def obstacles(cfg: SeparationConfig, k: int, plans: list[Plan], own: np.ndarray, dt_s: float,
              consistency_m: float | None, tracking: dict[int, float] | None = None) -> list[Obstacle]:
    """The held plans to keep clear of at a solve at step k, nearest first, at most ``slots``.

    Args:
        plans: the other agents' newest held plans.
        own: (S, 3) the own warm start's positions at steps k+1 … k+S (the linearisation points).
        consistency_m: Δ_j of the senders (None: they impose no (10)).
        tracking: per sender, e_i + e_j, the measured tracking errors (m; None or absent: 0); :func:`radius`
            adds what exceeds ``margin_m``.
    """
    steps = np.arange(k + 1, k + cfg.steps + 1)
    found = []
    for plan in plans:
        q = plan.sample(steps)[0][:, list(POS)]
        gap = float(np.min(np.linalg.norm(own - q, axis=1)))
        if gap <= cfg.radius_m:
            extra = (tracking or {}).get(plan.sender, 0.0)
            r, capped = radius(cfg, k - plan.k, dt_s, consistency_m, extra)
            found.append((gap, Obstacle(plan.sender, q, r, capped)))
    found.sort(key=lambda item: (item[0], item[1].sender))
    return [o for _, o in found[: cfg.slots]]


def parameters(cfg: SeparationConfig, own: np.ndarray, obs: list[Obstacle], own_id: int = 0) -> np.ndarray:
    """The parameter block of :class:`SeparationRows` (stage-major, then slot) for the obstacles.

    The normal is the unit vector from q_j(s) to the own warm start at s; where the two coincide (closer than
    1 mm) it is the horizontal x axis (any unit vector keeps the half-plane inside the ball's outside). Where
    the warm start would collide (closer than ``distance_m``: an escape, not the margin's upkeep, which calm
    flight grazes; tilted there, the paper formation staggered by 0.1 m in height), the normal is tilted by
    ``vertical_tilt`` × ẑ, upwards for the higher id of the pair and downwards for the lower (``own_id``
    against the obstacle's sender), so that the two escape apart vertically too: collective thrust moves a
    quadrotor at once, a sideways escape waits for the attitude to turn.
    """
    block = np.zeros((cfg.steps, cfg.slots, ROW))
    for j, o in enumerate(obs[: cfg.slots]):
        d = own - o.positions
        norm = np.linalg.norm(d, axis=1)
        n = np.where(norm[:, None] > 1e-3, d / np.maximum(norm, 1e-3)[:, None], np.array([1.0, 0.0, 0.0]))
        if cfg.vertical_tilt > 0:
            inside = norm < cfg.distance_m
            up = cfg.vertical_tilt * (1.0 if own_id > o.sender else -1.0)
            tilted = n + np.array([0.0, 0.0, up])
            n = np.where(inside[:, None], tilted / np.linalg.norm(tilted, axis=1)[:, None], n)
        block[:, j, 0:3] = n
        block[:, j, 3:6] = o.positions
        block[:, j, 6] = o.radius_m
    return block.ravel()


@dataclass(frozen=True)
class SeparationReport:
    """What the separation rows did in one solve.

    Attributes:
        rows: the rows in use (slots filled × stages).
        active: rows that bind (within 1 mm of their bound, or relaxed by their slack).
        slack_m: the largest slack σ_s used (m; 0 when every row held).
        capped: an obstacle's margin was capped (``SeparationConfig.max_margin_m``).
    """

    rows: int = 0
    active: int = 0
    slack_m: float = 0.0
    capped: bool = False


def report(cfg: SeparationConfig, block: np.ndarray, positions: np.ndarray, slacks: np.ndarray,
           obs: list[Obstacle], tol: float) -> SeparationReport:
    """The account of a solve: ``positions`` (S, 3) at stages 1 … S, ``slacks`` (S,) σ_s."""
    b = block.reshape(cfg.steps, cfg.slots, ROW)[:, : len(obs)]
    value = np.einsum("sjc,sjc->sj", b[:, :, 0:3], positions[:, None, :] - b[:, :, 3:6]) - b[:, :, 6]
    used = float(np.max(slacks, initial=0.0))
    return SeparationReport(rows=int(value.size), active=int(np.sum(value <= 1e-3)),
                            slack_m=used if used > tol else 0.0, capped=any(o.capped for o in obs))


@dataclass(frozen=True)
class Conflict:
    """A predicted conflict between the own plan and a held plan.

    Attributes:
        sender: the other agent. step: the absolute step of the closest approach. distance_m: its distance (m).
        position: (3,) the other agent's predicted position now, at step k (m).
        velocity: (3,) the other agent's predicted velocity now (m/s).
    """

    sender: int
    step: int
    distance_m: float
    position: np.ndarray
    velocity: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))


def predicted_conflict(cfg: DefenceConfig, k: int, own: np.ndarray, plans: list[Plan]) -> Conflict | None:
    """The closest predicted approach below ``distance_m`` on steps k … k + lookahead between the own predicted
    positions ``own`` ((m, 3) from step k on; only the first lookahead + 1 are used) and the held plans, or None."""
    m = min(len(own), cfg.lookahead_steps + 1)
    if m == 0:
        return None
    steps = np.arange(k, k + m)
    worst: Conflict | None = None
    for plan in plans:
        states = plan.sample(steps)[0]
        q = states[:, list(POS)]
        d = np.linalg.norm(own[:m] - q, axis=1)
        i = int(np.argmin(d))
        if d[i] < cfg.distance_m and (worst is None or d[i] < worst.distance_m):
            worst = Conflict(plan.sender, int(steps[i]), float(d[i]), q[0].copy(), states[0, list(VEL)].copy())
    return worst


def braking_acceleration(cfg: DefenceConfig, state: np.ndarray, conflict: Conflict,
                         disturbance_mps2: np.ndarray | None = None) -> np.ndarray:
    """The braking manoeuvre's acceleration (m/s², 3), along n, the unit vector from the conflicting agent's
    predicted position now to the own position: ``away_accel_mps2`` plus ``brake_gain`` × the closing speed
    c = −(v − v_j)·n where positive (the approach is braked, the motion across it is kept: a vehicle that
    flees ahead of the other keeps fleeing), minus the disturbance's acceleration seen over the last step (None:
    none), clipped to ``max_accel_mps2``."""
    away = state[list(POS)] - conflict.position
    norm = float(np.linalg.norm(away))
    direction = away / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])
    closing = max(0.0, -float((state[list(VEL)] - conflict.velocity) @ direction))
    a = (cfg.away_accel_mps2 + cfg.brake_gain * closing) * direction
    if disturbance_mps2 is not None:
        a = a - disturbance_mps2
    size = float(np.linalg.norm(a))
    return a * (cfg.max_accel_mps2 / size) if size > cfg.max_accel_mps2 else a
