"""The per-hop trace of a run (issue 21, item 4): when each message leaves and arrives, where each process waits,
how long each holds a core.

A traced process (``--trace-dir DIR``, which ``up --trace`` gives every child) records, through its
:class:`~network.bus.ZenohBus`, one event per message: ``pub`` as it is published, ``arr`` as Zenoh hands it to
the process (Zenoh's thread), ``run`` and ``end`` around the callback that handles it (the process's own loop),
each with the monotonic clock (one clock for every process of the host) and the process's CPU time. A message is
known across processes by its key and the CRC-32 of its payload. :func:`hops` turns the files of a run into the
per-hop table ``bench`` prints.

The file is ``trace-<role>-<id>.csv`` in DIR: ``event,key,crc,t_ns,cpu_ns``, written when the bus closes.
"""

from __future__ import annotations

import bisect
import csv
import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EVENTS = ("pub", "arr", "run", "end")
FIELDS = ("event", "key", "crc", "t_ns", "cpu_ns")


class TraceRecorder:
    """The events of one process, kept in memory and written once (a traced run's processes hold a few MB)."""

    def __init__(self, folder: Path, identity: str) -> None:
        self.path = Path(folder) / f"trace-{identity}.csv"
        self._rows: list[tuple[str, str, int, int, int]] = []

    def event(self, event: str, key: str, payload: bytes) -> None:
        """Record ``event`` of the message ``payload`` on ``key`` now (appending to a list is thread-safe)."""
        self._rows.append((event, key, zlib.crc32(payload), time.monotonic_ns(), time.process_time_ns()))

    def handler(self, callback: Callable[[str, bytes], None]) -> Callable[[str, bytes], None]:
        """``callback`` with ``run`` and ``end`` recorded around each call."""
        def traced(key: str, payload: bytes) -> None:
            self.event("run", key, payload)
            try:
                callback(key, payload)
            finally:
                self.event("end", key, payload)
        return traced

    def write(self) -> None:
        """Write the events (idempotent: the rows are kept)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(FIELDS)
            w.writerows(self._rows)


@dataclass(frozen=True)
class Event:
    """One traced event of process ``who`` (``agent-3``)."""

    who: str
    event: str
    key: str
    crc: int
    t_ns: int
    cpu_ns: int


def load(folder: Path) -> list[Event]:
    """Every ``trace-*.csv`` of ``folder``, in time order."""
    out = []
    for path in sorted(Path(folder).glob("trace-*.csv")):
        who = path.stem.removeprefix("trace-")
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                out.append(Event(who, row["event"], row["key"], int(row["crc"]), int(row["t_ns"]),
                                 int(row["cpu_ns"])))
    return sorted(out, key=lambda e: e.t_ns)


def kind(key: str) -> str:
    """The message kind of a run key (``edmpc/<run>/ctrl/3`` -> ``ctrl``)."""
    parts = key.split("/")
    return parts[2] if len(parts) > 2 else key


@dataclass(frozen=True)
class Hop:
    """One row of the per-hop table: ``count`` samples, median and 95th percentile (ms)."""

    name: str
    count: int
    median_ms: float
    p95_ms: float

    def to_dict(self) -> dict[str, float | int | str]:
        return {"hop": self.name, "count": self.count, "median_ms": round(self.median_ms, 3),
                "p95_ms": round(self.p95_ms, 3)}


def _hop(name: str, values_ns: Sequence[int]) -> Hop | None:
    if not values_ns:
        return None
    ms = np.asarray(values_ns, dtype=float) / 1e6
    return Hop(name, len(ms), float(np.median(ms)), float(np.percentile(ms, 95)))


# the message kinds of a lockstep step, in the order a step sends them
KINDS = {"clock": "states of step k", "ctrl": "control", "tx": "broadcast", "rx": "delivered plan",
         "deliveries": "deliveries of step k"}


def role(who: str) -> str:
    """``agent-3`` -> ``agent``."""
    return who.rsplit("-", 1)[0]


def hops(events: Iterable[Event]) -> list[Hop]:
    """The per-hop table of a traced run: transit of each message kind (published -> handed to the receiving
    process), the wait in the receiver's inbox (handed -> its callback runs), the agents' step (states of k handled
    -> control of k published), the plant's wait (the last message it waited for -> the next states published),
    the step's wall time, and each role's CPU time per step."""
    events = list(events)
    published: dict[tuple[str, int], Event] = {}
    for e in events:
        if e.event == "pub":
            published.setdefault((e.key, e.crc), e)
    transit: dict[tuple[str, str, str], list[int]] = defaultdict(list)
    inbox: dict[str, list[int]] = defaultdict(list)
    arrived: dict[tuple[str, str, int], Event] = {}
    for e in events:
        if e.event == "arr" and (p := published.get((e.key, e.crc))) is not None and p.who != e.who:
            transit[(kind(e.key), role(p.who), role(e.who))].append(e.t_ns - p.t_ns)
            arrived[(e.who, e.key, e.crc)] = e
        elif e.event == "run" and (a := arrived.get((e.who, e.key, e.crc))) is not None:
            inbox[role(e.who)].append(e.t_ns - a.t_ns)
    order = list(KINDS)
    rows: list[Hop | None] = [
        _hop(f"{src} -> {dst}: {KINDS.get(k, k)}", transit[(k, src, dst)])
        for k, src, dst in sorted(transit, key=lambda t: (order.index(t[0]) if t[0] in order else len(order), t))]
    rows += [_hop(f"{r}: wait in its inbox (handed -> handled)", inbox[r]) for r in sorted(inbox)]
    rows.append(_hop("agent: step (states handled -> control published)", _agent_steps(events)))
    clocks = [e for e in events if e.event == "pub" and kind(e.key) == "clock"]
    rows.append(_hop("plant: states out -> last control in (the step's slowest agent)",
                     _slowest_agent(events, clocks)))
    rows.append(_hop("plant: last control in -> next states out", _plant_waits(events, clocks)))
    steps = [b.t_ns - a.t_ns for a, b in zip(clocks, clocks[1:], strict=False)]
    rows.append(_hop("step: states k -> states k+1 (wall)", steps))
    rows += _cpu_per_step(events, len(clocks))
    return [r for r in rows if r is not None]


def _agent_steps(events: list[Event]) -> list[int]:
    """Per agent, from each states message's callback start to the agent's next control."""
    out = []
    started: dict[str, int] = {}
    for e in events:
        if not e.who.startswith("agent-"):
            continue
        if e.event == "run" and kind(e.key) == "clock":
            started[e.who] = e.t_ns
        elif e.event == "pub" and kind(e.key) == "ctrl" and e.who in started:
            out.append(e.t_ns - started.pop(e.who))
    return out


def _slowest_agent(events: list[Event], clocks: list[Event]) -> list[int]:
    """From each states message to the last control handed to the plant before the next one."""
    arrivals = [e.t_ns for e in events if e.who == "plant-0" and e.event == "arr" and kind(e.key) == "ctrl"]
    out = []
    for a, b in zip(clocks, clocks[1:], strict=False):
        j = bisect.bisect_left(arrivals, b.t_ns) - 1  # the last arrival before b (events are in time order)
        if j >= 0 and arrivals[j] > a.t_ns:
            out.append(arrivals[j] - a.t_ns)
    return out


def _plant_waits(events: list[Event], clocks: list[Event]) -> list[int]:
    """From the last control or deliveries message handed to the plant before each states message to that
    message: what the plant does once the step's last input is in."""
    out = []
    last: int | None = None
    clock_ts = {c.t_ns for c in clocks}
    for e in events:
        if e.who != "plant-0":
            continue
        if e.event == "arr" and kind(e.key) in ("ctrl", "deliveries"):
            last = e.t_ns
        elif e.event == "pub" and e.t_ns in clock_ts and last is not None:
            out.append(e.t_ns - last)
            last = None
    return out


def _cpu_per_step(events: list[Event], steps: int) -> list[Hop | None]:
    """Each role's CPU time over its traced span, per step (median and 95th percentile over its processes)."""
    if steps < 2:
        return []
    span: dict[str, list[int]] = {}
    for e in events:
        s = span.setdefault(e.who, [e.cpu_ns, e.cpu_ns])
        s[0], s[1] = min(s[0], e.cpu_ns), max(s[1], e.cpu_ns)
    by_role: dict[str, list[int]] = defaultdict(list)
    for who, (lo, hi) in span.items():
        by_role[role(who)].append((hi - lo) // steps)
    return [_hop(f"{r}: CPU per step (per process)", by_role[r]) for r in sorted(by_role)]


__all__ = ["EVENTS", "KINDS", "Event", "Hop", "TraceRecorder", "hops", "kind", "load", "role"]
