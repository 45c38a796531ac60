"""PX4 parameters and MAVLink addresses of the autopilots of a run (both PX4 plants)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np

from common.config import check
from plant.config import PlantConfig
from plant.model import POS, Airframe
from plant.px4.frames import model_hover_fraction

_ADDRESS = re.compile(r"^(?P<scheme>[a-z]+)://(?P<host>\[[^\]]*\]|[^:/]*):(?P<port>\d+)$")


def sih_parameters(af: Airframe) -> dict[str, float]:
    """PX4 SIH's vehicle made the airframe the MPC plans with (SIH's quadrotor X: rotor arm L, max thrust
    T_max per rotor, max yaw torque Q_max per rotor = κ T_max), without the drag SIH adds and the model lacks."""
    return {
        "SIH_MASS": af.mass_kg, "SIH_IXX": af.ixx_kgm2, "SIH_IYY": af.iyy_kgm2, "SIH_IZZ": af.izz_kgm2,
        "SIH_IXY": 0.0, "SIH_IXZ": 0.0, "SIH_IYZ": 0.0,
        "SIH_L_ROLL": af.arm_m, "SIH_L_PITCH": af.arm_m, "SIH_T_MAX": af.thrust_max_n,
        "SIH_Q_MAX": af.yaw_moment_ratio_m * af.thrust_max_n, "SIH_KDV": 0.0, "SIH_KDW": 0.0,
        "MPC_THR_HOVER": model_hover_fraction(af),
    }


SIH_PARAMETERS_FILE = Path(__file__).with_name("sih_params.toml")
HIL_PARAMETERS_FILE = Path(__file__).with_name("hil_params.toml")


def autopilot_parameters(cfg: PlantConfig) -> dict[str, int | float]:
    """Every PX4 parameter the plant sets at start-up, later ones winning:

    - ``sih``: ``sih_params.toml``, and the SIH vehicle of the airframe when that file asks for it;
    - ``hil``: the airframe's geometry and hover thrust (:func:`hil_airframe_parameters`), ``hil_params.toml``
      (gains tuned for it, failsafes), and EKF2 told the sensors' noise (``plant.px4.sensors.ekf2_parameters``);
    - then the scenario's ``px4.parameters``.
    """
    from plant.px4.sensors import ekf2_parameters

    if cfg.px4.simulator == "hil":
        data = tomllib.loads(HIL_PARAMETERS_FILE.read_text())
        out: dict[str, int | float] = dict(hil_airframe_parameters(cfg.airframe))
        out.update(data.get("parameters", {}))
        out.update(ekf2_parameters(cfg.px4.sensors))
    else:
        data = tomllib.loads(SIH_PARAMETERS_FILE.read_text())
        out = dict(sih_parameters(cfg.airframe)) if data.get("sih_vehicle_from_airframe") else {}
        out.update(data.get("parameters", {}))
    out.update(cfg.px4.parameters)
    return out


def vehicle_addresses(base: str, count: int) -> tuple[str, ...]:
    """The MAVSDK connection of vehicles 1..count: ``base`` with its port raised by i − 1.

    Raises:
        ConfigError: ``base`` is not ``SCHEME://HOST:PORT`` or a port would leave 1..65535.
    """
    m = _ADDRESS.match(base)
    check(m is not None, "px4.system_address_base",
          f"{base!r} is not SCHEME://HOST:PORT (e.g. udpin://0.0.0.0:14540)")
    assert m is not None
    port = int(m["port"])
    check(1 <= port and port + count - 1 <= 65535, "px4.system_address_base",
          f"ports {port}..{port + count - 1} leave 1..65535")
    return tuple(f"{m['scheme']}://{m['host']}:{port + i}" for i in range(count))


MAVLINK_OFFBOARD_PORT_0 = 14540  # PX4 SITL instance n sends its offboard MAVLink stream to this port + n


def instance_of(address: str) -> int:
    """The PX4 SITL instance that sends to this MAVSDK address (``px4 -i N``): its port − 14540."""
    m = _ADDRESS.match(address)
    check(m is not None, "px4.system_address_base", f"{address!r} is not SCHEME://HOST:PORT")
    assert m is not None
    return int(m["port"]) - MAVLINK_OFFBOARD_PORT_0


def validate(cfg: PlantConfig) -> tuple[str, ...]:
    """Check what the PX4 backend needs beyond :class:`PlantConfig`'s own checks; returns the addresses.

    Raises:
        ConfigError: naming the field.
    """
    px4 = cfg.px4
    check(cfg.backend == "px4", "backend", f"the PX4 backend got backend {cfg.backend!r}")
    ids = [v.id for v in cfg.vehicles]
    check(ids == list(range(1, len(ids) + 1)), "vehicles",
          f"the PX4 backend maps vehicle i to SITL instance i − 1 and needs ids 1..N, got {ids}")
    addresses = vehicle_addresses(px4.system_address_base, len(ids))
    check(instance_of(addresses[0]) >= 0, "px4.system_address_base",
          f"ports below {MAVLINK_OFFBOARD_PORT_0} are no PX4 SITL instance's")
    return addresses


def origin_offsets(cfg: PlantConfig) -> dict[int, np.ndarray]:
    """Where each vehicle's EKF origin (its SITL spawn point) is in our world: its initial position (m)."""
    return {v.id: np.array([v.initial_state[i] for i in POS], dtype=float) for v in cfg.vehicles}



def hil_airframe_parameters(af: Airframe) -> dict[str, int | float]:
    """The airframe the MPC plans with, as PX4's control allocation and hover thrust see it (the ``hil`` plant).

    Our motors F1..F4 are PX4's rotors 0..3. In the FRD body the allocation (2) puts them at (d, d), (d, −d),
    (−d, −d), (−d, d) (front right, front left, back left, back right), and its corrected yaw row
    U3 = κ(−F1 + F2 − F3 + F4) about z up is +κ, −κ, +κ, −κ about z down: PX4's ``CA_ROTORn_KM``. Thrust is linear
    in the motor command (``THR_MDL_FAC`` = 0), F = u F_max, so the hover command is m g / (4 F_max).
    """
    d, k = af.arm_m, af.yaw_moment_ratio_m
    out: dict[str, int | float] = {"CA_AIRFRAME": 0, "CA_ROTOR_COUNT": 4, "THR_MDL_FAC": 0.0,
                                   "MPC_THR_HOVER": round(model_hover_fraction(af), 4)}
    for n, (px, py, km) in enumerate(((d, d, k), (d, -d, -k), (-d, -d, k), (-d, d, -k))):
        out.update({f"CA_ROTOR{n}_PX": px, f"CA_ROTOR{n}_PY": py, f"CA_ROTOR{n}_KM": km})
    return out
