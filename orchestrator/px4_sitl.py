"""Starting PX4 SITL autopilots for a run (``up --plant px4 --px4-sitl DIR``): one instance per vehicle.

A PX4 build folder holds ``bin/px4`` and ``etc/`` (its ROMFS with ``init.d-posix/rcS``). PX4's start-up script
calls its modules through aliases ``px4-<module>`` next to the binary, which a build makes as symbolic links to
``px4``; a folder that was copied without links (``../shared/px4-sitl``: the aliases are small text files naming
``px4``, and nothing but ``px4`` is executable) cannot start. So every run gets its own ``px4/bin`` of links to the
build's binary, and each instance its own working directory ``px4/<vehicle>`` (parameters, dataman and the ULog
flight log land there), all under the run folder. The folder itself is only read.

``python -m orchestrator.px4_sitl --id I --run RUN_ID --connect ENDPOINT --sitl DIR`` starts one vehicle's
autopilot by hand (the PX4 containers of ``docker/compose.yaml``): it fetches the plant's slice of the run from
the orchestrator, so the instance, its parameters and its speed factor are the ones ``up --px4-sitl`` would
give it, and it stops PX4 once the run's plant (or the orchestrator) has gone.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.config import ConfigError, build
from common.stacks import dump_stacks_on_signal
from network import wire
from network.bus import KeySpace, ZenohBus
from network.runtime import (
    EXIT_CONFIG,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    POLL_S,
    ProcessOptions,
    join,
    options_from_args,
    process_parser,
)
from plant.config import PlantConfig
from plant.px4.params import autopilot_parameters, instance_of, validate

log = logging.getLogger(__name__)

MAX_INSTANCE = 9  # px4-rc.mavlink: instances above 9 share the offboard port 14549
SIH_MODEL = "sihsim_quadx"  # airframe 10040: the quadrotor X of PX4's built-in SIH simulator
HIL_MODEL = "none_iris"  # airframe 10016, no physics of its own: PX4 starts simulator_mavlink (plant.px4.hil);
# the geometry and gains of the airframe the MPC plans with come in PX4_PARAM_* (plant.px4.params)


@dataclass(frozen=True)
class Autopilot:
    """How to start one PX4 SITL instance.

    Attributes:
        vehicle: the vehicle id it flies.
        instance: ``px4 -i`` (MAVLink ports follow from it).
        command: the command line.
        cwd: its working directory.
        env: environment variables added to the orchestrator's.
    """

    vehicle: int
    instance: int
    command: tuple[str, ...]
    cwd: Path
    env: dict[str, str]


def check_build(folder: Path, field: str = "--px4-sitl") -> Path:
    """The PX4 build folder, resolved; raises ConfigError naming ``field`` if it is not one."""
    folder = folder.expanduser().resolve()
    binary = folder / "bin" / "px4"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise ConfigError(field, f"{folder} has no executable bin/px4 (a PX4 SITL build folder is expected)")
    if not (folder / "etc" / "init.d-posix" / "rcS").is_file():
        raise ConfigError(field, f"{folder} has no etc/init.d-posix/rcS (PX4's ROMFS)")
    return folder


def link_binaries(folder: Path, into: Path) -> Path:
    """``into/bin``: ``px4`` linked to the build's binary and every ``px4-<module>`` alias linked to ``px4``."""
    bin_dir = into / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    px4 = bin_dir / "px4"
    if not px4.exists():
        px4.symlink_to(folder / "bin" / "px4")
    for alias in (folder / "bin").glob("px4-*"):
        target = bin_dir / alias.name
        if target.exists() or target.is_symlink():
            continue
        if alias.suffix == ".sh":  # px4-alias.sh is a script of its own, read by the start-up script
            target.symlink_to(alias)
        else:
            target.symlink_to("px4")
    return bin_dir


