"""Across routers: a run whose agents sit behind a second Zenoh router (``up --routers N``, ``[deployment]``,
or a router started by hand with ``--connect``, as on a second host) computes the one-router run.

Each test has its own run folders (so its own run ids and router ports); the ``cli`` fixture kills what is
left of every process group it started and fails on leftovers.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from network.bus import free_tcp_port
from tests.conftest import harness_run, wait_for, without_timing

pytestmark = pytest.mark.integration

DURATION = "10"
ROUTER_ZID = re.compile(r"zenoh: router (\w+) listening on")
JOINED_VIA = re.compile(r"ready in run \S+ via router (\S+)")


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _log_match(path: Path, pattern: re.Pattern[str]) -> str:
    match = pattern.search(path.read_text(errors="replace"))
    assert match, f"{path.name} says nothing matching {pattern.pattern!r}"
    return match[1]


def _check_behind(run_dir: Path, placement: dict[int, int]) -> None:
    """The manifest places every process where ``placement`` says (network and plant behind router 0), each
    agent connects to its router's endpoint, and its log names the router it joined by the Zenoh id that router
    logged: the agent's session really is with that router."""
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "completed"
    endpoints = manifest["zenoh"]["routers"]
    assert len(endpoints) == max(placement.values()) + 1 and manifest["zenoh"]["endpoint"] == endpoints[0]
    procs = manifest["processes"]
    assert all(p["exit_code"] == 0 for p in procs), procs
    routers = {p["id"]: p for p in procs if p["role"] == "router"}
    assert sorted(routers) == list(range(len(endpoints))) and all(routers[r]["router"] == r for r in routers)
    for r, router in routers.items():
        assert router["command"][router["command"].index("--listen") + 1] == endpoints[r]
        if r:  # linked with router 0, the way a second host's router would be
            assert router["command"][router["command"].index("--connect") + 1] == endpoints[0]
            assert "linked with router(s)" in (run_dir / f"logs/router-{r}.log").read_text()
    zids = {r: _log_match(run_dir / f"logs/router-{r}.log", ROUTER_ZID) for r in routers}
    assert len(set(zids.values())) == len(zids)
    for p in procs:
        if p["role"] in ("network", "plant", "agent"):
            r = placement[p["id"]] if p["role"] == "agent" else 0
            assert p["router"] == r, p
            assert p["command"][p["command"].index("--connect") + 1] == endpoints[r]
            assert _log_match(run_dir / f"logs/{p['role']}-{p['id']}.log", JOINED_VIA) == zids[r], p


def test_agents_behind_a_second_router_compute_the_one_router_run(cli, tmp_path: Path) -> None:
    """One router, ``--routers 2`` (the default split: 1-3 behind router 0, 4-5 behind router 1), and three
    routers with the placement from the scenario key: the same metrics.json but its timing."""
    one, two, three = tmp_path / "one", tmp_path / "two", tmp_path / "three"
    assert cli("up", "--duration", DURATION, "--quiet", out=one).wait(300) == 0
    run = cli("up", "--duration", DURATION, "--quiet", "--routers", "2", out=two)
    assert run.wait(300) == 0, run.output()
    _check_behind(two, {1: 0, 2: 0, 3: 0, 4: 1, 5: 1})
    run = cli("up", "--duration", DURATION, "--quiet", "--routers", "3",
              "--set", "deployment.placement=[[4], [1, 5], [2, 3]]", out=three)
    assert run.wait(300) == 0, run.output()
    _check_behind(three, {4: 0, 1: 1, 5: 1, 2: 2, 3: 2})
    assert without_timing(_metrics(two)) == without_timing(_metrics(one))
    assert without_timing(_metrics(three)) == without_timing(_metrics(one))


