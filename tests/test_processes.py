"""The testbed as processes: `python -m orchestrator up` through Zenoh, its run folder, faults and bad input.

Each test starts the orchestrator in its own process group (the ``cli`` fixture) with its own run folder, so
its run id, key prefix and router port are its own; the fixture kills what is left and fails on leftovers.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from network import wire
from network.bus import KeySpace, ZenohBus, ZenohOptions, free_tcp_port, open_session
from orchestrator.processes.launch import _Group
from orchestrator.results.progress import PLAIN_EVERY_S
from tests.conftest import STACK_HEADER, harness_run, pid_alive, wait_for, without_timing

pytestmark = pytest.mark.integration

ROLES = ["router", "network", "plant", "agent", "agent", "agent", "agent", "agent"]
STATUS_LINE = re.compile(r"t = +[\d.]+ s  step +(?P<k>\d+)/(?P<steps>\d+)  formation \|error\| +(?:[\d.]+|n/a) m  "
                         r"solves +\d+  broadcasts +\d+  wall +(?P<wall>[\d.]+) s  in flight +\d+")


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _check_completed_run(run_dir: Path) -> dict:
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "completed"
    procs = manifest["processes"]
    assert [p["role"] for p in procs] == ROLES
    assert [p["id"] for p in procs if p["role"] == "agent"] == [1, 2, 3, 4, 5]
    assert len({p["pid"] for p in procs}) == len(procs)  # distinct processes
    assert all(p["exit_code"] == 0 for p in procs), procs
    assert manifest["zenoh"]["endpoint"].startswith("tcp/127.0.0.1:")
    assert manifest["zenoh"]["prefix"] == f"edmpc/{manifest['run_id']}"
    for name in ("metrics.json", "timeseries.csv", "messages.csv", "report.md", "top_view.png",
                 "formation_distance.png", "logs/agent-3.log", "logs/router-0.log"):
        assert (run_dir / name).exists(), name
    return manifest


@pytest.mark.parametrize("controller", ["edmpc", "dmpc", "decoupled", "consensus"])
def test_up_runs_the_60s_paper_scenario_like_the_in_memory_harness(cli, tmp_path: Path, controller: str) -> None:
    run_dir = tmp_path / "run"
    run = cli("up", "--controller", controller, "--quiet", out=run_dir)
    assert run.wait(600) == 0, run.output()
    assert "formation distance error" in run.output()
    manifest = _check_completed_run(run_dir)
    assert manifest["controller"] == controller and manifest["scenario"]["duration_s"] == 60.0
    # lockstep determinism across transports: Zenoh and the in-memory bus compute the same run
    assert without_timing(_metrics(run_dir)) == without_timing(harness_run("paper", controller)[0])
    if controller == "edmpc":
        log = pd.read_csv(run_dir / "messages.csv")
        delivered = log[log["dropped"] == 0]
        assert len(delivered) > 100 and delivered["delay_steps"].between(1, 4).all()
        for (_src, _dst), link in delivered.groupby(["src", "dst"]):
            link = link.sort_values("seq")
            assert link["delivered_step"].is_monotonic_increasing  # FIFO per link (Assumption 4)
        ts = pd.read_csv(run_dir / "timeseries.csv")
        assert len(ts) == 5 * 301 and set(ts["vehicle"]) == {1, 2, 3, 4, 5}


def _check_plain_progress(output: str, steps: int) -> None:
    """Piped, the live status is plain lines (no bar), one every PLAIN_EVERY_S at most and the final one, then
    the summary."""
    assert "\r" not in output
    lines = output.splitlines()
    status = [(i, m) for i, line in enumerate(lines) if (m := STATUS_LINE.fullmatch(line))]
    assert status, output
    walls = [float(m["wall"]) for _, m in status]
    assert all(b - a >= PLAIN_EVERY_S - 0.1 for a, b in zip(walls[:-2], walls[1:-1], strict=True)), walls  # 0.1 s
    k = [int(m["k"]) for _, m in status]
    assert k == sorted(k) and k[-1] == steps and all(int(m["steps"]) == steps for _, m in status)
    assert any("formation distance error" in line for line in lines[status[-1][0] + 1:]), output


def test_two_zenoh_runs_agree(cli, tmp_path: Path) -> None:
    """Two runs of the same scenario compute the same; the one that shows its progress (plain lines: the output
    is a pipe) too."""
    a, b = tmp_path / "a", tmp_path / "b"
    ra, rb = cli("up", "--duration", "20", "--quiet", out=a), cli("up", "--duration", "20", out=b)
    assert ra.wait(300) == 0 and rb.wait(300) == 0
    assert without_timing(_metrics(a)) == without_timing(_metrics(b))
    assert "formation |error|" not in ra.output()
    _check_plain_progress(rb.output(), steps=100)


def test_realtime_run_completes_on_the_wall_clock(cli, tmp_path: Path) -> None:
    run_dir = tmp_path / "rt"
    run = cli("up", "--clock", "realtime", "--duration", "20", "--quiet", out=run_dir)
    assert run.wait(300) == 0, run.output()
    _check_completed_run(run_dir)
    m = _metrics(run_dir)
    assert m["timing"]["wall_s"] >= 19.0  # paced by the wall clock, 0.2 s a step
    for agent in m["per_agent"].values():
        assert agent["deadline_misses"] >= 0  # counted and reported for every agent
    assert m["steps"] == 100 and m["nan_count"] == 0


def test_a_hand_started_agent_joins_the_run(cli, tmp_path: Path) -> None:
    port = free_tcp_port()
    run_dir = tmp_path / "ext"
    up = cli("up", "--duration", "20", "--quiet", "--listen", f"tcp/127.0.0.1:{port}", "--run-id", "handmade",
             "--external", "agent:3", out=run_dir)
    wait_for(lambda: (up.manifest() or {}).get("zenoh", {}).get("endpoint"), 60, "the router endpoint")
    agent = cli("--id", "3", "--connect", f"tcp/127.0.0.1:{port}", "--run", "handmade", module="agents")
    assert up.wait(300) == 0, up.output()
    assert agent.wait(30) == 0, agent.output()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    ext = [p for p in manifest["processes"] if p["role"] == "agent" and p["id"] == 3]
    assert ext and ext[0]["external"]
    m = _metrics(run_dir)
    assert without_timing(m) == without_timing(harness_run("paper", "edmpc", duration_s=20.0)[0])


def _on_step(endpoint: str, run_id: str, k_min: int) -> tuple[ZenohBus, threading.Event]:
    """A session on the run's router and an event set once the plant publishes step ``k_min``."""
    bus = ZenohBus(open_session(ZenohOptions(mode="client", connect=(endpoint,))), owns_session=True)
    reached = threading.Event()

    def on_state(_key: str, payload: bytes) -> None:
        if wire.decode(payload, wire.ClockMessage).k >= k_min:
            reached.set()

    bus.subscribe(KeySpace(run_id).clock(), on_state)
    return bus, reached


