"""docker/ on a real Docker engine: the image built, both compose runs made, the errors a user meets.

Skips, naming the reason, where no engine answers (``docker info``) or no Compose is installed (``.ci/run``
brings an engine up where it can). The image's base is ``$EDMPC_BASE_IMAGE`` if set, else a Debian base made from
Debian's packages by ``docker/base-image.sh`` (no image registry is reachable here), made once and reused while it
exists. The wheels come from the test's own environment (``docker/wheelhouse.sh``): the containers run the same
numerical libraries as the plain run they are compared with.

Every compose project has a name of its own and is taken down (containers, network, volumes) at the end; runs
go to the test's own folder (``EDMPC_RUNS``).
"""

from __future__ import annotations

import functools
import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from orchestrator.px4_sitl import default_build
from tests.conftest import assert_hil_paper_flight, assert_same_run

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
IMAGE = "edmpc-sil:latest"
DEFAULT_BASE = "edmpc-base:bookworm"
PX4_BUILD = default_build(ROOT)


def _run(cmd: list[str], timeout_s: float, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL, **kw)


@functools.cache
def compose_command() -> tuple[str, ...] | None:
    """``docker compose`` (v2) where the plugin is there, else ``docker-compose`` (1.29), else None."""
    if shutil.which("docker") and _run(["docker", "compose", "version"], 30).returncode == 0:
        return ("docker", "compose")
    if shutil.which("docker-compose") and _run(["docker-compose", "version"], 30).returncode == 0:
        return ("docker-compose",)
    return None


@functools.cache
def no_engine() -> str:
    """Why the docker tests cannot run here ('' when they can)."""
    if not shutil.which("docker"):
        return "no docker client on PATH"
    info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], 60)
    if info.returncode != 0:
        return f"no Docker engine answers (docker info: {(info.stderr.strip().splitlines() or ['?'])[-1]})"
    if compose_command() is None:
        return "neither `docker compose` nor `docker-compose` is installed"
    return ""


engine = pytest.mark.skipif(bool(no_engine()), reason=no_engine() or "engine answers")
pytestmark = pytest.mark.docker


@dataclass
class Project:
    """One compose project: a file, a unique name, its environment."""

    file: str
    env: dict[str, str]
    cwd: Path
    name: str = field(default_factory=lambda: f"edmpctest{os.getpid()}{secrets.token_hex(3)}")

    def compose(self, *args: str, timeout_s: float = 600.0) -> subprocess.CompletedProcess[str]:
        cmd = [*compose_command(), "-p", self.name, "-f", str(DOCKER / self.file), *args]  # type: ignore[misc]
        return _run(cmd, timeout_s, env=self.env, cwd=self.cwd)

    def container_exit(self, service: str) -> tuple[int, str]:
        """The exit code and the output of a service's container."""
        ids = self.compose("ps", "-q", service, timeout_s=60).stdout.split()
        assert len(ids) == 1, f"{service}: containers {ids}"
        state = json.loads(_run(["docker", "inspect", "--format", "{{json .State}}", ids[0]], 60).stdout)
        return state["ExitCode"], self.compose("logs", "--no-color", service, timeout_s=60).stdout

    def down(self) -> None:
        self.compose("down", "--volumes", "--remove-orphans", timeout_s=300)
        left = _run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={self.name}"], 60)
        assert not left.stdout.split(), f"containers of {self.name} left behind"


