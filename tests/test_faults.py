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
from orchestrator.results.metrics import formation_errors
from orchestrator.results.record import load_run
from tests.conftest import pid_alive, wait_for

pytestmark = pytest.mark.integration


class StepWatch:
    """The run's current step, from the plant's step messages (a subscriber of the test's own)."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.k = -1
        self._lock = threading.Lock()
        self.bus = ZenohBus(open_session(ZenohOptions(mode="client", connect=(endpoint,))), owns_session=True)
        self.bus.subscribe(KeySpace(run_id).clock(), self._on_state)

    def _on_state(self, _key: str, payload: bytes) -> None:
        k = wire.decode(payload, wire.ClockMessage).k
        with self._lock:
            self.k = max(self.k, k)

    def at_least(self, k: int) -> bool:
        with self._lock:
            return self.k >= k

    def close(self) -> None:
        self.bus.close()


def wait_for_step(port: int, run_id: str, k: int, timeout_s: float = 120.0) -> None:
    """Until the run on the router at ``port`` has published the states of step k."""
    watch = StepWatch(f"tcp/127.0.0.1:{port}", run_id)
    try:
        wait_for(lambda: watch.at_least(k), timeout_s, f"step {k}")
    finally:
        watch.close()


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
    wait_for_step(port, run_id, 10)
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


def _agent_pid(up, vid: int) -> int | None:
    m = up.manifest() or {}
    return next((p["pid"] for p in m.get("processes", []) if (p["role"], p["id"]) == ("agent", vid)), None)


def test_a_killed_agent_is_restarted_and_the_formation_recovers(cli, tmp_path: Path) -> None:
    """--on-exit restart, lockstep: agent 3 SIGKILLed at step 120 is started again, fetches its slice, gets the
    state of the step the plant waits on, rejoins through the start-up rule with plans its neighbours take as
    newer; the run completes and metrics.json says when it died, its downtime and when the band was back."""
    port, run_id, run_dir = free_tcp_port(), "restart", tmp_path / "restart"
    up = cli("up", "--on-exit", "restart", "--duration", "40", "--quiet", "--listen", f"tcp/127.0.0.1:{port}",
             "--run-id", run_id, out=run_dir)
    wait_for(lambda: _agent_pid(up, 3), 60, "agent 3's pid")
    wait_for_step(port, run_id, 120)
    first = _agent_pid(up, 3)
    os.kill(first, signal.SIGKILL)
    wait_for(lambda: _agent_pid(up, 3) not in (None, first), 30, "agent 3 started again")
    assert up.wait(300) == 0, up.output()[-3000:]
    m = json.loads((run_dir / "metrics.json").read_text())
    (restart,) = m["faults"]["restarts"]
    assert (restart["role"], restart["id"], restart["exit_code"]) == ("agent", 3, -signal.SIGKILL)
    assert 115 <= restart["died_step"] <= 130 and 0 < restart["downtime_s"] < 20, restart
    assert restart["recovered_after_steps"] is not None and restart["recovered_after_steps"] < 60, restart
    manifest = json.loads((run_dir / "manifest.json").read_text())
    entry = next(p for p in manifest["processes"] if (p["role"], p["id"]) == ("agent", 3))
    assert entry["restarts"] == 1 and entry["exit_code"] == 0
    # its plans after the restart went on with higher seqs, and follower 5 took them (delivered, not discarded)
    rec = load_run(run_dir)
    after = sorted((p.seq, p.k) for p in rec.plans.values() if p.sender == 3 and p.k > restart["died_step"])
    before = max(p.seq for p in rec.plans.values() if p.sender == 3 and p.k <= restart["died_step"])
    assert after and after[0][0] > before
    assert m["per_agent"]["5"]["discarded"] == 0


def test_an_agent_that_keeps_dying_stops_the_run_naming_it(cli, tmp_path: Path) -> None:
    up = cli("up", "--on-exit", "restart", "--max-restarts", "2", "--duration", "600", "--quiet",
             out=tmp_path / "dying")
    wait_for(lambda: _agent_pid(up, 3), 60, "agent 3's pid")
    for _ in range(3):
        pid = wait_for(lambda: _agent_pid(up, 3), 60, "agent 3's pid")
        os.kill(pid, signal.SIGKILL)
        if _ in (0, 1):
            wait_for(lambda pid=pid: _agent_pid(up, 3) not in (None, pid), 30, "agent 3 started again")
    assert up.wait(120) == 3
    out = up.output()
    assert "agent 3 keeps dying" in out and "--max-restarts 2" in out, out[-2000:]


def test_a_restarted_agent_in_a_realtime_run_leaves_its_vehicle_on_held_controls_meanwhile(cli, tmp_path) -> None:
    """Realtime: the clock does not wait; the vehicle of the dead agent runs on its held control (then the
    failsafe), every missed step counted, and the formation is back in the band after the restart."""
    port, run_id, run_dir = free_tcp_port(), "restartrt", tmp_path / "restart-rt"
    up = cli("up", "--on-exit", "restart", "--clock", "realtime", "--duration", "24", "--quiet",
             "--listen", f"tcp/127.0.0.1:{port}", "--run-id", run_id, out=run_dir)
    wait_for(lambda: _agent_pid(up, 3), 60, "agent 3's pid")
    wait_for_step(port, run_id, 40)
    os.kill(_agent_pid(up, 3), signal.SIGKILL)
    assert up.wait(300) == 0, up.output()[-3000:]
    m = json.loads((run_dir / "metrics.json").read_text())
    (restart,) = m["faults"]["restarts"]
    misses = m["per_agent"]["3"]["deadline_misses"]
    assert misses >= 1 and misses >= restart["downtime_s"] / 0.2 - 2, (misses, restart)
    assert all(a["deadline_misses"] <= 6 for i, a in m["per_agent"].items() if i != "3")
    assert restart["recovered_after_steps"] is not None, restart
    print(f"\nrealtime restart: downtime {restart['downtime_s']:.2f} s, {misses} steps missed, band back after "
          f"{restart['recovered_after_steps']} steps")
