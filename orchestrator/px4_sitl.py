"""Starting PX4 SITL autopilots for a run (``up --plant px4 --px4-sitl DIR``): one instance per vehicle.

A PX4 build folder holds ``bin/px4`` and ``etc/`` (its ROMFS with ``init.d-posix/rcS``). PX4's start-up script
calls its modules through aliases ``px4-<module>`` next to the binary, which a build makes as symbolic links to
``px4``; a folder that was copied without links (``../shared/px4-sitl``: the aliases are small text files naming
``px4``, and nothing but ``px4`` is executable) cannot start. So every run gets its own ``px4/bin`` of links to the
build's binary, and each instance its own working directory ``px4/<vehicle>`` (parameters, dataman and the ULog
flight log land there), all under the run folder. The folder itself is only read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from network.config import ConfigError
from plant.config import PlantConfig
from plant.px4 import autopilot_parameters, instance_of, validate

MAX_INSTANCE = 9  # px4-rc.mavlink: instances above 9 share the offboard port 14549
SIM_MODEL = "sihsim_quadx"  # airframe 10040: the quadrotor X of PX4's built-in SIH simulator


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


def check_build(folder: Path) -> Path:
    """The PX4 build folder, resolved; raises ConfigError naming ``--px4-sitl`` if it is not one."""
    folder = folder.expanduser().resolve()
    binary = folder / "bin" / "px4"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise ConfigError("--px4-sitl", f"{folder} has no executable bin/px4 (a PX4 SITL build folder is expected)")
    if not (folder / "etc" / "init.d-posix" / "rcS").is_file():
        raise ConfigError("--px4-sitl", f"{folder} has no etc/init.d-posix/rcS (PX4's ROMFS)")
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
    env = {"PX4_SIM_MODEL": SIM_MODEL, "PX4_SIMULATOR": "sihsim"}
    # the testbed's parameters from the start: some (the IMU rate) take effect only at boot
    env.update({f"PX4_PARAM_{name}": f"{value}" for name, value in autopilot_parameters(plant).items()})
    if plant.realtime_factor != 1.0:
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
    """The PX4 build the tests fly: ``$EDMPC_PX4_SITL``, else ``../shared/px4-sitl`` beside the project."""
    env = os.environ.get("EDMPC_PX4_SITL")
    candidate = Path(env) if env else project_root.parent / "shared" / "px4-sitl"
    return candidate if (candidate / "bin" / "px4").is_file() else None


__all__ = ["Autopilot", "autopilots", "check_build", "default_build", "link_binaries"]