@pytest.fixture(scope="session")
def sil_env() -> dict[str, str]:
    """The environment the compose commands run in: the base image made if needed, the wheelhouse filled."""
    if no_engine():
        pytest.skip(no_engine())
    base = os.environ.get("EDMPC_BASE_IMAGE") or DEFAULT_BASE
    if _run(["docker", "image", "inspect", base], 60).returncode != 0:
        if base != DEFAULT_BASE:
            pytest.fail(f"EDMPC_BASE_IMAGE={base} is not an image on this engine")
        made = _run(["bash", str(DOCKER / "base-image.sh"), base], 1800)
        assert made.returncode == 0, f"docker/base-image.sh failed:\n{made.stdout}\n{made.stderr}"
    env = {**os.environ, "EDMPC_BASE_IMAGE": base,
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    wheels = _run(["bash", str(DOCKER / "wheelhouse.sh")], 1200, env=env)
    assert wheels.returncode == 0, f"docker/wheelhouse.sh failed:\n{wheels.stdout}\n{wheels.stderr}"
    return env


@pytest.fixture
def project(sil_env: dict[str, str], tmp_path: Path) -> Iterator[Any]:
    """Make compose projects whose runs land in ``tmp_path/runs``; every one is taken down at the end."""
    made: list[Project] = []

    def make(file: str, **env: str) -> Project:
        p = Project(file, {**sil_env, "EDMPC_RUNS": str(tmp_path / "runs"), **env}, cwd=tmp_path)
        made.append(p)
        return p

    yield make
    for p in made:
        p.down()


def _one_run(tmp_path: Path) -> Path:
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


def _json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


@engine
def test_sim_compose_run_equals_the_plain_run(project, cli, tmp_path: Path) -> None:
    """``docker compose -f docker/compose.sim.yaml up --build --exit-code-from orchestrator`` (from another
    directory than the repository's, to show that the file's paths are its own) runs the paper scenario to the
    end; its metrics equal ``python -m orchestrator up``'s on the same hpipm, timing aside: lockstep makes the run
    exact (every count; the figures to float rounding, bit for bit where the container runs the host's OpenBLAS
    kernel: the compose files pass OPENBLAS_CORETYPE on, and without it an AVX-512 CPU moved them by 1e-14)."""
    sim = project("compose.sim.yaml")
    t0 = time.monotonic()
    up = sim.compose("up", "--build", "--exit-code-from", "orchestrator", timeout_s=1800)
    assert up.returncode == 0, f"compose exit {up.returncode}\n{up.stdout[-4000:]}\n{up.stderr[-3000:]}"
    wall = time.monotonic() - t0
    run = _one_run(tmp_path)
    assert _json(run / "manifest.json")["status"] == "completed"
    assert (run / "report.md").is_file() and (run / "timeseries.csv").is_file()
    for service in ("router", "network", "plant", *(f"agent-{i}" for i in range(1, 6))):
        code, log = sim.container_exit(service)
        assert code == 0, f"{service} exit {code}\n{log[-2000:]}"

    # the image's solver links casadi's hpipm (no Haswell build is installed in it, agents/hpipm.py): so does the
    # plain run, whatever this machine has installed
    plain = cli("up", "--quiet", "--set", 'ocp.solver.hpipm="wheel"', out=tmp_path / "plain")
    assert plain.wait(600) == 0, plain.output()[-3000:]
    docker_m, plain_m = _json(run / "metrics.json"), _json(tmp_path / "plain" / "metrics.json")
    timing = docker_m.pop("timing")
    plain_m.pop("timing")
    assert_same_run(docker_m, plain_m)  # exact where both run the same kernels (the compose files pass OpenBLAS's)
    print(f"\ncompose.sim.yaml: {wall:.0f} s from `up --build` to exit, start-up {timing['startup_s']:.1f} s, "
          f"run {timing['wall_s']:.1f} s")


@engine
@pytest.mark.px4
@pytest.mark.skipif(PX4_BUILD is None, reason="no PX4 SITL build at ../shared/px4-sitl or $EDMPC_PX4_SITL")
def test_px4_compose_flies_the_formation_on_five_autopilot_containers(project, tmp_path: Path) -> None:
    """docker/compose.yaml: five PX4 SITL containers from the mounted build, the plant as their simulator, in
    lockstep; the flight is held to the bounds of the same run made natively (``up --plant px4 --px4-sitl``,
    tests/test_px4_sitl.py). Not number to number: two PX4 runs of one seed differ by up to a follower's
    excursion, in containers or not (tests.conftest.assert_hil_paper_flight)."""
    px4 = project("compose.yaml", EDMPC_PX4_SITL=str(PX4_BUILD))
    up = px4.compose("up", "--build", "--exit-code-from", "orchestrator", timeout_s=1800)
    assert up.returncode == 0, f"compose exit {up.returncode}\n{up.stdout[-4000:]}\n{up.stderr[-3000:]}"
    run = _one_run(tmp_path)
    manifest, metrics = _json(run / "manifest.json"), _json(run / "metrics.json")
    assert (manifest["status"], manifest["plant"], manifest["clock"]) == ("completed", "px4", "lockstep")
    for i in range(1, 6):
        code, log = px4.container_exit(f"px4-{i}")
        assert code == 0, f"px4-{i} exit {code}\n{log[-2000:]}"
        assert f"vehicle {i}: PX4 SITL instance {i - 1}" in log, log[-2000:]
    assert_hil_paper_flight(metrics)


@engine
def test_a_run_folder_that_cannot_be_written_is_named(sil_env: dict[str, str], tmp_path: Path) -> None:
    """A read-only runs volume: exit 2 naming the folder, before any process starts."""
    if _run(["docker", "image", "inspect", IMAGE], 60).returncode != 0:
        built = Project("compose.sim.yaml", sil_env, tmp_path).compose("build", timeout_s=1800)
        assert built.returncode == 0, built.stderr[-3000:]
    (tmp_path / "ro").mkdir()
    proc = _run(["docker", "run", "--rm", "-v", f"{tmp_path / 'ro'}:/app/runs:ro", IMAGE, "orchestrator", "up",
                 "--duration", "1"], 300)
    assert proc.returncode == 2, proc.stderr
    assert "--out: cannot write the run folder runs/" in proc.stderr and "Read-only file system" in proc.stderr


@pytest.mark.skipif(compose_command() is None, reason="neither `docker compose` nor `docker-compose` is installed")
def test_compose_without_an_engine_says_so(tmp_path: Path) -> None:
    proc = _run([*compose_command(), "-f", str(DOCKER / "compose.sim.yaml"), "up"], 120,  # type: ignore[misc]
                env={**os.environ, "DOCKER_HOST": f"unix://{tmp_path / 'no-engine.sock'}"}, cwd=tmp_path)
    assert proc.returncode != 0
    said = (proc.stdout + proc.stderr).lower()
    assert "no-engine.sock" in said or "daemon" in said, said


@pytest.mark.skipif(compose_command() is None, reason="neither `docker compose` nor `docker-compose` is installed")
@pytest.mark.parametrize("file", ["compose.yaml", "compose.sim.yaml"])
def test_the_compose_files_resolve_their_paths_from_any_directory(file: str, tmp_path: Path) -> None:
    """Compose itself reads the file (``config``): it is valid for the installed Compose, and the build context
    and the runs volume are the repository's wherever the command is typed."""
    env = {**os.environ, "EDMPC_PX4_SITL": str(tmp_path)}
    env.pop("EDMPC_RUNS", None)
    proc = _run([*compose_command(), "-f", str(DOCKER / file), "config"], 120, env=env, cwd=tmp_path)  # type: ignore[misc]
    assert proc.returncode == 0, proc.stderr
    assert f"context: {ROOT}" in proc.stdout and str(ROOT / "runs") in proc.stdout, proc.stdout[:3000]