def _running(run) -> tuple[str, str]:  # noqa: ANN001
    m = wait_for(lambda: (m := run.manifest()) and m["zenoh"]["endpoint"] and m, 60, "the run to start")
    return m["zenoh"]["endpoint"], m["run_id"]


def _wait_until_step(run, k: int) -> None:  # noqa: ANN001
    """Block until the run's plant has published step ``k`` (an event on the run's own keys)."""
    bus, reached = _on_step(*_running(run), k)
    with bus:
        assert reached.wait(120), f"the run did not reach step {k}"


def _junk(keys: KeySpace) -> list[tuple[str, bytes]]:
    good_plan = wire.PlanMessage(id=1, seq=1000, k=3, states=np.zeros((37, 12)),
                                 frames=np.repeat(np.eye(3)[None], 37, axis=0), genuine=26)
    body = wire.encode(good_plan)
    spoofed = wire.encode(wire.PlanMessage(id=2, seq=5000, k=3, states=np.zeros((37, 12)),
                                           frames=np.repeat(np.eye(3)[None], 37, axis=0), genuine=26))
    bad_version = body.replace(b"\xa1v" + bytes([wire.VERSION]), b"\xa1v\x07", 1)
    assert bad_version != body
    huge = b"\x00" * (wire.MAX_MESSAGE_BYTES + 10)
    ctrl_spoof = wire.encode(wire.ControlMessage(id=3, seq=1, k=5, thrust=np.full(4, 15.0)))
    nan_state = wire.encode(wire.ClockMessage(id=0, seq=5, k=5, vehicles=np.array([3]), states=np.zeros((1, 12)))
                            ).replace(np.zeros(12).tobytes(), np.full(12, np.nan).tobytes())
    return [
        (keys.tx(1), spoofed), (keys.tx(1), b"\x93junk"), (keys.tx(1), bad_version), (keys.tx(1), huge),
        (keys.rx(2, 1), spoofed), (keys.rx(2, 1), b"garbage"), (keys.rx(4, 2), bad_version),
        (keys.clock(), nan_state), (keys.clock(), b"\xc1"), (keys.ctrl(2), ctrl_spoof), (keys.ctrl(2), b"x"),
        (keys.clock(), b"\x81\xa1v\x01"), (keys.deliveries(), b"\xff\xff"),
    ]


