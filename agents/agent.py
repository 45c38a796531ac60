"""EDMPC: Algorithm 1 of the paper, one step at a time, as a :class:`controllers.Controller` (no transport).

EDMPC, periodic DMPC and the decoupled control are this one class under different settings (docs/method.md):
DMPC triggers every step and drops the consistency constraint; the decoupled control takes its reference from
the preloaded path and broadcasts nothing. Beyond the paper (issue 20, ``edmpc-safe``): the OCP keeps clear of
every held plan of another agent (in-neighbours and the safety graph's), and the last line of defence solves at
once on a predicted conflict and brakes while the solve leaves one (``agents/separation.py``). The agent node
(``agents/node.py``) numbers and sends its broadcasts and its control.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from agents import separation
from agents.config import AgentConfig
from agents.ocp import LocalOcp, OcpSolution
from agents.reference import (
    Mode,
    NeighbourStore,
    Plan,
    Reference,
    formation_reference,
    frames_along,
    neighbour_mode,
    pad_plan,
    path_frames,
    path_reference,
)
from agents.trigger import EventTrigger, Reason, TriggerDecision
from controllers.api import Account, Broadcast, Controller, Output
from controllers.attitude import thrusts_for_acceleration
from controllers.loader import context_of
from plant.model import NU, POS, RATES, VEL, rk4_step

log = logging.getLogger(__name__)


@dataclass
class _StoredPlan:
    """The optimal solution in force: applied open loop between triggers (Algorithm 1, line 15)."""

    k: int
    states: np.ndarray  # (N+1, 12)
    thrusts: np.ndarray  # (N, 4)
    reference: np.ndarray  # (N+1, 12)

    def predicted(self, k: int) -> np.ndarray | None:
        j = k - self.k
        return self.states[j] if 0 <= j < len(self.states) else None

    def thrust(self, k: int, hover: np.ndarray) -> np.ndarray:
        # Past the horizon the shifted plan (11) has no input: hold hover thrust.
        j = k - self.k
        return self.thrusts[j] if 0 <= j < len(self.thrusts) else hover

    def ahead(self, k: int) -> np.ndarray:
        """The predicted states of steps k, k+1, … still on the plan (none once it is used up)."""
        return self.states[max(k - self.k, 0):]

    def ref(self, k: int) -> np.ndarray:
        return self.reference[min(k - self.k, len(self.reference) - 1)]

    def shifted(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The warm start for a solve at k: the stored solution shifted by k − t_k, tail held."""
        j = k - self.k
        states = np.vstack([self.states[min(j, len(self.states) - 1) :], np.repeat(self.states[-1:], j, axis=0)])
        thrusts = np.vstack([self.thrusts[min(j, len(self.thrusts) - 1) :], np.repeat(self.thrusts[-1:], j, axis=0)])
        return states[: len(self.states)], thrusts[: len(self.thrusts)]


