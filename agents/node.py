"""The agent node: Algorithm 1 over a bus. It waits, in lockstep, for its state (in the plant's clock message)
and the network's deliveries of the step (SPEC section 4), then steps the :class:`Agent` and publishes its plan
and its control, which carries the agent's account of the step."""

from __future__ import annotations

import logging
import time

import numpy as np

from agents.agent import Agent, plan_from_message
from network import wire
from network.bus import Bus, KeySpace

log = logging.getLogger(__name__)

STALE_STEPS = 2.0  # realtime: a state this many steps behind the plant's clock is a backlog, not the present


class AgentNode:
    """Agent i's event handlers over a :class:`Bus`."""

    def __init__(self, agent: Agent, bus: Bus, keys: KeySpace, lockstep: bool = True,
                 period_s: float | None = None, rejoin: bool = False) -> None:
        """``period_s``: realtime, the plant's wall-clock step (Δt / realtime factor): a state older than the
        plant's clock by more than ``STALE_STEPS`` steps is skipped (one that waited in the bus while this
        process was frozen or starved), so that the agent acts on the present, not on a backlog.
        ``rejoin``: a restarted agent joins a run under way: lockstep, it steps on the first state it gets
        without the network's account of that step, which it came too late for."""
        self.agent = agent
        self.bus = bus
        self.keys = keys
        self.lockstep = lockstep
        self.period_s = period_s
        self.stale_states_skipped = 0
        self._origin: tuple[int, float] | None = None  # (k, when it arrived) of the first state
        self._rejoining = rejoin
        self.id = agent.cfg.id
        self._states: dict[int, np.ndarray] = {}  # step -> ξ_i(k), from the plant's step messages
        # step -> the plans the network delivered for it; nothing is due at step 0 (τ ≥ 1, SPEC section 4)
        self._named: dict[int, set[tuple[int, int]]] = {0: set()} if lockstep else {}
        # lockstep: (sender, seq) -> a delivered plan, in arrival order, held until the step that names it: the
        # network closes step k from its senders' controls of k − 1, so a receiver still at k − 1 can be handed
        # a plan due at k, and must not use it a step early
        self._held: dict[tuple[int, int], wire.PlanMessage] = {}
        self._k = 0
        bus.subscribe(keys.clock(), self._on_state)
        for n in agent.cfg.in_neighbours:
            bus.subscribe(keys.rx(self.id, n.id), self._on_plan)
        if lockstep:
            bus.subscribe(keys.deliveries(), self._on_deliveries)

    def _reject(self, key: str, exc: Exception) -> None:
        self.agent.rejected += 1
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
            if self.lockstep:
                self._advance()
            # realtime: stepped from poll(), once the bus has handed over everything queued, so a slow step
            # is followed by the newest state, not by the backlog behind it

    def _on_plan(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.PlanMessage, sender=self.keys.id_from_key(key, -1))
        except wire.WireError as exc:
            self._reject(key, exc)
            return
        if not self.lockstep:  # realtime: a plan counts from its arrival (the delay is the wall clock's)
            self.agent.receive(plan_from_message(msg))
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
                self.agent.receive(plan_from_message(self._held.pop(key)))
            self._step(self._k, self._states.pop(self._k))
            self._k += 1

    def _stale(self, k: int) -> bool:
        """Realtime: whether step k is already ``STALE_STEPS`` behind the plant's wall clock."""
        if self.period_s is None or self._origin is None:
            return False
        k0, t0 = self._origin
        return k < k0 + (time.monotonic() - t0) / self.period_s - STALE_STEPS

    def _step(self, k: int, state: np.ndarray) -> None:
        out = self.agent.step(k, state)
        if out.plan is not None:
            self.bus.publish(self.keys.tx(self.id), out.plan_payload)
        # the plan first, then the control (with the step's account): the step waits on nothing else
        self.bus.publish(self.keys.ctrl(self.id), wire.encode(out.control))

    def poll(self) -> float | None:
        """Realtime: step on the newest state received (those that queued up behind a slow step are skipped)."""
        if not self.lockstep and self._states:
            self._advance()
        return None

    def status(self, state: str = "done") -> wire.StatusMessage:
        """The node's account (final counters)."""
        return wire.StatusMessage(
            id=self.id, seq=0, k=self._k, role="agent", state=state,
            counters={"rejected": self.agent.rejected, "discarded": self.agent.store.discarded,
                      "solver_failures": self.agent.solver_failures,
                      "stale_states_skipped": self.stale_states_skipped,
                      "states_queued": len(self._states), "deliveries_held": len(self._named),
                      "plans_held": len(self._held)},
        )

    def close(self) -> None:
        """Nothing to release."""
