"""The consensus baseline: second-order consensus formation control with no optimisation (Ren & Beard).

Each follower i steers towards every in-neighbour j's last broadcast position plus the offset between them in the
formation frame, with velocity damping towards j's broadcast velocity:

    a_i = 1/|N_i| Σ_j [ â_j + kp (p_j + R (e_i − e_j) − p_i) + kv (v_j + Ṙ (e_i − e_j) − v_i) ]

(p_j, v_j: j's broadcast position and velocity, carried forward to the present step with â_j over the age of the
broadcast, so that the delay is bridged; â_j: the change of j's broadcast velocity between its last two
broadcasts, the feed-forward term of Ren & Beard's law for a moving formation, from what j sends (position and
velocity only); R: the formation frame of the
leader's predefined path, which every agent knows). The leader tracks the predefined path with the same PD and
the path's acceleration as feed-forward. The desired acceleration goes to
the hierarchical PD attitude/thrust controller (:mod:`controllers.attitude`). Every ``broadcast_every_steps``
steps it broadcasts its position and velocity as a plan of ``plan_steps`` samples, over the same emulated network
as EDMPC's plans. It is the baseline that shows what the MPC buys; its gains are the scenario's
(``[controllers.consensus.params]``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from agents.reference import path_frames
from common.config import check
from controllers.api import Account, Broadcast, Context, Controller, Output, Plan
from controllers.attitude import AttitudeGains, thrusts_for_acceleration
from controllers.formation import FRAME_MIN_SPEED_MPS, leader_reference
from plant.model import NX, POS, VEL


@dataclass(frozen=True)
class ConsensusParams:
    """Gains of the consensus law and its broadcast.

    Attributes:
        kp: position gain (1/s²).
        kv: velocity damping (1/s).
        max_accel_mps2: the largest horizontal acceleration asked for (m/s²).
        broadcast_every_steps: broadcast position and velocity every this many steps.
        plan_steps: samples in a broadcast (constant-velocity extrapolation): it should cover the longest delay
            plus the broadcast interval, or receivers hold its last sample.
        attitude: the attitude loop's gains.
    """

    kp: float = 1.0
    kv: float = 1.8
    max_accel_mps2: float = 4.0
    broadcast_every_steps: int = 1
    plan_steps: int = 20
    attitude: AttitudeGains = field(default_factory=AttitudeGains)

    def __post_init__(self) -> None:
        check(self.kp > 0, "kp", f"must be positive, got {self.kp}")
        check(self.kv >= 0, "kv", f"must be >= 0, got {self.kv}")
        check(self.max_accel_mps2 > 0, "max_accel_mps2", f"must be positive, got {self.max_accel_mps2}")
        check(self.broadcast_every_steps >= 1, "broadcast_every_steps",
              f"must be >= 1, got {self.broadcast_every_steps}")
        check(self.plan_steps >= 1, "plan_steps", f"must be >= 1, got {self.plan_steps}")


def _extrapolate(pos: np.ndarray, vel: np.ndarray, n: int, dt_s: float) -> np.ndarray:
    """(n, 12) states at constant velocity from (pos, vel), level and not rotating."""
    out = np.zeros((n, NX))
    ahead = np.arange(n)[:, None] * dt_s
    out[:, list(POS)] = pos + ahead * vel
    out[:, list(VEL)] = vel
    return out


class Consensus(Controller):
    """Second-order consensus towards the in-neighbours' broadcasts, on a PD attitude/thrust controller."""

    Params = ConsensusParams

    def __init__(self, ctx: Context) -> None:
        """Build from the context; ``ctx.params`` are :class:`ConsensusParams`."""
        super().__init__(ctx)
        self.offset = np.asarray(ctx.offset_m, dtype=float)
        self._offsets = {n.id: np.asarray(n.offset_m, dtype=float) for n in ctx.in_neighbours}
        self._hold = np.asarray(ctx.initial_state, dtype=float)[list(POS)]
        self._accel: dict[int, np.ndarray] = {}  # â_j: from j's last two broadcasts

    def receive(self, plan: Plan) -> None:
        """Keep the newest plan of j and estimate j's acceleration from the velocity change since its previous."""
        prev = self.plans.get(plan.sender)
        if prev is not None and plan.k > prev.k:
            dv = plan.states[0, list(VEL)] - prev.states[0, list(VEL)]
            self._accel[plan.sender] = dv / ((plan.k - prev.k) * self.ctx.dt_s)
        super().receive(plan)

    def _target(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]] | None:
        """Desired position, velocity and feed-forward acceleration at step k, and the ages of the plans used
        (None: a follower still waiting for a first plan of every in-neighbour)."""
        ctx = self.ctx
        if ctx.is_leader:
            pos, vel, acc, _ = leader_reference(ctx.leader_path, k * ctx.dt_s)
            return pos, vel, acc, []
        if any(n.id not in self.plans for n in ctx.in_neighbours):
            return None
        frames = path_frames(np.array([k, k + 1]), ctx.dt_s, ctx.leader_path, FRAME_MIN_SPEED_MPS)
        pos, vel, acc, ages = np.zeros(3), np.zeros(3), np.zeros(3), []
        for n in ctx.in_neighbours:
            plan = self.plans[n.id]
            a_j = self._accel.get(n.id, np.zeros(3))
            age = (k - plan.k) * ctx.dt_s  # j's state now, from what it sent then (its delay bridged)
            rel = self.offset - self._offsets[n.id]
            pos += plan.states[0, list(POS)] + plan.states[0, list(VEL)] * age + 0.5 * a_j * age**2 + frames[0] @ rel
            vel += plan.states[0, list(VEL)] + a_j * age + (frames[1] - frames[0]) @ rel / ctx.dt_s
            acc += a_j
            ages.append(k - plan.k)
        m = len(ctx.in_neighbours)
        return pos / m, vel / m, acc / m, ages

    def step(self, k: int, state: np.ndarray) -> Output:
        """The consensus law's acceleration at step k, as motor thrusts; a broadcast every few steps."""
        t0 = time.perf_counter()
        p = self.params
        pos, vel = state[list(POS)], state[list(VEL)]
        target = self._target(k)
        if target is None:  # start-up rule, as EDMPC's: hold the start position until every first plan has come
            goal_pos, goal_vel, ff, ages = self._hold, np.zeros(3), np.zeros(3), []
        else:
            goal_pos, goal_vel, ff, ages = target
        accel = ff + p.kp * (goal_pos - pos) + p.kv * (goal_vel - vel)
        horizontal = float(np.hypot(accel[0], accel[1]))
        if horizontal > p.max_accel_mps2:
            accel[:2] *= p.max_accel_mps2 / horizontal
        thrust = thrusts_for_acceleration(state, accel, self.ctx.airframe, p.attitude)
        broadcast = None
        if self.ctx.out_neighbours and k % p.broadcast_every_steps == 0:
            states = _extrapolate(pos, vel, p.plan_steps, self.ctx.dt_s)
            frames = path_frames(np.arange(k, k + p.plan_steps), self.ctx.dt_s, self.ctx.leader_path,
                                 FRAME_MIN_SPEED_MPS)
            broadcast = Broadcast(states, frames)
        reference = np.zeros(NX)
        reference[list(POS)], reference[list(VEL)] = goal_pos, goal_vel
        account = Account(solve_ms=(time.perf_counter() - t0) * 1e3, reference=reference,
                          plan_age_max=max(ages) if ages else -1,
                          plan_age_mean=float(np.mean(ages)) if ages else -1.0)
        return Output(thrust=thrust, broadcast=broadcast,
                      prediction=_extrapolate(goal_pos, goal_vel, p.plan_steps, self.ctx.dt_s), account=account)