class Agent(Controller):
    """Agent i of the formation under EDMPC (or DMPC, or the decoupled control): trigger, solve K_i(t_k),
    broadcast, apply. Built from its whole typed slice: the context and its preset's MPC settings."""

    def __init__(self, cfg: AgentConfig, ocp: LocalOcp | None = None) -> None:
        """``ocp``: a local OCP already built for ``cfg`` (None: build it)."""
        super().__init__(context_of(cfg))
        self.cfg = cfg
        self.ocp = ocp or LocalOcp(cfg.ocp, cfg.airframe, cfg.dt_s, cfg.rk4_substeps)
        self.trigger = EventTrigger(cfg.trigger, cfg.horizon_s)
        self.store = NeighbourStore(tuple(n.id for n in cfg.in_neighbours))
        self.safety = NeighbourStore(cfg.safety_in)  # the safety graph's plans (issue 20), kept with their age
        self.hover = np.full(NU, cfg.airframe.hover_thrust_n)
        self.offset = np.array(cfg.offset_m)
        self._offsets = {n.id: np.array(n.offset_m) for n in cfg.in_neighbours}
        self._plan: _StoredPlan | None = None
        self._plan_seqs: tuple[int, ...] = ()  # seqs of the in-neighbour plans the stored plan's reference used
        self._applied: tuple[np.ndarray, np.ndarray] | None = None  # ξ̄(k−1) and F(k−1): the one-step error
        self._last_broadcast: Plan | None = None
        self._frame = np.eye(3)
        self._braking: separation.Conflict | None = None  # the conflict the braking manoeuvre flies from
        self._pushed: np.ndarray | None = None  # the disturbance's acceleration seen over the last step (m/s²)
        sc = cfg.ocp.separation
        # the tracking errors the separation margin grows by (None: no tracking term)
        self.tracking = separation.TrackingErrors(sc.tracking_window_steps) if sc and sc.tracking_window_steps else None

    @property
    def uses_broadcasts(self) -> bool:
        """Whether the reference comes from in-neighbour plans (followers of EDMPC and DMPC)."""
        return not self.cfg.is_leader and self.cfg.reference.source == "broadcast"

    def mode(self, k: int) -> Mode:
        """What the reference rests on at step k (:func:`agents.reference.neighbour_mode`)."""
        plans = [self.store.get(n.id) for n in self.cfg.in_neighbours] if self.uses_broadcasts else []
        return neighbour_mode(k, plans, round(self.cfg.silent_after_s / self.cfg.dt_s))

    def receive(self, plan: Plan) -> None:
        """A delivered in-neighbour or safety-graph plan (the node hands only plans newer than those held)."""
        store = self.safety if plan.sender in self.cfg.safety_in else self.store
        held = store.get(plan.sender)
        if store.offer(plan) and self.tracking is not None:
            self.tracking.observe_plan(held, plan)

    def _others(self, k: int) -> list[Plan]:
        """Every held plan of another agent at step k: the in-neighbours' and the safety graph's; with sensing,
        those of the vehicles sensed corrected by where they are (``separation.sensed_plan``)."""
        ids = [n.id for n in self.cfg.in_neighbours]
        held = [self.store.get(i) for i in ids] + [self.safety.get(i) for i in self.cfg.safety_in]
        plans = [p for p in held if p is not None]
        sc = self.cfg.sensing
        if sc is None:
            return plans
        ahead = max(self.cfg.ocp.separation.steps if self.cfg.ocp.separation else 0,
                    self.cfg.defence.lookahead_steps if self.cfg.defence else 0)
        return [separation.sensed_plan(sc, p, k, self.sensed[p.sender], self.cfg.dt_s, ahead)
                if p.sender in self.sensed else p for p in plans]

    def _conflict(self, k: int, states: np.ndarray | None) -> separation.Conflict | None:
        """The last line of defence's test: a predicted conflict between ``states`` (the own plan from k on)
        and a held plan (None without ``defence``)."""
        if self.cfg.defence is None or states is None or not len(states):
            return None
        return separation.predicted_conflict(self.cfg.defence, k, states[:, list(POS)], self._others(k))

    def _separation(self, k: int, state: np.ndarray, guess: tuple[np.ndarray, np.ndarray] | None
                    ) -> tuple[np.ndarray | None, list[separation.Obstacle]]:
        """The separation rows' parameters for a solve at k, linearised about the warm start (None: no rows)."""
        sc = self.cfg.ocp.separation
        if sc is None:
            return None, []
        own = (guess[0] if guess is not None else np.repeat(state[None, :], sc.steps + 1, axis=0))
        own_pos = (separation.deviated(sc, own, state, self.cfg.dt_s) if sc.own_deviation
                   else own[1:sc.steps + 1][:, list(POS)])
        others = self._others(k)
        tracking = None
        if self.tracking is not None:  # e_i + e_j: the plans are kept apart, the vehicles fly off them
            mine = self.tracking.largest(self.cfg.id, k)
            tracking = {p.sender: mine + self.tracking.largest(p.sender, k) for p in others}
        obs = separation.obstacles(sc, k, others, own_pos, self.cfg.dt_s, self.cfg.neighbour_consistency_m,
                                   tracking)
        return separation.parameters(sc, own_pos, obs, self.cfg.id), obs

    def _reference(self, steps: np.ndarray) -> Reference:
        cfg = self.cfg
        rc = cfg.reference
        if not self.uses_broadcasts:
            return path_reference(steps, cfg.dt_s, cfg.leader_path, self.offset, rc.frame_min_speed_mps)
        plans = [(self.store.get(n.id), self._offsets[n.id]) for n in cfg.in_neighbours]
        pf = path_frames(steps, cfg.dt_s, cfg.leader_path, rc.frame_min_speed_mps) if rc.frame == "path" else None
        return formation_reference(
            plans, self.offset, steps, cfg.dt_s, rc.frame, pf, rc.frame_min_speed_mps, self._frame  # type: ignore[arg-type]
        )

    def _one_step_error(self, k: int, state: np.ndarray) -> np.ndarray | None:
        """What the disturbance did over the last step (None at the first step): ξ̄(k) − f(ξ̄(k−1), F(k−1)) with
        the nominal model; with an autopilot flying the plan (``flown_by_autopilot``: F is not applied, PX4
        tracks the plan's states), how far the vehicle moved off the plan in force over the step,
        (ξ̄(k) − ξ*(k)) − (ξ̄(k−1) − ξ*(k−1)). Against f, the autopilot's own corrections would count as
        disturbance at every step: the measured level (20 × their median) then never fired, and the OCP was
        handed phantom gusts."""
        if self._applied is None:
            return None
        prev, thrust = self._applied
        cfg = self.cfg
        if not cfg.flown_by_autopilot:
            return state - rk4_step(prev, thrust, cfg.airframe, cfg.dt_s, cfg.rk4_substeps)
        plan = self._plan
        now, before = (plan.predicted(k), plan.predicted(k - 1)) if plan is not None else (None, None)
        if now is None or before is None:
            return None
        return (state - now) - (prev - before)

    def _initial_state(self, k: int, state: np.ndarray, plan: _StoredPlan | None) -> np.ndarray:
        """ξ_i(t_k) of K_i: the measured state; with ``initial_rates = "plan"`` its angular rates are those the
        plan in force predicts at k (none: the measured ones). An autopilot that flies the plan (PX4) turns the
        vehicle about eight times faster than the model's attitude dynamics: started from its measured rates, the
        model carried them on over the first samples, which are what PX4 flies next, so the plans overshot and
        the vehicles swung (docs/px4.md has the flights). The angles stay measured: they are the acceleration the
        vehicle has now, in the model as in PX4."""
        if self.cfg.initial_rates != "plan" or plan is None or (believed := plan.predicted(k)) is None:
            return state
        x0 = state.copy()
        x0[list(RATES)] = believed[list(RATES)]
        return x0

    def _neighbour_seqs(self) -> tuple[int, ...]:
        return tuple(self.store.get(n.id).seq for n in self.cfg.in_neighbours)  # type: ignore[union-attr]

    def _reference_shift(self, k: int, plan: _StoredPlan | None) -> float:
        """How far (m) the in-neighbour plans now held move the stored plan's reference on the steps it still
        covers (0 when none is newer than those it was built from)."""
        if plan is None or not self.uses_broadcasts or self._neighbour_seqs() == self._plan_seqs:
            return 0.0
        old = plan.reference[k - plan.k:]
        if not len(old):
            return 0.0
        new = self._reference(np.arange(k, k + len(old))).states
        return float(np.max(np.linalg.norm(new[:, list(POS)] - old[:, list(POS)], axis=1)))

    def _consistency(self, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of the own previous broadcast on the horizon, and where (10) applies."""
        mask = np.zeros(len(steps))
        if not self.cfg.consistency or self._last_broadcast is None:
            return np.zeros((len(steps), 3)), mask
        prev = self._last_broadcast
        states, _, is_pad = prev.sample(steps)
        if self.cfg.ocp.consistency_window == "overlap":
            mask[:] = ~is_pad  # only where the previous broadcast is a genuine prediction
        else:
            mask[:] = 1.0
        mask[0] = 0.0  # the initial state is measured, not decided
        return states[:, list(POS)], mask

    def _broadcast(self, k: int, sol: OcpSolution, ref: Reference) -> Plan:
        """The broadcast (5): the prediction, padded past t_k + T, with the formation frame of every sample."""
        cfg = self.cfg
        pad = cfg.broadcast.pad_steps
        steps = np.arange(k, k + len(sol.states) + pad)
        path_states = None
        if cfg.broadcast.padding == "path":
            path_states = path_reference(
                steps, cfg.dt_s, cfg.leader_path, self.offset, cfg.reference.frame_min_speed_mps
            ).states
        states = pad_plan(sol.states, pad, cfg.broadcast.padding, cfg.dt_s, path_states)
        if cfg.is_leader and cfg.reference.frame != "path":
            # The leader computes the formation frame from its own plan; followers relay it.
            frames = frames_along(states[:, list(VEL)], self._frame, cfg.reference.frame_min_speed_mps)
        elif self.uses_broadcasts and cfg.reference.frame == "broadcast":
            frames = self.store.get(cfg.in_neighbours[0].id).sample(steps)[1]  # type: ignore[union-attr]
        elif cfg.reference.frame == "path" or not self.uses_broadcasts:
            frames = path_frames(steps, cfg.dt_s, cfg.leader_path, cfg.reference.frame_min_speed_mps)
        else:
            frames = np.concatenate([ref.frames, np.repeat(ref.frames[-1:], pad, axis=0)])
        self._frame = frames[min(1, len(frames) - 1)]
        return Plan(self.cfg.id, 0, k, states, frames, len(sol.states))  # own copy; the node numbers the sent one

    def step(self, k: int, state: np.ndarray) -> Output:
        """Algorithm 1 at step k from the measured state ξ̄_i(k)."""
        cfg = self.cfg
        waiting = self.uses_broadcasts and not self.store.complete()
        plan = self._plan
        if waiting and plan is None:
            # Start-up rule: hold the start state until every in-neighbour's first plan has arrived.
            return self._output(k, state, None, None, 0.0, None, None)
        first: Reason = "first_plan" if self.uses_broadcasts else "initial"
        if self.tracking is not None and plan is not None and (flown := plan.predicted(k)) is not None:
            self.tracking.observe(cfg.id, k, float(np.linalg.norm(state[list(POS)] - flown[list(POS)])))
        measured = cfg.trigger.measured
        seen = self._one_step_error(k, state) if measured is not None else None
        if seen is not None:
            self.trigger.observe(float(np.linalg.norm(seen)))
            # the disturbance's acceleration over the last step, where it stands out: the braking law opposes it
            self._pushed = self.trigger.disturbance(seen)[list(VEL)] / cfg.dt_s
        shift = self._reference_shift(k, plan) if measured is not None and measured.neighbour_gain else 0.0
        decision = self.trigger.decide(
            k, state, plan.k if plan else None, plan.predicted(k) if plan else None, first, shift
        )
        defence = cfg.defence
        conflict = self._conflict(k, plan.ahead(k)) if plan is not None else None
        if decision.reason is None and defence is not None and (self._braking is not None or (
                conflict is not None and defence.conflict_trigger)):
            decision = TriggerDecision("conflict", decision.deviation)  # at once, past min_interval_steps
        if decision.reason is None:
            return self._output(k, state, None, None, decision.deviation, None, None, conflict=conflict)
        steps = np.arange(k, k + cfg.ocp.horizon_steps + 1)
        ref = self._reference(steps)
        prev_pos, mask = self._consistency(steps)
        guess = plan.shifted(k) if plan is not None else None
        disturbance = self.trigger.disturbance(seen) if seen is not None and cfg.ocp.disturbance_steps else None
        block, obs = self._separation(k, state, guess)
        sol = self.ocp.solve(self._initial_state(k, state, plan), ref.states, prev_pos, mask, guess, disturbance,
                             block)
        report = separation.SeparationReport()
        if block is not None and cfg.ocp.separation is not None:
            s = cfg.ocp.separation.steps
            report = separation.report(cfg.ocp.separation, block, sol.states[1:s + 1][:, list(POS)],
                                       sol.separation_slacks, obs, cfg.ocp.slack_tolerance)
        broadcast = None
        if sol.success:
            self._plan = _StoredPlan(k, sol.states, sol.thrusts, ref.states)
            self._plan_seqs = self._neighbour_seqs() if self.uses_broadcasts else ()
            self._last_broadcast = b = self._broadcast(k, sol, ref)
            listeners = cfg.out_neighbours or cfg.safety_out  # the safety graph hears it too (issue 20)
            broadcast = Broadcast(b.states, b.frames, b.genuine) if cfg.broadcast.enabled and listeners else None
        elif sol.over_budget:
            # A solve past its wall-clock budget runs the shifted previous plan (11), as a failed one does
            log.info("agent %d: solve at step %d stopped at its budget (%s); running the shifted plan", cfg.id, k,
                     sol.status)
        else:
            # A failed solve runs the shifted previous plan (11): counted (by the node, from the account), never raised.
            log.warning("agent %d: solve at step %d failed (%s); running the shifted plan", cfg.id, k, sol.status)
        # the last line of defence: a conflict the solve left (or a failed solve kept) is flown clear of by braking
        conflict = self._conflict(k, self._plan.ahead(k)) if self._plan is not None else None
        deferred = defence is not None and defence.defer_to_separation and block is not None and sol.success
        self._braking = conflict if defence is not None and defence.braking and not deferred else None
        return self._output(k, state, decision.reason, sol, decision.deviation, ref, broadcast, report, conflict)

    def _output(
        self,
        k: int,
        state: np.ndarray,
        reason: Reason | None,
        sol: OcpSolution | None,
        deviation: float,
        ref: Reference | None,
        broadcast: Broadcast | None,
        report: separation.SeparationReport | None = None,
        conflict: separation.Conflict | None = None,
    ) -> Output:
        plan = self._plan
        control = plan.thrust(k, self.hover) if plan is not None else self.hover
        prediction = plan.ahead(k) if plan is not None else None
        braking = self._braking is not None and self.cfg.defence is not None
        if braking:  # no optimiser: decelerate, away from the conflicting agent's predicted position
            control, prediction = self._braking_path(state, self._braking)  # type: ignore[arg-type]
        report = report or separation.SeparationReport()
        self._applied = (state, control)
        reference = plan.ref(k) if plan is not None else np.asarray(self.cfg.initial_state, dtype=float)
        ages = ref.plan_ages if ref is not None else ()
        account = Account(
            reason=reason,
            solve_ms=sol.solve_ms if sol else 0.0,
            iterations=sol.iterations if sol else 0,
            solver_failed=bool(sol is not None and not sol.success and not sol.over_budget),
            over_budget=bool(sol is not None and sol.over_budget),
            fallback=bool(sol is not None and sol.fallback),
            consistency_slack=bool(sol is not None and sol.success and sol.consistency_slack > 0),
            terminal_violation=bool(sol is not None and sol.success and sol.terminal_violation),
            plan_age_max=max(ages) if ages else -1,
            plan_age_mean=float(np.mean(ages)) if ages else -1.0,
            padding_fraction=ref.padding_fraction if ref is not None else 0.0,
            deviation=deviation,
            reference=reference,
            mode="braking" if braking else self.mode(k),
            separation_rows=report.rows,
            separation_active=report.active,
            separation_slack_m=report.slack_m,
            margin_capped=report.capped,
            conflict_m=conflict.distance_m if conflict is not None else -1.0,
        )
        return Output(thrust=np.array(control, dtype=float), broadcast=broadcast, prediction=prediction,
                      account=account)

    def _braking_path(self, state: np.ndarray, conflict: separation.Conflict) -> tuple[np.ndarray, np.ndarray]:
        """The braking manoeuvre: the thrusts of step k, and the prediction of steps k … k + lookahead, the
        braking law flown on the nominal model against the conflicting agent moving on at its predicted velocity.
        An autopilot flies the prediction, not the thrusts (PX4: without it, PX4 went on flying the plan in
        conflict)."""
        cfg = self.cfg
        states, thrusts = [state], []
        other = conflict
        for _ in range(cfg.defence.lookahead_steps):  # type: ignore[union-attr]
            x = states[-1]
            accel = separation.braking_acceleration(cfg.defence, x, other, self._pushed)  # type: ignore[arg-type]
            thrusts.append(thrusts_for_acceleration(x, accel, cfg.airframe))
            states.append(rk4_step(x, thrusts[-1], cfg.airframe, cfg.dt_s, cfg.rk4_substeps))
            other = dataclasses.replace(other, position=other.position + other.velocity * cfg.dt_s)
        return thrusts[0], np.array(states)