def autopilots(folder: Path, run_dir: Path, plant: PlantConfig) -> list[Autopilot]:
    """One PX4 SITL instance per vehicle, on the instance its MAVSDK address expects (see ``plant.px4``).

    Raises:
        ConfigError: the folder is not a PX4 build, or the plant's configuration does not fit PX4.
    """
    folder = check_build(folder)
    bin_dir = link_binaries(folder, run_dir / "px4")
    hil = plant.px4.simulator == "hil"
    env = {"PX4_SIM_MODEL": HIL_MODEL} if hil else {"PX4_SIM_MODEL": SIH_MODEL, "PX4_SIMULATOR": "sihsim"}
    if hil and plant.px4.simulator_host not in ("127.0.0.1", "0.0.0.0", "localhost"):
        env["PX4_SIM_HOSTNAME"] = plant.px4.simulator_host  # the plant on another host (a container)
    # the testbed's parameters from the start: some (the IMU rate, the rotor geometry) take effect only at boot
    env.update({f"PX4_PARAM_{name}": f"{value}" for name, value in autopilot_parameters(plant).items()})
    if plant.realtime_factor != 1.0 and not (hil and plant.clock == "lockstep"):
        # rcS scales PX4's own loss timeouts with it too (COM_OF_LOSS_T, COM_DL_LOSS_T)
        env["PX4_SIM_SPEED_FACTOR"] = f"{plant.realtime_factor:g}"
    out = []
    for spec, address in zip(plant.vehicles, validate(plant), strict=True):
        instance = instance_of(address)
        if not 0 <= instance <= MAX_INSTANCE:
            raise ConfigError("px4.system_address_base", f"vehicle {spec.id} would be PX4 SITL instance {instance}: "
                              f"PX4's px4-rc.mavlink gives instances 0..{MAX_INSTANCE} their own offboard port "
                              f"(14540..14549) and sends every higher one to 14549")
        cwd = run_dir / "px4" / str(spec.id)
        cwd.mkdir(parents=True, exist_ok=True)
        command = (str(bin_dir / "px4"), "-i", str(instance), "-d", str(folder / "etc"))
        out.append(Autopilot(spec.id, instance, command, cwd, env))
    return out


def default_build(project_root: Path) -> Path | None:
    """The PX4 build the tests fly: ``$EDMPC_PX4_SITL``, else ``../shared/px4-sitl`` beside the project (where this
    project's own machines keep theirs; docs/px4.md says how to make one)."""
    env = os.environ.get("EDMPC_PX4_SITL")
    candidate = Path(env) if env else project_root.parent / "shared" / "px4-sitl"
    return candidate if (candidate / "bin" / "px4").is_file() else None