def test_junk_traffic_is_rejected_and_changes_nothing(cli, tmp_path: Path) -> None:
    run_dir = tmp_path / "junk"
    run = cli("up", "--quiet", out=run_dir)
    endpoint, run_id = _running(run)
    bus, reached = _on_step(endpoint, run_id, 10)
    junk = _junk(KeySpace(run_id))
    with bus:  # open until the run ends: closing a session can drop what it has not sent yet
        assert reached.wait(120), "the run did not reach step 10"
        for _ in range(3):
            for key, payload in junk:
                bus.publish(key, payload)
        assert run.wait(300) == 0, run.output()
    m, clean = _metrics(run_dir), harness_run("paper", "edmpc")[0]
    # who counts what: the network (tx, and the ctrl of every agent on a link), agents 2 and 4 (their rx
    # keys), every agent (the clock and the deliveries keys), the plant (ctrl); the recorder drops junk without a
    # count in metrics.json
    by_agents = sum({"rx": 1, "clock": 5, "deliveries": 5}.get(key.split("/")[2], 0) for key, _ in junk)
    by_others = sum({"tx": 1, "ctrl": 2}.get(key.split("/")[2], 0) for key, _ in junk)
    # network.rejected: the agents' counts and the network's and the plant's
    per_agent = {i: a["rejected"] for i, a in m["per_agent"].items()}
    assert m["network"]["rejected"] == 3 * (by_agents + by_others), per_agent
    assert m["totals"]["rejected"] == 3 * by_agents
    assert m["formation"] == clean["formation"]
    for key in ("solves", "broadcasts", "bytes_sent"):
        assert m["totals"][key] == clean["totals"][key]
    assert m["network"]["delivered"] == clean["network"]["delivered"]
    assert m["min_separation_m"] == clean["min_separation_m"]


def test_killing_an_agent_ends_the_run_with_exit_3(cli, tmp_path: Path) -> None:
    run_dir = tmp_path / "kill"
    run = cli("up", "--quiet", out=run_dir)
    _wait_until_step(run, 20)
    victim = next(p for p in run.manifest()["processes"] if p["role"] == "agent" and p["id"] == 3)
    os.kill(victim["pid"], signal.SIGKILL)
    assert run.wait(30) == 3, run.output()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "failed" and "agent 3" in manifest["failure"]
    assert "-9" in manifest["failure"]
    pids = [p["pid"] for p in manifest["processes"]]
    wait_for(lambda: not any(pid_alive(p) for p in pids), 15, "every process of the run to end")


def test_a_killed_orchestrator_leaves_no_process_behind(cli, tmp_path: Path) -> None:
    run = cli("up", "--quiet", out=tmp_path / "orphans")
    _wait_until_step(run, 5)
    pids = run.child_pids()
    os.kill(run.proc.pid, signal.SIGKILL)  # only the orchestrator; its children are in their own group
    run.proc.wait()
    wait_for(lambda: not any(pid_alive(p) for p in pids), 20, "the orphaned processes to end by themselves")


