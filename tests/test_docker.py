"""docker/ without Docker: the compose files and the Dockerfile checked, the sim compose's command lines run.

The unit tests need no Docker engine. They parse both compose files (PyYAML, which merges the files' anchors
as Compose does) and check every command of ours with the real argument parser of its module, the wiring
between the services, and the Dockerfile against pyproject. The integration test runs the command lines of
``compose.sim.yaml`` as processes on the loopback, the router's address translated from ``router`` to 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from network.bus import free_tcp_port
from network.runtime import process_parser
from orchestrator.processes.launch import wait_line

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE_FILES = ("compose.yaml", "compose.sim.yaml")
OUR_IMAGE = "edmpc-sil:latest"
ENDPOINT = "tcp/router:7447"
RUN_ID = "sil"
AGENT_IDS = (1, 2, 3, 4, 5)
PX4_MOUNT = "/opt/px4-sitl"
BUILD = {"context": "..", "dockerfile": "docker/Dockerfile",
         "args": {"BASE_IMAGE": "${EDMPC_BASE_IMAGE:-python:3.11-slim}"}}


def compose(name: str) -> dict[str, Any]:
    data = yaml.safe_load((DOCKER / name).read_text())  # merges the anchors' <<: as Compose does
    assert isinstance(data, dict) and isinstance(data.get("services"), dict), name
    return data


def ours(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in data["services"].items() if svc.get("image") == OUR_IMAGE}


# ---------------------------------------------------------------------------------------------------------
# Commands against the real parsers


def parse(module: str, args: list[str]) -> argparse.Namespace:
    """``args`` parsed by the parser of ``python -m module``; an argparse error fails the test."""
    from orchestrator import px4_sitl, router
    from orchestrator.__main__ import _parser

    parsers = {
        "orchestrator": _parser,
        "orchestrator.router": router.parser,
        "network": lambda: process_parser("network", "", False),
        "plant": lambda: process_parser("plant", "", False),
        "agents": lambda: process_parser("agents", "", with_id=True),
        "orchestrator.px4_sitl": px4_sitl.parser,
    }
    assert module in parsers, f"{module} is not a module of ours"
    try:
        return parsers[module]().parse_args(args)
    except SystemExit as exc:
        pytest.fail(f"python -m {module} {' '.join(args)}: argparse exit {exc.code}")


def service_commands() -> list[tuple[str, str, list[str]]]:
    return [(f, name, svc["command"]) for f in COMPOSE_FILES for name, svc in ours(compose(f)).items()]


@pytest.mark.unit
@pytest.mark.parametrize(("file", "service", "command"), service_commands(),
                         ids=[f"{f}:{s}" for f, s, _ in service_commands()])
def test_command_parses(file: str, service: str, command: list[str]) -> None:
    ns = parse(command[0], command[1:])
    if command[0] == "orchestrator":
        from orchestrator.__main__ import _external

        assert ns.command == "up"
        assert _external(ns.external)  # the --external syntax the orchestrator accepts
        assert (ns.connect, ns.run_id) == (ENDPOINT, RUN_ID)
    elif command[0] == "orchestrator.router":
        assert (ns.listen, ns.run) == ("tcp/0.0.0.0:7447", RUN_ID)
    elif command[0] == "orchestrator.px4_sitl":
        assert (ns.run, ns.connect, ns.sitl) == (RUN_ID, [ENDPOINT], Path(PX4_MOUNT))
    else:
        assert (ns.run, ns.connect) == (RUN_ID, [ENDPOINT])


@pytest.mark.unit
def test_the_parsers_refuse_what_they_should() -> None:
    """The checks above can fail: a wrong option is an argparse error."""
    for module, args in (("agents", ["--run", "sil", "--connect", ENDPOINT]),  # no --id
                         ("plant", ["--run", "sil", "--bogus"]),
                         ("orchestrator", ["up", "--plant", "gazebo"]),
                         ("orchestrator.router", ["--run", "sil"])):  # no --listen
        with pytest.raises(pytest.fail.Exception):
            parse(module, args)


# ---------------------------------------------------------------------------------------------------------
# Wiring


@pytest.mark.unit
@pytest.mark.parametrize("file", COMPOSE_FILES)
def test_services_are_wired(file: str) -> None:
    from orchestrator.__main__ import _external
    from orchestrator.scenarios import load_scenario

    data = compose(file)
    services = data["services"]
    mine = ours(data)
    px4 = file == "compose.yaml"
    expected = {"router", "orchestrator", "network", "plant", *(f"agent-{i}" for i in AGENT_IDS),
                *(f"px4-{i}" for i in AGENT_IDS if px4)}
    assert set(mine) == set(services) == expected  # one image for every process, the autopilots' too
    assert "name" not in data, "Compose 1.29 refuses a top-level name"
    for name, svc in mine.items():
        assert svc["build"] == BUILD, name
        for dep, spec in (svc.get("depends_on") or {}).items():
            assert dep in services and spec["condition"] in ("service_healthy", "service_started"), name
        if name != "router" and not name.startswith("px4-"):
            assert svc["depends_on"]["router"]["condition"] == "service_healthy", name
    for i in AGENT_IDS:
        ns = parse("agents", mine[f"agent-{i}"]["command"][1:])
        assert ns.id == i
        assert mine[f"agent-{i}"]["volumes"] == ["jit-cache:/root/.cache/edmpc-sil"]
    assert data["volumes"] == {"jit-cache": None}
    for name, svc in services.items():
        for dep in svc.get("depends_on") or {}:
            assert dep in services, (name, dep)
    # the health check probes the port the router listens on
    listen_port = mine["router"]["command"][mine["router"]["command"].index("--listen") + 1].rsplit(":", 1)[1]
    assert "7447), 1)" in mine["router"]["healthcheck"]["test"][-1] and listen_port == "7447"
    # the orchestrator waits for exactly the processes the compose file starts, and they are the scenario's
    orch = parse("orchestrator", mine["orchestrator"]["command"][1:])
    external = set(_external(orch.external))
    assert external == {("network", 0), ("plant", 0), *(("agent", i) for i in AGENT_IDS)}
    sc = load_scenario(orch.scenario, plant=orch.plant, clock=orch.clock)
    assert {v.id for v in sc.vehicles} == set(AGENT_IDS)
    assert (orch.plant, orch.clock) == (("px4", "lockstep") if px4 else ("sim", "lockstep"))
    assert sc.px4.simulator == "hil"  # the PX4 run: the plant as PX4's simulator, in lockstep
    assert mine["orchestrator"]["volumes"] == ["${EDMPC_RUNS:-../runs}:/app/runs"]
    assert mine["orchestrator"]["stop_grace_period"] == "60s"


@pytest.mark.unit
def test_every_vehicle_has_its_autopilot_beside_the_plant() -> None:
    """px4-i starts vehicle i's PX4 (``autopilots`` picks its instance from the plant's address for i), in the
    plant's network, so that PX4's simulator link to 127.0.0.1:4560+i-1 and its MAVLink to 127.0.0.1:14540+i-1
    reach the plant as outside Docker."""
    from orchestrator.scenarios import load_scenario, resolve

    services = compose("compose.yaml")["services"]
    plant = resolve(load_scenario("paper", plant="px4")).plant
    assert sorted(n for n in services if n.startswith("px4-")) == [f"px4-{v.id}" for v in plant.vehicles]
    for v in plant.vehicles:
        svc = services[f"px4-{v.id}"]
        assert parse("orchestrator.px4_sitl", svc["command"][1:]).id == v.id
        assert svc["network_mode"] == "service:plant"
        assert svc["depends_on"] == {"plant": {"condition": "service_started"}}
        assert svc["volumes"] == [f"${{EDMPC_PX4_SITL:-../../shared/px4-sitl}}:{PX4_MOUNT}:ro"]


@pytest.mark.unit
def test_the_two_runs_differ_only_in_plant_and_clock() -> None:
    px4, sim = ours(compose("compose.yaml")), ours(compose("compose.sim.yaml"))
    for name in sim:
        a, b = px4[name], sim[name]
        if name == "orchestrator":  # both in lockstep: the PX4 run has the plant as PX4's simulator
            strip = {"px4", "sim"}
            assert [x for x in a["command"] if x not in strip] == [x for x in b["command"] if x not in strip]
        else:
            assert a == b, name


@pytest.mark.unit
def test_the_scripts_parse() -> None:
    for script in ("base-image.sh", "wheelhouse.sh"):
        assert subprocess.run(["bash", "-n", str(DOCKER / script)], timeout=30).returncode == 0, script


@pytest.mark.unit
def test_dockerfile_builds_the_package() -> None:
    lines = [ln.strip() for ln in (DOCKER / "Dockerfile").read_text().splitlines()]
    assert "ARG BASE_IMAGE=python:3.11-slim" in lines and "FROM ${BASE_IMAGE} AS base" in lines
    assert 'ENTRYPOINT ["python", "-m"]' in lines
    assert "COPY docker/wheelhouse /tmp/wheelhouse" in lines and "&& pip install $offline ." in lines
    copied = set()
    for ln in lines:
        if ln.startswith("COPY ") and not ln.startswith("COPY --from="):  # a stage, not the context
            *sources, _dest = ln.split()[1:]
            for src in sources:
                assert (ROOT / src).exists(), f"COPY {src}: not in the repository"
                copied.add(src)
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = {p.rstrip("*") for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    assert packages <= copied, f"packages not copied into the image: {packages - copied}"
    assert {"pyproject.toml", pyproject["project"]["readme"]} <= copied
    ignored = (ROOT / ".dockerignore").read_text().split()  # the legacy builder reads only the context's
    assert {"runs", ".git", ".venv"} <= set(ignored)


# ---------------------------------------------------------------------------------------------------------
# The sim compose's command lines, run outside Docker


def _wait(proc: subprocess.Popen[bytes], timeout_s: float) -> int | None:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.integration
def test_sim_compose_runs_outside_docker(tmp_path: Path) -> None:
    """Router, orchestrator, network, plant and five agents from compose.sim.yaml, on 127.0.0.1, a 4 s run."""
    port = free_tcp_port()
    mine = ours(compose("compose.sim.yaml"))

    def local(args: list[str]) -> list[str]:
        return [a.replace("tcp/router:7447", f"tcp/127.0.0.1:{port}").replace("tcp/0.0.0.0:7447",
                                                                                f"tcp/127.0.0.1:{port}")
                for a in args]

    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(name: str, extra: tuple[str, ...] = (), pgid: int = 0, stdout: int | None = None) -> None:
        with open(logs / f"{name}.log", "wb") as log:
            procs[name] = subprocess.Popen([sys.executable, "-m", *local(mine[name]["command"]), *extra],
                                           stdin=subprocess.DEVNULL, stdout=stdout or log, stderr=log,
                                           cwd=tmp_path, env=env, process_group=pgid)

    def tails() -> str:
        return "\n".join(f"--- {p.name}\n" + p.read_text()[-1500:] for p in sorted(logs.iterdir()))

    start("router", stdout=subprocess.PIPE)
    pgid = procs["router"].pid
    try:
        assert wait_line(procs["router"], b"ready", 60.0), "router not ready\n" + tails()
        health = local(mine["router"]["healthcheck"]["test"])
        assert health[:2] == ["CMD", "python"]
        probe = [sys.executable, *health[2:-1], health[-1].replace("7447", str(port))]
        assert subprocess.run(probe, timeout=30).returncode == 0, "the router's health check fails"
        start("orchestrator", ("--duration", "4"), pgid)
        for name in mine:
            if name not in procs:
                start(name, pgid=pgid)
        code = _wait(procs["orchestrator"], 600.0)
        assert code == 0, f"orchestrator exit {code}\n" + tails()
        for name, proc in procs.items():
            if name not in ("router", "orchestrator"):
                assert _wait(proc, 60.0) == 0, f"{name} exit {proc.returncode}\n" + tails()
        # the router ends by itself once the orchestrator has gone (3: it names that as the reason)
        assert _wait(procs["router"], 60.0) in (0, 3), "router did not end by itself\n" + tails()
        runs = list((tmp_path / "runs").iterdir())
        assert len(runs) == 1
        manifest = json.loads((runs[0] / "manifest.json").read_text())
        assert manifest["status"] == "completed" and manifest["run_id"] == RUN_ID
        assert {(p["role"], p["id"]) for p in manifest["processes"]} == {
            ("network", 0), ("plant", 0), *(("agent", i) for i in AGENT_IDS)}
        metrics = json.loads((runs[0] / "metrics.json").read_text())
        assert metrics["steps"] == 20
    finally:
        left = _alive(pgid)
        if left:
            os.killpg(pgid, signal.SIGKILL)
        for proc in procs.values():
            if proc.poll() is None:
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
    assert not left, "processes of the run were left behind"
