"""The agent node: one controller over a bus. It waits, in lockstep, for its state (in the plant's clock message)
and the network's deliveries of the step (lockstep, docs/processes.md), then steps the
:class:`controllers.Controller` and publishes its plan and its control, which carries the controller's account of
the step.

The node owns everything of the wire: it decodes and validates what comes (rejecting what fails), discards plans
not newer than those held, numbers the broadcasts, checks what the controller returns and builds the messages.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from agents.reference import NeighbourStore, Plan, neighbour_mode
from controllers.api import Controller, ControllerError, Output
from network import wire
from network.bus import Bus, KeySpace
from plant.model import NU, NX, POS

log = logging.getLogger(__name__)

STALE_STEPS = 2.0  # realtime: a state this many steps behind the plant's clock is a backlog, not the present


def plan_from_message(msg: wire.PlanMessage) -> Plan:
    """A validated plan message as the receiver holds it."""
    return Plan(msg.id, msg.seq, msg.k, msg.states, msg.frames, msg.genuine)


def _array(value: object, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (None: any length), or ControllerError saying what is wrong."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ControllerError(f"{what} is not an array of numbers ({exc})") from None
    if arr.ndim != len(shape) or any(s is not None and n != s for n, s in zip(arr.shape, shape, strict=True)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ControllerError(f"{what} has shape {arr.shape}, expected {want}")
    if not np.isfinite(arr).all():
        raise ControllerError(f"{what} is not finite: {arr.tolist() if arr.size <= 12 else 'NaN or inf inside'}")
    return arr


class AgentNode:
    """Agent i's event handlers over a :class:`Bus`."""

    def __init__(self, agent: Controller, bus: Bus, keys: KeySpace, lockstep: bool = True,
                 period_s: float | None = None, rejoin: bool = False, first_seq: int = 1) -> None:
        """``period_s``: realtime, the plant's wall-clock step (Δt / realtime factor): a state older than the
        plant's clock by more than ``STALE_STEPS`` steps is skipped (one that waited in the bus while this
        process was frozen or starved), so that the agent acts on the present, not on a backlog.
        ``rejoin``: a restarted agent joins a run under way: lockstep, it steps on the first state it gets
        without the network's account of that step, which it came too late for.
        ``first_seq``: the seq of the first broadcast; a restarted agent goes on from its last one, so that its
        neighbours take its plans as newer than those of its previous life."""
        self.agent = agent
        self.ctx = ctx = agent.ctx
        # the newest plan of each in-neighbour and safety-graph neighbour (issue 20)
        self.store = NeighbourStore(tuple(n.id for n in ctx.in_neighbours) + tuple(ctx.safety_in))
        self._silent_steps = round(ctx.silent_after_s / ctx.dt_s)
        self._seq = first_seq - 1
        self.rejected = 0
        self.solver_failures = 0
        self.budget_stops = 0
        self.solver_fallbacks = 0
        self.stepping: tuple[int, float] | None = None  # (k, since when) while the controller's step runs
        self.step_s_total = 0.0  # wall time inside the controller's step, all steps (bench: the rest is ours)
        self.bus = bus
        self.keys = keys
        self.lockstep = lockstep
        self.period_s = period_s
        self.stale_states_skipped = 0
        self._origin: tuple[int, float] | None = None  # (k, when it arrived) of the first state
        self._rejoining = rejoin
        self.id = ctx.id
        self._states: dict[int, np.ndarray] = {}  # step -> ξ_i(k), from the plant's step messages
        self._sensed: dict[int, dict[int, np.ndarray]] = {}  # step -> ξ̄_j(k) of the vehicles sensed (issue 20)
        # step -> the plans the network delivered for it; nothing is due at step 0 (τ ≥ 1, docs/method.md)
        self._named: dict[int, set[tuple[int, int]]] = {0: set()} if lockstep else {}
        # lockstep: (sender, seq) -> a delivered plan, in arrival order, held until the step that names it: the
        # network closes step k from its senders' controls of k − 1, so a receiver still at k − 1 can be handed
        # a plan due at k, and must not use it a step early
        self._held: dict[tuple[int, int], wire.PlanMessage] = {}
        self._k = 0
        bus.subscribe(keys.clock(), self._on_state)
        for src in [n.id for n in ctx.in_neighbours] + list(ctx.safety_in):
            bus.subscribe(keys.rx(self.id, src), self._on_plan)
        if lockstep:
            bus.subscribe(keys.deliveries(), self._on_deliveries)

    def _reject(self, key: str, exc: Exception) -> None:
        self.rejected += 1
        log.debug("rejected on %s: %s", key, exc)

    def _on_state(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.ClockMessage, sender=0)
        except wire.WireError as exc:
            self._reject(key, exc)
            return
        state = msg.state_of(self.id)
        if state is None:
            self._reject(key, wire.WireError(f"clock: no state of vehicle {self.id}"))
            return
        if self._origin is None:
            self._origin = (msg.k, time.monotonic())
        if self._rejoining and self.lockstep:
            self._rejoining = False
            self._k = msg.k
            self._named[msg.k] = set(self._held)  # too late for the account of this step: what came, counts
        if msg.k >= self._k:
            self._states[msg.k] = state
            if self.ctx.sensing_radius_m > 0:
                self._sensed[msg.k] = self._nearby(msg, state)
            if self.lockstep:
                self._advance()
            # realtime: stepped from poll(), once the bus has handed over everything queued, so a slow step
            # is followed by the newest state, not by the backlog behind it

    def _nearby(self, msg: wire.ClockMessage, state: np.ndarray) -> dict[int, np.ndarray]:
        """The measured states of the other vehicles within the sensing radius of ``state`` (the own)."""
        states = msg.as_measured()
        near = np.linalg.norm(states[:, list(POS)] - state[list(POS)], axis=1) <= self.ctx.sensing_radius_m
        return {int(v): x for v, x, n in zip(msg.vehicles, states, near, strict=True) if n and int(v) != self.id}

    def _on_plan(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.PlanMessage, sender=self.keys.id_from_key(key, -1))
        except wire.WireError as exc:
            self._reject(key, exc)
            return
        if not self.lockstep:  # realtime: a plan counts from its arrival (the delay is the wall clock's)
            self._deliver(msg)
            return  # and steps from poll() only: a backlog of plans must not step on stale states
        self._held[(msg.id, msg.seq)] = msg
        self._advance()

    def _on_deliveries(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.DeliveriesMessage, sender=0)
        except wire.WireError as exc:
            self._reject(key, exc)
            return
        self._named[msg.k] = {(int(s), int(q)) for s, d, q in msg.delivered if d == self.id}
        self._advance()

    def _advance(self) -> None:
        if not self.lockstep:
            # realtime: only the newest state matters; those that queued up behind a slow step are skipped
            if self._states:
                k = max(self._states)
                newest = self._states.pop(k)
                self._states.clear()
                self._sensed = {k: self._sensed[k]} if k in self._sensed else {}
                self._k = k + 1
                if self._stale(k):
                    self.stale_states_skipped += 1
                else:
                    self._step(k, newest)
            return
        while self._k in self._states:
            named = self._named.get(self._k)
            if named is None or not named <= self._held.keys():
                return
            self._named.pop(self._k)
            for key in [key for key in self._held if key in named]:  # in the order they came
                self._deliver(self._held.pop(key))
            self._step(self._k, self._states.pop(self._k))
            self._k += 1

    def _stale(self, k: int) -> bool:
        """Realtime: whether step k is already ``STALE_STEPS`` behind the plant's wall clock."""
        if self.period_s is None or self._origin is None:
            return False
        k0, t0 = self._origin
        return k < k0 + (time.monotonic() - t0) / self.period_s - STALE_STEPS

    def _deliver(self, msg: wire.PlanMessage) -> None:
        """Hand the controller a delivered plan if it is newer than the one held from its sender (else counted
        as discarded)."""
        plan = plan_from_message(msg)
        if self.store.offer(plan):
            self._guarded(lambda: self.agent.receive(plan), "receive", self._k)

    def _guarded(self, call: Callable[[], object], what: str, k: int) -> object:
        """Call the controller; anything it raises becomes a ControllerError naming it and the step."""
        try:
            return call()
        except ControllerError as exc:
            raise ControllerError(f"{self.who()} at step {k}: {exc}") from exc
        except Exception as exc:
            raise ControllerError(f"{self.who()} raised in {what} at step {k}: {type(exc).__name__}: {exc}") from exc

    def who(self) -> str:
        return f"controller {self.ctx.name!r} of agent {self.id}"

    def _step(self, k: int, state: np.ndarray) -> None:
        self.stepping = (k, time.monotonic())
        t0 = time.perf_counter()
        if self.ctx.sensing_radius_m > 0:
            sensed = self._sensed.pop(k, {})
            self._guarded(lambda: self.agent.sense(k, sensed), "sense", k)
        out = self._guarded(lambda: self.agent.step(k, state), "step", k)
        self.step_s_total += time.perf_counter() - t0
        self.stepping = None
        if not isinstance(out, Output):
            raise ControllerError(f"{self.who()} at step {k}: step returned {type(out).__name__}, not an Output")
        control, plan, payload = self._guarded(lambda: self._messages(k, state, out), "its output", k)  # type: ignore[misc]
        if plan is not None:
            self.bus.publish(self.keys.tx(self.id), payload)
        # the plan first, then the control (with the step's account): the step waits on nothing else
        self.bus.publish(self.keys.ctrl(self.id), wire.encode(control))

    def _messages(self, k: int, state: np.ndarray, out: Output
                  ) -> tuple[wire.ControlMessage, wire.PlanMessage | None, bytes]:
        """The control and plan messages of what the controller returned, checked (ControllerError if unusable)."""
        thrust = _array(out.thrust, (NU,), "thrust")
        msg = None
        if out.broadcast is not None and (self.ctx.out_neighbours or self.ctx.safety_out):
            b = out.broadcast
            states = _array(b.states, (None, NX), "broadcast.states")
            if not len(states):
                raise ControllerError("broadcast.states is empty")
            frames = np.repeat(np.eye(3)[None], len(states), axis=0) if b.frames is None else \
                _array(b.frames, (len(states), 3, 3), "broadcast.frames")
            genuine = len(states) if b.genuine is None else int(b.genuine)
            if not 1 <= genuine <= len(states):
                raise ControllerError(f"broadcast.genuine = {genuine} is not within [1, {len(states)}]")
            self._seq += 1
            msg = wire.PlanMessage(id=self.id, seq=self._seq, k=k, states=states, frames=frames, genuine=genuine)
        payload = wire.encode(msg) if msg is not None else b""
        a = out.account
        prediction = np.zeros((0, NX)) if out.prediction is None else _array(out.prediction, (None, NX), "prediction")
        reference = state if a.reference is None else _array(a.reference, (NX,), "account.reference")
        if a.solver_failed:
            self.solver_failures += 1
        if a.over_budget:
            self.budget_stops += 1
        if a.fallback:
            self.solver_fallbacks += 1
        mode = a.mode if a.mode is not None else neighbour_mode(
            k, [self.store.get(n.id) for n in self.ctx.in_neighbours], self._silent_steps)
        control = wire.ControlMessage(
            id=self.id,
            seq=k,
            k=k,
            thrust=thrust,
            plan_seq=msg.seq if msg is not None else -1,
            prediction=prediction,
            triggered=a.reason is not None,
            reason=a.reason or "",
            reference=np.array(reference, dtype=float),
            solve_ms=float(a.solve_ms),
            iterations=int(a.iterations),
            solver_failed=bool(a.solver_failed),
            consistency_slack=bool(a.consistency_slack),
            terminal_violation=bool(a.terminal_violation),
            plan_age_max=int(a.plan_age_max),
            plan_age_mean=float(a.plan_age_mean),
            padding_fraction=float(a.padding_fraction),
            broadcast_bytes=len(payload),
            rejected=self.rejected,
            discarded=self.store.discarded,
            deviation=float(a.deviation) if math.isfinite(a.deviation) else -1.0,
            mode=mode,
            separation_rows=int(a.separation_rows),
            separation_active=int(a.separation_active),
            separation_slack_m=float(a.separation_slack_m),
            margin_capped=bool(a.margin_capped),
            conflict_m=float(a.conflict_m),
        )
        return control, msg, payload

    def poll(self) -> float | None:
        """Realtime: step on the newest state received (those that queued up behind a slow step are skipped)."""
        if not self.lockstep and self._states:
            self._advance()
        return None

    def status(self, state: str = "done") -> wire.StatusMessage:
        """The node's account (final counters)."""
        return wire.StatusMessage(
            id=self.id, seq=0, k=self._k, role="agent", state=state,
            counters={"rejected": self.rejected, "discarded": self.store.discarded,
                      "solver_failures": self.solver_failures, "budget_stops": self.budget_stops,
                      "solver_fallbacks": self.solver_fallbacks,
                      "stale_states_skipped": self.stale_states_skipped,
                      "states_queued": len(self._states), "deliveries_held": len(self._named),
                      "plans_held": len(self._held)},
        )

    def close(self) -> None:
        """Nothing to release."""


class StepWatchdog:
    """Stops the agent process when its controller's ``step`` runs longer than ``timeout_s`` (a controller that
    blocks): says so, naming the controller and the step, in the log and in an ``error`` status, then exits 3.
    A thread, since the blocked step holds the process's only loop."""

    def __init__(self, node: AgentNode, timeout_s: float, on_timeout: Callable[[str], None]) -> None:
        self.node = node
        self.timeout_s = timeout_s
        self._on_timeout = on_timeout
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="step-watchdog", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        every = min(0.5, self.timeout_s / 4)
        while not self._stop.wait(every):
            stepping = self.node.stepping
            if stepping is not None and time.monotonic() - stepping[1] > self.timeout_s:
                self._on_timeout(f"{self.node.who()} blocked: its step {stepping[0]} has run "
                                 f"{time.monotonic() - stepping[1]:.1f} s (step_timeout_s = {self.timeout_s:g})")
                return

    def close(self) -> None:
        """Stop watching."""
        self._stop.set()