def test_the_two_host_command_lines_on_one_machine(cli, tmp_path: Path) -> None:
    """docs/processes.md's two-host form on loopback: host A runs up with agents 4 and 5 external; host B runs its own
    router linked with A's and the two agents connected to B's router. The run equals the one-router run, and
    B's router ends by itself once the run is over."""
    port_a, port_b = free_tcp_port(), free_tcp_port()
    run_dir = tmp_path / "host-a"
    up = cli("up", "--duration", DURATION, "--quiet", "--listen", f"tcp/127.0.0.1:{port_a}", "--run-id", "twohost",
             "--external", "agent:4,agent:5", out=run_dir)
    wait_for(lambda: (up.manifest() or {}).get("zenoh", {}).get("endpoint"), 60, "host A's router endpoint")
    router_b = cli("--listen", f"tcp/127.0.0.1:{port_b}", "--connect", f"tcp/127.0.0.1:{port_a}",
                   "--run", "twohost", "--id", "1", module="orchestrator.router")
    agents = [cli("--id", i, "--connect", f"tcp/127.0.0.1:{port_b}", "--run", "twohost", module="agents")
              for i in ("4", "5")]
    if up.wait(300) != 0:  # the hand-started agents' words too (CI once saw agent 4 never ready)
        for agent in agents:
            if agent.proc.poll() is None:
                os.killpg(agent.proc.pid, signal.SIGKILL)
        words = "".join(f"\n--- agent {i}:\n{a.output()[-3000:]}" for i, a in zip("45", agents, strict=True))
        pytest.fail(up.output() + words)
    for agent in agents:
        assert agent.wait(30) == 0, agent.output()
    assert router_b.wait(30) == 0
    out_b = router_b.output()
    assert "linked with router(s)" in out_b and "the run is over and the orchestrator gone" in out_b, out_b
    zid_b = ROUTER_ZID.search(out_b)[1]  # type: ignore[index]
    for agent in agents:
        assert JOINED_VIA.search(agent.output())[1] == zid_b  # type: ignore[index]
    m = _metrics(run_dir)
    assert without_timing(m) == without_timing(harness_run("paper", "edmpc", duration_s=float(DURATION))[0])


@pytest.mark.parametrize(("args", "field"), [
    (["up", "--routers", "2", "--secure"], "--routers"),
    (["up", "--routers", "2", "--connect", "tcp/127.0.0.1:9"], "--routers"),
    (["up", "--routers", "2", "--set", "deployment.placement=[[1, 2], [3, 4]]"], "deployment.placement"),
    (["up", "--set", "deployment.placement=[[1, 2, 3], [4, 5]]"], "deployment.placement"),
    (["up", "--routers", "0"], "deployment.routers"),
    (["-m", "orchestrator.router", "--run", "x", "--listen", "tls/127.0.0.1:9", "--tls-dir", "missing",
      "--access-control", "missing", "--connect", "tls/127.0.0.1:8"], "--connect"),
    (["-m", "agents", "--id", "4", "--run", "x", "--connect", "tcp/127.0.0.1:9", "--join-timeout", "-1"],
     "--join-timeout"),
])
def test_bad_router_options_exit_2_naming_the_option(cli, tmp_path: Path, args: list[str], field: str) -> None:
    run = cli(*args[2:], module=args[1]) if args[0] == "-m" else cli(*args, out=tmp_path / "run")
    assert run.wait(60) == 2
    assert field in run.output()


_HANGING_CLOSE = """
import sys, threading
from network.bus import ZenohBus
ZenohBus.__exit__ = lambda self, *exc: threading.Event().wait()  # a close that never ends
from orchestrator import router
ns = router.parser().parse_args()
sys.exit(router.main(ns.listen, ns.run, ns.orphan_grace))
"""


def test_a_router_whose_close_hangs_exits_1_with_its_stacks_in_the_log(tmp_path: Path) -> None:
    """Told to stop, the router has CLOSE_TIMEOUT_S to close its session: past it, it writes where every thread
    was and exits 1, instead of waiting for the orchestrator's SIGKILL 10 s later (seen: 2 of 13 runs)."""
    from orchestrator.processes.launch import wait_line
    from orchestrator.router import CLOSE_TIMEOUT_S

    log_path = tmp_path / "router.log"
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen([sys.executable, "-c", _HANGING_CLOSE, "--listen",
                                 f"tcp/127.0.0.1:{free_tcp_port()}", "--run", f"hang-{os.getpid()}"],
                                stdout=subprocess.PIPE, stderr=log_file, start_new_session=True)
    try:
        assert wait_line(proc, b"ready", 30), log_path.read_text()
        proc.send_signal(signal.SIGTERM)
        stopped = time.monotonic()
        assert proc.wait(timeout=CLOSE_TIMEOUT_S + 20) == 1
        assert time.monotonic() - stopped >= CLOSE_TIMEOUT_S
        text = log_path.read_text()
        assert "most recent call first" in text and "<lambda>" in text, text[-2000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
