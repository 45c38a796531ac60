"""``python -m orchestrator soak``: a long realtime run watched from outside, to see that nothing grows.

It starts ``up`` (realtime, ``realtime.factor`` 1 unless ``--set`` says otherwise; 10 minutes by default) as a
user would, joins its router with a Zenoh session of its own, and every ``--every`` seconds writes, per process
of the run: its resident memory (VmRSS from ``/proc``) and the queue lengths its heartbeat reports (every
process restates its counters every few seconds, ``network.runtime.HEARTBEAT_S``: the callbacks waiting in its
inbox, and each node's own: the agents' queued states and held deliveries, the plant's held controls, the
network's messages in flight). Out: ``soak.csv`` (a row per sample and process), ``soak.md`` (per process the
first and last minute's means and the peak, and whether memory stayed flat) and the run folder itself.

Meant to be run on demand, not in CI: it takes the wall time it is given.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import check
from network import wire
from network.bus import KeySpace, ZenohBus, ZenohOptions, free_tcp_port, open_session
from network.runtime import EXIT_CONFIG
from orchestrator.results import stamped_folder

FLAT_MB = 10.0  # the last minute's mean RSS within this of the second minute's: flat (past imports and warm-up)
QUEUES = ("inbox", "states_queued", "deliveries_held", "controls_held", "in_flight")


@dataclass(frozen=True)
class Sample:
    """One process at one moment."""

    t_s: float
    role: str
    id: int
    rss_mb: float | None
    queues: dict[str, int]


def rss_mb(pid: int) -> float | None:
    """VmRSS of a process (MB), None once it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class HeartbeatWatch:
    """The newest heartbeat counters of every process of a run."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.latest: dict[tuple[str, int], dict[str, int]] = {}
        self._lock = threading.Lock()
        self.bus = ZenohBus(open_session(ZenohOptions(mode="client", connect=(endpoint,))), owns_session=True)
        self.bus.subscribe(KeySpace(run_id).status("*", "*"), self._on_status)

    def _on_status(self, _key: str, payload: bytes) -> None:
        try:
            msg = wire.decode(payload, wire.StatusMessage)
        except wire.WireError:
            return
        if msg.state == "running":
            with self._lock:
                self.latest[(msg.role, msg.id)] = dict(msg.counters)

    def counters(self, role: str, id_: int) -> dict[str, int]:
        with self._lock:
            return dict(self.latest.get((role, id_), {}))

    def close(self) -> None:
        self.bus.close()


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _mb(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def summarise(samples: list[Sample]) -> list[dict[str, Any]]:
    """Per process: RSS in the second and the last minute, its peak, the largest queue lengths, flat or not."""
    by_process: dict[tuple[str, int], list[Sample]] = defaultdict(list)
    for s in samples:
        by_process[(s.role, s.id)].append(s)
    out = []
    for (role, id_), rows in sorted(by_process.items()):
        end = rows[-1].t_s
        rss = [(s.t_s, s.rss_mb) for s in rows if s.rss_mb is not None]
        early = [m for t, m in rss if 60.0 <= t < 120.0] or [m for _, m in rss[:3]]
        late = [m for t, m in rss if t >= end - 60.0]
        e, last = _mean(early), _mean(late)
        out.append({"role": role, "id": id_, "rss_mb_second_minute": e, "rss_mb_last_minute": last,
                    "rss_mb_peak": max((m for _, m in rss), default=None),
                    "flat": None if e is None or last is None else last - e <= FLAT_MB,
                    **{f"max_{q}": max((s.queues.get(q, 0) for s in rows), default=0) for q in QUEUES}})
    return out


def write_outputs(out: Path, samples: list[Sample], summary: list[dict[str, Any]], run_dir: Path) -> None:
    with (out / "soak.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "role", "id", "rss_mb", *QUEUES])
        for s in samples:
            w.writerow([f"{s.t_s:.1f}", s.role, s.id, "" if s.rss_mb is None else f"{s.rss_mb:.1f}",
                        *(s.queues.get(q, "") for q in QUEUES)])
    lines = [f"# Soak: {run_dir}", "", "| process | RSS MB, 2nd minute | last minute | peak | flat | "
             + " | ".join(f"max {q}" for q in QUEUES) + " |", "|" + " --- |" * (5 + len(QUEUES))]
    for r in summary:
        lines.append(f"| {r['role']} {r['id']} | {_mb(r['rss_mb_second_minute'])} | {_mb(r['rss_mb_last_minute'])} | "
                     f"{_mb(r['rss_mb_peak'])} | {r['flat']} | " + " | ".join(str(r[f'max_{q}']) for q in QUEUES)
                     + " |")
    (out / "soak.md").write_text("\n".join(lines) + "\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The soak's options; anything after ``--`` goes to ``up`` as it is (``--scenario``, ``--set``, ...)."""
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of the realtime run (600)")
    parser.add_argument("--every", type=float, default=10.0, help="seconds between samples (10)")
    parser.add_argument("--out", type=Path, help="folder (default: runs/<UTC time>-soak)")
    parser.add_argument("up_args", nargs=argparse.REMAINDER, help="-- then options for up")


def run(ns: argparse.Namespace) -> int:
    """Run the soak; returns up's exit code."""
    check(ns.duration > 0, "--duration", f"must be > 0 s, got {ns.duration:g}")
    check(ns.every > 0, "--every", f"must be > 0 s, got {ns.every:g}")
    out = ns.out or stamped_folder("soak")  # made by up (out/run), after up has checked its input
    port, run_id = free_tcp_port(), f"soak-{os.getpid()}"
    extra = [a for a in ns.up_args if a != "--"]
    cmd = [sys.executable, "-m", "orchestrator", "up", "--clock", "realtime", "--duration", f"{ns.duration:g}",
           "--quiet", "--listen", f"tcp/127.0.0.1:{port}", "--run-id", run_id, "--out", str(out / "run"), *extra]
    up = subprocess.Popen(cmd, start_new_session=True)
    samples: list[Sample] = []
    watch: HeartbeatWatch | None = None
    t0 = time.monotonic()
    try:
        while up.poll() is None:
            manifest_path = out / "run" / "manifest.json"
            processes = json.loads(manifest_path.read_text()).get("processes", []) if manifest_path.exists() else []
            if processes and watch is None:
                watch = HeartbeatWatch(f"tcp/127.0.0.1:{port}", run_id)
            now = time.monotonic() - t0
            for p in processes:
                if p.get("pid") and p["role"] != "router":
                    counters = watch.counters(p["role"], p["id"]) if watch else {}
                    samples.append(Sample(now, p["role"], p["id"], rss_mb(p["pid"]),
                                          {q: int(counters[q]) for q in QUEUES if q in counters}))
            try:
                up.wait(timeout=ns.every)
            except subprocess.TimeoutExpired:
                pass
    except KeyboardInterrupt:
        os.killpg(up.pid, signal.SIGINT)
        up.wait()
    finally:
        if watch is not None:
            watch.close()
    if up.returncode == EXIT_CONFIG:  # up said which input it rejected, and wrote nothing: nor does the soak
        return EXIT_CONFIG
    summary = summarise(samples)
    out.mkdir(parents=True, exist_ok=True)
    write_outputs(out, samples, summary, out / "run")
    print((out / "soak.md").read_text())
    return up.returncode


__all__ = ["add_arguments", "run", "summarise"]