def _stop(proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """SIGTERM (PX4 shuts down its modules), then SIGKILL after ``grace_s``."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main(opts: ProcessOptions, sitl: Path, work: Path) -> int:
    """Run vehicle ``opts.id``'s PX4 SITL instance for run ``opts.run_id`` until its plant has gone.

    Returns 0 after the plant (or the orchestrator, past its grace) has gone, or on SIGINT/SIGTERM once the
    run is over (its stop message came: docker compose's ``--exit-code-from`` stops every container when the
    orchestrator has ended, and may do so before this one has seen the plant go), 2 on a bad build folder or
    vehicle id, 3 when no config comes or PX4 ends by itself, 130 on SIGINT/SIGTERM during the run.
    """
    logging.basicConfig(level=opts.log_level, stream=sys.stderr,
                        format=f"%(asctime)s px4-{opts.id} %(levelname)s %(name)s: %(message)s")
    dump_stacks_on_signal()
    stopped: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stopped.append(signal.Signals(signum).name))
    session = join(opts)
    if isinstance(session, int):
        return session
    keys = KeySpace(opts.run_id)
    with ZenohBus(session, inbox=True, owns_session=True) as bus:
        payload = bus.query(keys.config("plant", 0), opts.config_timeout_s)
        if payload is None:
            log.error("no plant config from run %s within %.0f s", opts.run_id, opts.config_timeout_s)
            return EXIT_FAILED
        try:
            plant = build(PlantConfig, wire.decode_config(payload)["plant"], "plant")
            if plant.backend != "px4":
                raise ConfigError("plant.backend", f"run {opts.run_id} flies the {plant.backend} plant, not px4")
            pilot = {a.vehicle: a for a in autopilots(sitl, work.resolve(), plant)}.get(opts.id)
            if pilot is None:
                raise ConfigError("--id", f"run {opts.run_id} has no vehicle {opts.id}")
        except (ConfigError, wire.WireError) as exc:
            log.error("bad configuration: %s", exc)
            return EXIT_CONFIG
        # when the plant has let go of its vehicles the autopilot is done (the hil plant lands them through it after
        # the orchestrator may have left); the orchestrator's token is the fallback for a plant that never came,
        # with the same grace as every process of the run
        gone_at: dict[str, float] = {}
        seen: set[str] = set()

        def on_token(role: str) -> Callable[[str, bool], None]:
            def on_change(_key: str, alive: bool) -> None:
                if alive:
                    seen.add(role)
                    gone_at.pop(role, None)
                else:
                    gone_at.setdefault(role, time.monotonic())
            return on_change

        run_over: list[bool] = []

        def on_stop(_key: str, _payload: bytes) -> None:
            if not run_over:
                log.info("the run is over (its stop message)")
            run_over.append(True)

        bus.subscribe(keys.stop(), on_stop)
        bus.watch_liveliness(keys.alive("plant", 0), on_token("plant"))
        bus.watch_liveliness(keys.alive("orchestrator", "*"), on_token("orchestrator"))
        log.info("vehicle %d: PX4 SITL instance %d (%s)", opts.id, pilot.instance, " ".join(pilot.command))
        try:
            proc = subprocess.Popen(pilot.command, cwd=pilot.cwd, env={**os.environ, **pilot.env},
                                    stdin=subprocess.DEVNULL)
        except OSError as exc:
            log.error("cannot start PX4: %s", exc)
            return EXIT_FAILED
        try:
            while True:
                bus.pump(POLL_S)
                if stopped:
                    log.info("stopping PX4 (%s%s)", stopped[0], ", the run is over" if run_over else "")
                    return EXIT_OK if run_over else EXIT_INTERRUPTED
                if proc.poll() is not None:
                    log.error("PX4 instance %d ended by itself (exit %s)", pilot.instance, proc.returncode)
                    return EXIT_FAILED
                if "plant" in gone_at:
                    log.info("the plant has gone; stopping PX4")
                    return EXIT_OK
                if "plant" not in seen and time.monotonic() - gone_at.get("orchestrator", float("inf")) \
                        > opts.orphan_grace_s:
                    log.error("the orchestrator is gone; stopping PX4")
                    return EXIT_FAILED
        finally:
            _stop(proc)


def parser() -> argparse.ArgumentParser:
    """``python -m orchestrator.px4_sitl``: the process options plus the build folder and the working folder."""
    p = process_parser("orchestrator.px4_sitl", "One vehicle's PX4 SITL autopilot, configured by a run.", True)
    p.add_argument("--sitl", type=Path, required=True, metavar="DIR", help="PX4 SITL build folder (bin/px4, etc/)")
    p.add_argument("--work", type=Path, default=Path("."), metavar="DIR",
                   help="PX4's aliases go to DIR/px4/bin, the instance's working folder to DIR/px4/<id> (default: .)")
    return p


__all__ = ["Autopilot", "autopilots", "check_build", "default_build", "link_binaries", "main", "parser"]


if __name__ == "__main__":
    ns = parser().parse_args()
    try:
        folder = check_build(ns.sitl, "--sitl")
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(EXIT_CONFIG)
    sys.exit(main(options_from_args("autopilot", ns), folder, ns.work))