_ENDED_BY_SIGTERM = """
import signal, sys, time
def ended(*_):
    open(sys.argv[1], "w").write(repr(time.monotonic()))
    sys.exit(0)
signal.signal(signal.SIGTERM, ended)
time.sleep(60)
"""
_EXITS_AFTER = "import sys, time; time.sleep(float(sys.argv[2])); open(sys.argv[1], 'w').write(repr(time.monotonic()))"


def test_the_autopilots_are_ended_once_the_plant_is_gone_and_the_router_last(tmp_path: Path) -> None:
    """The stop order (orchestrator.processes.launch): a signalled child with end_after (PX4, whose simulator link
    spins on a closed socket once the plant is gone) gets SIGTERM as soon as the plant has exited, not after the
    slowest agent; the router only after everyone else."""
    group = _Group(tmp_path)
    at = {name: tmp_path / name for name in ("plant", "agent", "px4", "router")}
    try:
        group.spawn("router", 0, [sys.executable, "-c", _ENDED_BY_SIGTERM, str(at["router"])], signalled=True)
        group.spawn("px4", 1, [sys.executable, "-c", _ENDED_BY_SIGTERM, str(at["px4"])], signalled=True,
                    end_after="plant")
        group.spawn("plant", 0, [sys.executable, "-c", _EXITS_AFTER, str(at["plant"]), "0.5"])
        group.spawn("agent", 1, [sys.executable, "-c", _EXITS_AFTER, str(at["agent"]), "3"])
        group.stop(20.0)
    finally:
        if group.pgid is not None and pid_alive(group.pgid):
            os.killpg(group.pgid, signal.SIGKILL)
    t = {name: float(path.read_text()) for name, path in at.items()}
    assert t["plant"] < t["px4"] < t["agent"] < t["router"], t
    assert [c.exit_code for c in group.children] == [0, 0, 0, 0]


def test_a_plant_landing_its_vehicles_is_given_its_stop_allowance_and_the_others_are_not(tmp_path: Path) -> None:
    """After a stop, the hil plant lands the vehicles in lockstep first (``px4.land_wall_timeout_s``): it is waited
    for that much longer than the stop timeout, while an agent that outlives the timeout is killed."""
    group = _Group(tmp_path)
    at = {name: tmp_path / name for name in ("plant", "agent")}
    try:
        group.spawn("plant", 0, [sys.executable, "-c", _EXITS_AFTER, str(at["plant"]), "2.5"], stop_allowance_s=5.0)
        group.spawn("agent", 1, [sys.executable, "-c", _EXITS_AFTER, str(at["agent"]), "4"])
        group.stop(1.0)
    finally:
        if group.pgid is not None and pid_alive(group.pgid):
            os.killpg(group.pgid, signal.SIGKILL)
    assert at["plant"].exists() and not at["agent"].exists()
    assert [c.exit_code for c in group.children] == [0, -signal.SIGKILL]


class _StepClock:
    """The wall time at which each step's states reached a session of the run (as the recorder's)."""

    def __init__(self, endpoint: str, run_id: str, k_min: int) -> None:
        self.arrived: dict[int, float] = {}
        self.reached = threading.Event()
        self.bus = ZenohBus(open_session(ZenohOptions(mode="client", connect=(endpoint,))), owns_session=True)

        def on_state(_key: str, payload: bytes) -> None:
            k = wire.decode(payload, wire.ClockMessage).k
            self.arrived.setdefault(k, time.monotonic())
            if k >= k_min:
                self.reached.set()

        self.bus.subscribe(KeySpace(run_id).clock(), on_state)

    def last_before(self, t: float) -> int:
        return max((k for k, at in dict(self.arrived).items() if at <= t), default=-1)


