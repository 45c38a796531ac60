"""The plant node: owns the vehicles and, in lockstep, the time (docs/processes.md).

Lockstep: publish step k, every vehicle's state in one clock message; once every agent's control for k is in,
integrate to k + 1. Realtime: publish on a wall-clock tick, hand every control to
the backend the moment it arrives (PX4 flies it at once), and a control that has not arrived by its deadline is a
counted deadline miss, the last received control held. Nothing here waits on an agent or an autopilot: the
backend's calls return at once (docs/processes.md).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from network import wire
from network.bus import Bus, KeySpace
from plant.config import PlantConfig
from plant.model import failsafe_thrust
from plant.sim import PlantBackend

log = logging.getLogger(__name__)


class PlantNode:
    """The plant's event handlers over a :class:`Bus`."""

    def __init__(self, cfg: PlantConfig, bus: Bus, keys: KeySpace, backend: PlantBackend,
                 on_done: Callable[[], None] | None = None, wait_for_start: bool = False) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.backend = backend
        self.ids = [v.id for v in cfg.vehicles]
        self.k = 0
        self.done = False
        self.rejected = 0
        self.deadline_misses = {i: 0 for i in self.ids}
        self.failsafe_steps = {i: 0 for i in self.ids}
        self._missed_in_a_row = {i: 0 for i in self.ids}
        self._controls: dict[int, wire.ControlMessage] = {}
        self._held = {i: np.full(4, cfg.airframe.hover_thrust_n) for i in self.ids}
        self._step_read_at = 0.0  # time.monotonic() when the states of step k were read
        self._seq = 0
        self._on_done = on_done
        self.started_at: float | None = None
        for i in self.ids:
            bus.subscribe(keys.ctrl(i), self._on_control)
        self.stopping = False  # the run was told to stop: agents leaving now are not lost
        if wait_for_start:
            bus.subscribe(keys.stop(), self._on_stop)
            # The orchestrator says "start" once every process of the run is ready (docs/processes.md).
            bus.subscribe(keys.status("orchestrator", 0), self._on_orchestrator)
            # A restarted agent (orchestrator.processes.supervision) comes back after its step's state was sent
            bus.watch_liveliness(keys.alive("agent", "*"), self._on_agent_token)  # type: ignore[attr-defined]

    def _on_orchestrator(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.StatusMessage, sender=0)
        except wire.WireError as exc:
            self.rejected += 1
            log.debug("rejected on %s: %s", key, exc)
            return
        if msg.state == "start" and self.started_at is None:
            self.start()

    def _on_stop(self, _key: str, _payload: bytes) -> None:
        self.stopping = True

    def _on_agent_token(self, key: str, alive: bool) -> None:
        """Lockstep: an agent back during the run is handed the state of the step the plant waits on. An agent
        gone during the run is the backend's to know (PX4: its vehicle gets no setpoints any more)."""
        if self.started_at is None or self.done:
            return
        try:
            i = self.keys.id_from_key(key, -1)
        except wire.WireError:
            return
        if not alive:
            if i in self.ids and not self.stopping:  # an agent that died during the run, not one told to stop
                self.backend.agent_lost(i)
            return
        if self.cfg.clock != "lockstep":
            return
        if i in self.ids and i not in self._controls:
            self._publish_states()  # the others have moved past step k and ignore it
            log.info("agent %d is back: the states of step %d sent again", i, self.k)

    @property
    def period_s(self) -> float:
        """Wall-clock length of a step in realtime mode (s)."""
        return self.cfg.dt_s / self.cfg.realtime_factor

    def start(self) -> None:
        """Publish step 0."""
        self.started_at = time.monotonic()
        self._publish_step()

    def _publish_step(self) -> None:
        self._step_read_at = time.monotonic()
        self._publish_states()
        if self.k >= self.cfg.steps:
            self._finish()

    def _publish_states(self) -> None:
        """Step k in one message, every state (lockstep, docs/processes.md). The final state (k = steps) is
        published too, for the recording; nobody steps on it."""
        states, measured = self.backend.states(), self.backend.measured()
        clock = wire.ClockMessage(id=0, seq=self.k, k=self.k, vehicles=np.array(self.ids, dtype=np.int64),
                                  states=np.stack([states[i] for i in self.ids]),
                                  measured=np.stack([measured[i] for i in self.ids]) if measured else np.zeros((0, 12)),
                                  t_s=self.k * self.cfg.dt_s)
        self.bus.publish(self.keys.clock(), wire.encode(clock))

    def _on_control(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.ControlMessage, sender=self.keys.id_from_key(key, -1))
        except wire.WireError as exc:
            self.rejected += 1
            log.debug("rejected on %s: %s", key, exc)
            return
        if self.done or msg.k != self.k or msg.id in self._controls:
            return  # a late control (realtime) or a repeat: the step has moved on
        self._controls[msg.id] = msg
        self.backend.command(msg.id, msg.k, self._clip(msg.thrust), msg.prediction, self._step_read_at)
        if self.cfg.clock == "lockstep" and len(self._controls) == len(self.ids) and self._pace_wait() <= 0:
            self._integrate()  # else poll() integrates once the pace allows

    def _clip(self, thrust: np.ndarray) -> np.ndarray:
        return np.clip(thrust, self.cfg.airframe.thrust_min_n, self.cfg.airframe.thrust_max_n)

    def _integrate(self) -> None:
        thrusts = {}
        failing = [i for i in self.ids if i not in self._controls and
                   0 < self.cfg.failsafe_after_steps <= self._missed_in_a_row[i] + 1]
        states = self.backend.states() if failing else {}
        for i in self.ids:
            msg = self._controls.get(i)
            if msg is None:  # realtime only: hold the last control received, then the failsafe
                self.deadline_misses[i] += 1
                self._missed_in_a_row[i] += 1
            else:
                self._held[i] = self._clip(msg.thrust)
                self._missed_in_a_row[i] = 0
            if i in failing:
                self.failsafe_steps[i] += 1
                thrusts[i] = failsafe_thrust(states[i], self.cfg.airframe)
            else:
                thrusts[i] = self._held[i]
        self._controls.clear()
        self.backend.apply(self.k, thrusts)
        self.k += 1
        self._publish_step()

    def _pace_wait(self) -> float:
        """Lockstep with a pace: seconds until step k may be integrated (<= 0: now)."""
        if self.cfg.lockstep_pace <= 0 or self.started_at is None:
            return 0.0
        return self.started_at + (self.k + 1) * self.cfg.dt_s / self.cfg.lockstep_pace - time.monotonic()

    def poll(self) -> float | None:
        """Realtime: at each wall-clock tick integrate with the controls in hand; return seconds to the next.
        Lockstep with a pace: integrate a step whose controls are in once its time has come."""
        if self.done or self.started_at is None:
            return None
        if self.cfg.clock == "lockstep":
            if len(self._controls) < len(self.ids):
                return None
            wait = self._pace_wait()
            if wait > 0:
                return wait
            self._integrate()
            return None
        tick = self.started_at + (self.k + 1) * self.period_s
        now = time.monotonic()
        if now < tick:
            return tick - now
        self._integrate()
        return None if self.done else 0.0

    def _finish(self) -> None:
        self.done = True
        self.backend.finish()
        self.bus.publish(self.keys.status("plant", 0), wire.encode(self.status()))
        if self._on_done is not None:
            self._on_done()

    def status(self) -> wire.StatusMessage:
        """The node's account."""
        return wire.StatusMessage(
            id=0, seq=self._seq, k=self.k, role="plant", state="done" if self.done else "running",
            counters={"rejected": self.rejected, "controls_held": len(self._controls),
                      **{f"deadline_misses/{i}": n for i, n in self.deadline_misses.items()},
                      **{f"failsafe_steps/{i}": n for i, n in self.failsafe_steps.items()},
                      **self.backend.counters()},
        )

    def close(self) -> None:
        """Release the backend (PX4: the vehicles leave offboard control)."""
        self.backend.close()
