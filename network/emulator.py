"""The network-emulation node: sits on every inter-agent link and delivers each plan after its delay.

In ``lockstep`` the senders' controls of step k − 1 name the plans they broadcast then (or none); once the node
holds every sender's control and exactly the plans named, it hands them to the :class:`DelayScheduler`, forwards
the deliveries due at k on ``rx/<dst>/<src>`` and closes step k with a deliveries message naming them (lockstep,
docs/processes.md). It learns this from the controls, not from the plant's next step message, so step k's
deliveries go out while the plant integrates, not one hop after it. In ``realtime`` each delivery is released after
τ Δt (plus jitter) of wall time. Every delivery and drop is published as a link record for the message log.
Malformed traffic is dropped and counted, never raised.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.state import POS
from network import wire
from network.bus import Bus, KeySpace
from network.profiles import parse_profile
from network.scheduler import DelayScheduler, LinkRecord
from network.scheduler import delay_s as delay_s_of

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LinkSpec:
    """A directed link src → dst with its delay profile.

    Attributes:
        src: sender id. dst: receiver id. profile: ``LAW[+PART...]`` (``network.profiles``).
        range_m: the link carries a plan only while src and dst are within this distance when it is sent, as
            their broadcasts place them (m; 0: every plan, the link is fixed). A plan out of range is not put on
            the link (counted as ``out_of_range``), and the link's random streams draw only for those it carries.
    """

    src: int
    dst: int
    profile: str
    range_m: float = 0.0


@dataclass(frozen=True)
class NetworkConfig:
    """The network node's slice of the scenario.

    Attributes:
        clock: ``lockstep`` or ``realtime``.
        dt_s: sampling period (s); a delay of τ steps is τ Δt of wall time in realtime.
        steps: number of control steps of the run.
        seed: the run's seed (one stream per link derives from it).
        links: every directed link of the topology.
        realtime_factor: wall-clock speed-up in realtime mode.
    """

    clock: Literal["lockstep", "realtime"]
    dt_s: float
    steps: int
    seed: int
    links: tuple[LinkSpec, ...]
    realtime_factor: float = 1.0


def _at(k: int, positions: np.ndarray, step: int) -> np.ndarray:
    """Where a plan made at step k with these positions places its sender at ``step`` (held past its ends)."""
    return positions[min(max(step - k, 0), len(positions) - 1)]


class NetworkNode:
    """The emulator's event handlers over a :class:`Bus`; the process shell only pumps the bus."""

    def __init__(self, cfg: NetworkConfig, bus: Bus, keys: KeySpace) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.scheduler = DelayScheduler(
            [(link.src, link.dst, parse_profile(link.profile)) for link in cfg.links], cfg.seed, cfg.dt_s
        )
        # lockstep: only the senders are waited for; a receiver that is still at k − 1 when step k's deliveries
        # reach it holds them until it steps k (agents.node), so a late receiver delays nobody
        self.senders = sorted({link.src for link in cfg.links})
        self.rejected = 0
        self._plans: dict[tuple[int, int], bytes] = {}  # (src, seq) -> encoded plan, until delivered or dropped
        # links with a range: where each agent's broadcasts place it (its newest plan), and each plan's positions
        self._ranges: dict[int, list[tuple[int, float]]] = {}  # src -> [(dst, range_m)] of its ranged links
        for link in cfg.links:
            if link.range_m > 0:
                self._ranges.setdefault(link.src, []).append((link.dst, link.range_m))
        self._newest: dict[int, tuple[int, int, np.ndarray]] = {}  # agent -> (seq, k, (n, 3) positions)
        self._placed: dict[tuple[int, int], tuple[int, np.ndarray]] = {}  # (src, seq) -> (k, (n, 3) positions)
        self.out_of_range = 0
        self._outstanding: dict[tuple[int, int], int] = {}  # (src, seq) -> deliveries still scheduled
        self._ticks: dict[int, dict[int, int]] = {}  # lockstep: step k -> sender -> seq broadcast at k − 1 (−1)
        self._record_seq = itertools.count()
        self._timers: list[tuple[float, int, int, int, int, int, float]] = []  # realtime heap
        self._step = 0
        for src in self.senders:
            bus.subscribe(keys.tx(src), self._on_plan)
        if cfg.clock == "lockstep":
            for src in self.senders:
                bus.subscribe(keys.ctrl(src), self._on_control)
            self._step = 1  # nothing is due at step 0 (τ ≥ 1): the agents do not wait for its deliveries

    def _on_plan(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.PlanMessage, sender=self.keys.id_from_key(key, -1))
        except wire.WireError as exc:
            self.rejected += 1
            log.debug("rejected on %s: %s", key, exc)
            return
        self._plans[(msg.id, msg.seq)] = payload
        if self._ranges:
            self._place(msg)
        if self.cfg.clock == "lockstep":
            self._advance()
        else:
            self._submit_realtime(msg)

    def _on_control(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.ControlMessage, sender=self.keys.id_from_key(key, -1))
        except wire.WireError as exc:
            self.rejected += 1
            log.debug("rejected on %s: %s", key, exc)
            return
        if msg.k + 1 < self._step or msg.k + 1 > self.cfg.steps - 1:
            return  # a repeat, or the last step's (nothing is delivered after the run)
        self._ticks.setdefault(msg.k + 1, {})[msg.id] = msg.plan_seq
        self._advance()

    def _advance(self) -> None:
        """Close every step whose senders' controls and named plans are all in hand, in order."""
        while len(tick := self._ticks.get(self._step, {})) == len(self.senders):
            named = sorted((src, seq) for src, seq in tick.items() if seq >= 0)
            if any(p not in self._plans for p in named):
                return
            del self._ticks[self._step]
            self._close_step(self._step, named)
            self._step += 1

    def _close_step(self, k: int, named: list[tuple[int, int]]) -> None:
        for src, seq in named:
            self._schedule(src, seq, k - 1)
        delivered = []
        for d in self.scheduler.due(k):
            self.bus.publish(self.keys.rx(d.dst, d.src), self._plans[(d.src, d.seq)])
            self._publish_record(d.src, d.dst, d.seq, d.sent_step, d.delivered_step, 0.0)
            delivered.append((d.src, d.dst, d.seq))
            self._delivered(d.src, d.seq)
        msg = wire.DeliveriesMessage(id=0, seq=k, k=k, delivered=np.array(delivered, dtype=np.int64).reshape(-1, 3))
        self.bus.publish(self.keys.deliveries(), wire.encode(msg))

    def _place(self, msg: wire.PlanMessage) -> None:
        positions = msg.states[:, list(POS)]
        if msg.id in self._ranges:  # only a sender on a ranged link needs each of its plans placed
            self._placed[(msg.id, msg.seq)] = (msg.k, positions)
        if msg.id not in self._newest or self._newest[msg.id][0] < msg.seq:
            self._newest[msg.id] = (msg.seq, msg.k, positions)

    def _out_of_range(self, src: int, seq: int, sent_step: int) -> set[int]:
        """The receivers of src's plan (src, seq) on ranged links that are too far from src at ``sent_step``:
        src where this plan places it, dst where its newest plan does (a receiver not yet heard of is in range)."""
        placed = self._placed.pop((src, seq), None)
        if placed is None:
            return set()
        here = _at(*placed, sent_step)
        far = {dst for dst, range_m in self._ranges[src] if dst in self._newest
               and float(np.linalg.norm(here - _at(*self._newest[dst][1:], sent_step))) > range_m}
        self.out_of_range += len(far)
        return far

    def _schedule(self, src: int, seq: int, sent_step: int) -> list[LinkRecord]:
        """Hand a plan to the scheduler; drops are recorded at once, deliveries are kept for later."""
        scheduled = []
        for rec in self.scheduler.submit(src, seq, sent_step, self._out_of_range(src, seq, sent_step)):
            if rec.delivered_step is None:
                self._publish_record(rec.src, rec.dst, rec.seq, rec.sent_step, -1, 0.0)
            else:
                scheduled.append(rec)
        if scheduled:
            self._outstanding[(src, seq)] = len(scheduled)
        else:
            self._plans.pop((src, seq), None)
        return scheduled

    def _delivered(self, src: int, seq: int) -> None:
        left = self._outstanding[(src, seq)] - 1
        if left:
            self._outstanding[(src, seq)] = left
        else:
            del self._outstanding[(src, seq)]
            self._plans.pop((src, seq), None)

    def _publish_record(self, src: int, dst: int, seq: int, sent: int, delivered: int, delay_ms: float) -> None:
        rec = wire.LinkRecordMessage(
            id=0, seq=next(self._record_seq), k=max(sent, 0), src=src, dst=dst, plan_seq=seq,
            sent_step=sent, delivered_step=delivered, delay_ms=delay_ms,
        )
        self.bus.publish(self.keys.link_records(), wire.encode(rec))

    # realtime: deliveries are released by the wall clock
    def _submit_realtime(self, msg: wire.PlanMessage) -> None:
        now = time.monotonic()
        for rec in self._schedule(msg.id, msg.seq, msg.k):
            delay_s = delay_s_of(rec, self.cfg.dt_s) / self.cfg.realtime_factor
            heapq.heappush(self._timers, (now + delay_s, rec.dst, rec.src, rec.seq, rec.sent_step,
                                          rec.delivered_step, rec.jitter_ms))

    def poll(self) -> float | None:
        """Realtime: release the deliveries that are due; return seconds until the next one (None if none)."""
        now = time.monotonic()
        while self._timers and self._timers[0][0] <= now:
            due, dst, src, seq, sent, step, jitter_ms = heapq.heappop(self._timers)
            self.bus.publish(self.keys.rx(dst, src), self._plans[(src, seq)])
            delay_ms = (step - sent) * self.cfg.dt_s * 1e3 + jitter_ms + (now - due) * 1e3  # late release too
            self._publish_record(src, dst, seq, sent, step, delay_ms)
            self._delivered(src, seq)
        if not self._timers:
            return None
        return max(0.0, self._timers[0][0] - now)

    def status(self) -> wire.StatusMessage:
        """The node's final account."""
        return wire.StatusMessage(
            id=0, seq=0, k=self._step, role="network", state="done",
            # link messages scheduled but not delivered when the run ended: counted as sent, not in messages.csv
            counters={"rejected": self.rejected, "out_of_range": self.out_of_range,
                      "in_flight": self.scheduler.pending() if self.cfg.clock == "lockstep" else len(self._timers)},
        )

    def close(self) -> None:
        """Nothing to release."""