def test_a_killed_orchestrators_run_is_rebuilt_from_its_journal(cli, tmp_path: Path) -> None:
    """SIGKILL the orchestrator of a lockstep run mid-way; its children stop by themselves; ``report`` rebuilds
    the folder from journal.msgpack, equal to a clean run on the steps it covers, losing at most ~1 s."""
    from orchestrator.results.journal import FLUSH_INTERVAL_S
    from orchestrator.results.record import EXTRA_FIELDS, load_run
    from orchestrator.results.scene import link_end_step

    run_dir = tmp_path / "killed"
    run = cli("up", "--quiet", out=run_dir)
    clock = _StepClock(*_running(run), k_min=60)
    with clock.bus:
        assert clock.reached.wait(120), "the run did not reach step 60"
        journal = run_dir / "journal.msgpack"
        wait_for(lambda: journal.exists() and journal.stat().st_size > 100_000, 30, "the journal to fill")
        pids = run.child_pids()
        t_kill = time.monotonic()
        os.kill(run.proc.pid, signal.SIGKILL)  # the orchestrator only: its children are in their own group
        run.proc.wait()
        wait_for(lambda: not any(pid_alive(p) for p in pids), 20, "the orphaned processes to end by themselves")
    assert json.loads((run_dir / "manifest.json").read_text())["status"] == "running"
    rep = cli("report", str(run_dir))
    assert rep.wait(120) == 0, rep.output()

    manifest, m = json.loads((run_dir / "manifest.json").read_text()), _metrics(run_dir)
    rec, clean = load_run(run_dir), harness_run("paper", "edmpc")[1]
    n = rec.steps_recorded
    assert manifest["status"] == "killed" and manifest["recovered"]["steps_complete"] == n == m["steps"]
    assert m["recovered"]["steps"] == 300 and 0 < n < 300
    assert "Rebuilt from `journal.msgpack`" in (run_dir / "report.md").read_text()
    for name in ("timeseries.csv", "messages.csv", "plans.npz", "recording.json", "run.mcap", "top_view.png"):
        assert (run_dir / name).exists(), name
    # the rebuilt recording is the clean run's on the steps it covers (solve times are wall clock)
    assert np.array_equal(rec.states[: n + 1], clean.states[: n + 1])
    for name in ("thrust", "reference", "triggered", "reasons"):
        assert np.array_equal(getattr(rec, name)[:n], getattr(clean, name)[:n]), name
    for name in set(EXTRA_FIELDS) - {"solve_ms"}:
        assert np.array_equal(rec.telemetry[name][:n], clean.telemetry[name][:n]), name
    assert {key: p.k for key, p in rec.plans.items() if p.k < n} == {key: p.k for key, p in clean.plans.items()
                                                                      if p.k < n}
    assert ({key for key, r in rec.links.items() if link_end_step(r) < n}
            == {key for key, r in clean.links.items() if link_end_step(r) < n})
    # what the kill lost: the steps that had reached the run's sessions but not the journal
    published = clock.last_before(t_kill)
    lost_s = t_kill - clock.arrived[n + 1] if n < published else 0.0
    after = max(clock.arrived) - published
    print(f"SIGKILL at step {published}: the journal kept steps 0..{n}, lost {published - n} steps = "
          f"{lost_s * 1e3:.1f} ms of the run's wall time (flush interval {FLUSH_INTERVAL_S} s, "
          f"{manifest['recovered']['torn_bytes']} torn bytes); the orphans made {after} more steps before stopping")
    assert lost_s <= 2 * FLUSH_INTERVAL_S


def test_ctrl_c_stops_the_run_and_keeps_what_was_recorded(cli, tmp_path: Path) -> None:
    run_dir = tmp_path / "int"
    run = cli("up", "--quiet", out=run_dir)
    _wait_until_step(run, 20)
    run.proc.send_signal(signal.SIGINT)
    assert run.wait(60) == 130, run.output()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["ended_at"]
    m = _metrics(run_dir)
    assert 0 < m["steps"] < 300  # the recorder may trail the test's own view of step 20 by a step or two
    assert (run_dir / "timeseries.csv").exists()


