"""Faults the run survives: a frozen agent (SIGSTOP) in a realtime run, a frozen orchestrator."""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from network import wire
from network.bus import KeySpace, ZenohBus, ZenohOptions, free_tcp_port, open_session
from orchestrator.metrics import formation_errors
from orchestrator.record import load_run
from tests.conftest import pid_alive, wait_for

pytestmark = pytest.mark.integration


class StepWatch:
    """The run's current step, from the plant's state messages of vehicle 1 (a subscriber of the test's own)."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.k = -1
        self._lock = threading.Lock()
        self.bus = ZenohBus(open_session(ZenohOptions(mode="client", connect=(endpoint,))), owns_session=True)
        self.bus.subscribe(KeySpace(run_id).state(1), self._on_state)

    def _on_state(self, _key: str, payload: bytes) -> None:
        k = wire.decode(payload, wire.StateMessage).k
        with self._lock:
            self.k = max(self.k, k)

    def at_least(self, k: int) -> bool:
        with self._lock:
            return self.k >= k

    def close(self) -> None:
        self.bus.close()


def _pid(manifest: dict, role: str, id_: int) -> int:
    return next(p["pid"] for p in manifest["processes"] if (p["role"], p["id"]) == (role, id_))


def test_a_frozen_agent_misses_its_deadlines_and_catches_up_without_stale_plans(cli, tmp_path: Path) -> None:
    """Agent 3 stopped (SIGSTOP) for 25 steps (5 s) of a realtime run: the plant holds its control, then flies the
    failsafe, and counts the misses; the run goes on; resumed (SIGCONT), the agent acts on the newest state (no
    plan of a step it slept through) and the formation takes its vehicle back."""
    port, run_id, run_dir = free_tcp_port(), "frozenagent", tmp_path / "frozen"
    up = cli("up", "--clock", "realtime", "--duration", "16", "--quiet", "--listen", f"tcp/127.0.0.1:{port}",
             "--run-id", run_id, out=run_dir)
    manifest = wait_for(lambda: (m := up.manifest()) and m.get("processes") and m, 60, "the processes")
    watch = StepWatch(f"tcp/127.0.0.1:{port}", run_id)
    try:
        wait_for(lambda: watch.at_least(25), 120, "step 25")
        agent = _pid(manifest, "agent", 3)
        os.kill(agent, signal.SIGSTOP)
        frozen_from = watch.k
        try:
            wait_for(lambda: watch.at_least(frozen_from + 25), 60, "25 steps with agent 3 frozen")
        finally:
            os.kill(agent, signal.SIGCONT)
        resumed_at = watch.k
    finally:
        watch.close()
    assert up.wait(300) == 0, up.output()[-3000:]
    m = json.loads((run_dir / "metrics.json").read_text())
    misses = {i: a["deadline_misses"] for i, a in m["per_agent"].items()}
    assert 20 <= misses["3"] <= 32, misses  # the frozen steps, plus the one or two it needs to catch up
    assert all(n <= 6 for i, n in misses.items() if i != "3"), misses
    # its vehicle flew the failsafe (level, no sink) from the 5th missed step on, not its last tilted thrust
    assert m["per_agent"]["3"]["failsafe_steps"] >= 15, m["per_agent"]["3"]
    # and the formation takes it back within 3 s of the resume (it drifted, but did not fall)
    rec = load_run(run_dir)
    fe = formation_errors(rec)
    after = np.abs(fe.distance_error_m[resumed_at + 15:, fe.followers.index(3)])
    assert after.size and after.max() < 0.3, after
    # no burst of stale plans: every plan agent 3 sent after the resume was for a step at or after it
    with (run_dir / "messages.csv").open(newline="") as fh:
        sent = sorted({int(r["sent_step"]) for r in csv.DictReader(fh) if r["src"] == "3"})
    slept_through = [k for k in sent if frozen_from + 2 < k < resumed_at - 1]
    assert not slept_through, f"plans of steps agent 3 slept through: {slept_through}"
    assert any(k >= resumed_at for k in sent), "agent 3 broadcast nothing after it was resumed"


def test_a_frozen_orchestrator_is_noticed_and_every_child_ends_by_itself(cli, tmp_path: Path) -> None:
    """SIGSTOP the orchestrator of a running lockstep run: its liveliness token lapses with its Zenoh lease, and the
    router, network, plant and agents end on their own (bounded) while it stays frozen."""
    port, run_id = free_tcp_port(), "frozenorch"
    up = cli("up", "--duration", "600", "--quiet", "--listen", f"tcp/127.0.0.1:{port}", "--run-id", run_id,
             out=tmp_path / "frozen-orchestrator")
    manifest = wait_for(lambda: (m := up.manifest()) and m.get("processes") and m, 60, "the processes")
    watch = StepWatch(f"tcp/127.0.0.1:{port}", run_id)
    try:
        wait_for(lambda: watch.at_least(10), 120, "step 10")
    finally:
        watch.close()
    children = [p["pid"] for p in manifest["processes"] if p.get("pid")]
    assert len(children) >= 8  # router, network, plant, five agents
    os.kill(up.proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        wait_for(lambda: not any(pid_alive(p) for p in children), 60, "every child to end by itself")
        ended_after = time.monotonic() - t0
    finally:
        os.kill(up.proc.pid, signal.SIGKILL)
    print(f"\nchildren of the frozen orchestrator ended {ended_after:.1f} s after the SIGSTOP")