def test_sigusr1_writes_every_process_stack_to_its_log_and_the_run_goes_on(cli, tmp_path: Path) -> None:
    """``kill -USR1 PID`` on a run that seems to hang (common.stacks): each process says where its threads are,
    in its log (the orchestrator on its stderr), and none of them stops for it."""
    run_dir = tmp_path / "usr1"
    run = cli("up", "--quiet", out=run_dir)
    _wait_until_step(run, 20)
    dumped = run.dump_stacks()
    assert sorted(log.name for log in dumped) == sorted(f"{p['role']}-{p['id']}.log"
                                                        for p in run.manifest()["processes"]), dumped
    agent = (run_dir / "logs" / "agent-1.log").read_text()
    assert "agents/node.py" in agent.split(STACK_HEADER, 1)[1], agent[-3000:]  # its own frames, not only Zenoh's
    assert run.wait(120) == 0
    out = run.output()
    assert STACK_HEADER in out and "orchestrator/processes/launch.py" in out, out[-3000:]
    _check_completed_run(run_dir)


def test_a_run_past_a_tests_time_limit_fails_it_with_every_process_stack(cli, tmp_path: Path) -> None:
    """What a CLI test says when the run it waits for does not end in time (tests/conftest.py ``Cli.wait``): the
    stacks of the run's processes and its logs' ends, the run interrupted as Ctrl-C does."""
    run = cli("up", "--quiet", out=tmp_path / "late")
    _wait_until_step(run, 5)
    with pytest.raises(pytest.fail.Exception) as failed:
        run.wait(0.01)
    message = str(failed.value)
    assert "did not finish within 0 s" in message and "--- agent-1.log:" in message, message[-3000:]
    assert message.count(STACK_HEADER) >= 2, message[-3000:]  # the orchestrator's own and its processes'
    assert run.proc.returncode == 130


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--set", "ocp.horizon_steps=0"], "ocp.horizon_steps"),
        (["--set", "trigger.zeta=2"], "trigger.zeta"),
        (["--delay-profile", "warp:factor=9"], "network.profile"),
        (["--scenario", "no-such-scenario"], "scenario"),
        (["--set", "disturbance.gusts.4.t0_s=1"], "disturbance.gusts"),
        (["--external", "drone:1"], "--external"),
        (["--external", "agent:²"], "--external"),  # a digit to str.isdigit, not to int()
        (["--external", "agent:9"], "--external: agent:9 is no process of scenario 'paper' (it has agents 1, 2"),
        (["--external", "plant:1"], "--external: plant:1 is no process"),
    ],
)
def test_bad_input_exits_2_naming_the_field(args: list[str], field: str, tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "orchestrator", "up", *args, "--out", str(tmp_path / "bad")],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert field in out.stderr
    assert not (tmp_path / "bad").exists()  # nothing written, not even the folder


@pytest.mark.parametrize(
    ("make", "args", "message"),
    [
        (None, ["report", "{d}"], "RUN_DIR: {d} does not exist: a run folder is what up writes"),
        (None, ["up", "--from", "{d}"], "--from: {d} does not exist: a run folder is what up writes"),
        ("stress.csv", ["report", "{d}"], "RUN_DIR: {d} is a stress sweep's folder (stress.csv), not a run folder: "
                                          "its runs are the folders in {d}/runs"),
        ("a/manifest.json", ["report", "{d}"], "RUN_DIR: {d} is not a run folder (no manifest.json) but holds run "
                                               "folders: {d}/a"),
        ("notes.txt", ["up", "--from", "{d}"], "--from: {d} is not a run folder (no manifest.json)"),
    ],
)
def test_a_folder_that_is_no_run_folder_is_named_with_what_it_is(make: str | None, args: list[str], message: str,
                                                                  tmp_path: Path) -> None:
    folder = tmp_path / "folder"
    if make is not None:
        (folder / make).parent.mkdir(parents=True, exist_ok=True)
        (folder / make).write_text("{}")
    argv = [a.format(d=folder) for a in args]
    out = subprocess.run([sys.executable, "-m", "orchestrator", *argv], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert f"error: {message.format(d=folder)}" in out.stderr
    assert "Errno" not in out.stderr


def test_a_compare_whose_input_is_rejected_writes_nothing(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "orchestrator", "compare", "--routers", "2", "--connect",
                          "tcp/127.0.0.1:1", "--controllers", "edmpc", "--out", str(tmp_path / "cmp")],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "--routers: --connect joins an existing router" in out.stderr
    assert not (tmp_path / "cmp").exists()


def test_a_run_folder_that_cannot_be_written_exits_2_before_anything_starts(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    out = subprocess.run([sys.executable, "-m", "orchestrator", "up", "--out", str(tmp_path / "a-file" / "run")],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert f"--out: cannot write the run folder {tmp_path / 'a-file' / 'run'}: Not a directory" in out.stderr


def test_compare_report_and_rerun_from_a_manifest(cli, tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    run = cli("compare", "--duration", "20", "--quiet", out=out)
    assert run.wait(600) == 0
    printed = run.output()
    assert f"compare 1/5: edmpc on paper (seed 0) -> {out / 'edmpc'}" in printed, printed  # which one it runs
    table = (out / "comparison.md").read_text()
    assert table.startswith("# Comparison\n\nscenario paper, seed 0, 20 s, delay profile uniform:min=1,max=4")
    for controller in ("edmpc", "dmpc", "decoupled"):
        assert controller in table
        _check_completed_run(out / controller)
    assert "of DMPC" in table
    edmpc = _metrics(out / "edmpc")
    assert edmpc["totals"]["solves"] < _metrics(out / "dmpc")["totals"]["solves"]
    # report RUN_DIR rebuilds the figures and the report from the folder alone
    (out / "edmpc" / "report.md").unlink()
    (out / "edmpc" / "top_view.png").unlink()
    rep = cli("report", str(out / "edmpc"))
    assert rep.wait(120) == 0, rep.output()
    assert (out / "edmpc" / "report.md").exists() and (out / "edmpc" / "top_view.png").exists()
    # report of the compare folder rebuilds every run's report and comparison.md, the same table
    (out / "compare_distance_error.png").unlink()
    (out / "dmpc" / "report.md").unlink()
    rep = cli("report", str(out))
    assert rep.wait(300) == 0, rep.output()
    assert (out / "comparison.md").read_text() == table and (out / "compare_distance_error.png").exists()
    assert (out / "dmpc" / "report.md").exists()
    # up --from re-runs the manifest: the same scenario, seed and controller give the same metrics
    again = cli("up", "--from", str(out / "dmpc"), "--quiet", out=tmp_path / "again")
    assert again.wait(600) == 0, again.output()
    assert without_timing(_metrics(tmp_path / "again")) == without_timing(_metrics(out / "dmpc"))


def test_a_slow_agent_never_stalls_the_realtime_clock(cli, tmp_path: Path, monkeypatch) -> None:
    """Agent 3 takes 0.5 s a step (the period is 0.2 s): its controls miss their deadlines, counted, and the
    plant keeps its wall-clock steps; the others are on time."""
    port = free_tcp_port()
    run_dir = tmp_path / "slow"
    up = cli("up", "--clock", "realtime", "--duration", "8", "--quiet", "--listen", f"tcp/127.0.0.1:{port}",
             "--run-id", "slowagent", "--external", "agent:3", out=run_dir)
    wait_for(lambda: (up.manifest() or {}).get("zenoh", {}).get("endpoint"), 60, "the router endpoint")
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parents[1]))  # tests.slow_agent from tmp_path
    agent = cli("--id", "3", "--connect", f"tcp/127.0.0.1:{port}", "--run", "slowagent", module="tests.slow_agent")
    assert up.wait(300) == 0, up.output()
    assert agent.wait(30) == 0, agent.output()
    m = _metrics(run_dir)
    assert m["steps"] == 40
    assert m["timing"]["wall_s"] < 8 * 1.25  # the clock kept its pace (8 s of steps), it did not wait
    misses = {i: a["deadline_misses"] for i, a in m["per_agent"].items()}
    assert misses["3"] >= 20, misses  # at most one control in two or three steps arrives in time
    assert all(n <= 4 for i, n in misses.items() if i != "3"), misses
