"""The ``px4`` backend: one PX4 SITL per vehicle, driven through MAVSDK (the ``mavsdk`` 4.x native binding).

MAVSDK 4.x
    Since 4.0 the ``mavsdk`` package is the native binding (ctypes over the C++ library): there is no
    ``mavsdk_server`` process and no ``System(mavsdk_server_address, port)``; a ``Mavsdk`` instance gets a
    connection and hands out the systems it discovers, and every plugin is built from a system
    (``TelemetryAsync(system)``, ``ActionAsync(system)``, ``OffboardAsync(system)``; the gRPC wrapper is now
    ``mavsdk-grpc``). Code written for ``mavsdk`` < 4 does not run against this module and vice versa.

Vehicles, ports, origins
    Vehicle ``i`` (1 = leader) is PX4 SITL instance ``i − 1`` (``px4 -i <i−1>``): that instance has
    ``MAV_SYS_ID = i`` and sends its offboard MAVLink stream to UDP port ``14540 + i − 1``. The plant listens
    on ``Px4Config.system_address_base`` with the port raised by ``i − 1`` (``udpin://0.0.0.0:14540`` →
    14540 … 14544 for five vehicles; the older ``udp://:14540`` spelling also works, MAVSDK warns that it is
    deprecated). One ``Mavsdk`` instance per vehicle, so a port is a vehicle.

    Each PX4 instance reports its local position relative to its own EKF origin, which is where it was spawned
    (where its first position fix was). The plant adds an origin offset per vehicle: the scenario's initial
    position of that vehicle. So the scenario's initial positions are expected to be the SITL spawn positions
    in one shared ENU world: with PX4's built-in SIH simulator (``sihsim_quadx``, one simulator per instance,
    as ``docker/compose.yaml`` runs it) every instance is a world of its own and the offset alone places it;
    with a shared Gazebo world, spawn each model at its scenario position (``-x/-y`` of the spawn script,
    x = east, y = north in Gazebo's ENU) and give every instance the same ``PX4_HOME_LAT/LON/ALT``.

Start-up (waits on telemetry, never on timers)
    For every vehicle, concurrently: add the connection; wait for the autopilot to be discovered; wait until
    ``telemetry.subscribe_health()`` says ``is_armable`` and ``is_local_position_ok``; read PX4's hover
    throttle ``MPC_THR_HOVER``; arm; take off to ``takeoff_altitude_m`` and wait until it is reached; start
    offboard with a position-hold setpoint at the take-off point whose yaw is the scenario's initial yaw
    (PX4 spawns facing north, i.e. ψ_ENU = 90°, while the scenarios start at ψ = 0), and wait until the
    heading is within 5°. Each of the three waits (discovery and health; take-off; heading) is bounded by
    ``connect_timeout_s``; a miss raises :class:`Px4Error` naming the vehicle, its address and what was
    missing; the acknowledged commands in between (arm, take-off, offboard start) are bounded by MAVSDK's own
    command timeouts, the hover-throttle read by 5 s. The run then starts from a hover at
    ``takeoff_altitude_m``, not from the scenario's ξ(0) on the ground.

Frames (SPEC section 2: ENU inside, NED only here)
    World: x_ENU = east = y_NED, y_ENU = north = x_NED, z_ENU = −z_NED; velocities alike. Body: ours is FLU
    (x forward, y left, z up), PX4's is FRD. With the Z-Y-X Euler angles of both, R_ENU←FLU = T R_NED←FRD S
    (T the world swap, S = diag(1, −1, −1)) gives φ_ENU = φ_NED, θ_ENU = −θ_NED, ψ_ENU = π/2 − ψ_NED
    (wrapped; :meth:`Px4Plant.states` unwraps ψ over time so it does not jump by 2π). The state's φ̇, θ̇, ψ̇
    are Euler-angle rates (the model (1) integrates them into φ, θ, ψ); PX4 reports body rates (FRD), which
    are converted with the Z-Y-X kinematics (singular at θ = ±90°, clamped there).

Command path
    The agents' control message carries the plan's prediction (the stored plan's states from step k on). A
    streamer task per vehicle samples the newest one at the wall-clock time (:func:`sample_prediction`) and
    sends it at ``px4.setpoint_rate_hz``: position + velocity + acceleration (``position``), position +
    velocity, or attitude + collective thrust (``attitude``). PX4's own loops close the inner (and, for the
    position setpoints, the position) loop, on SIH's vehicle: a robustness check of the controller against a
    different plant, not a replication of the paper. The scenario's disturbance and gusts are not applied.

Threads
    The plant node is synchronous: an asyncio loop runs in a background thread, telemetry streams keep the
    latest samples there, :meth:`Px4Plant.states` reads them under a lock and :meth:`Px4Plant.command` hands
    the newest control to the streamer; neither waits on PX4.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import re
import threading
import time
import tomllib
from collections.abc import AsyncIterator, Callable, Coroutine, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from common.config import check
from plant.config import PlantConfig
from plant.model import ANG, POS, VEL, Airframe, allocation_matrix

log = logging.getLogger(__name__)

T = TypeVar("T")

HEADING_TOLERANCE_DEG = 5.0  # start-up: heading error at which the vehicle counts as aligned
TAKEOFF_FRACTION = 0.95  # start-up: share of takeoff_altitude_m at which the take-off counts as done
TELEMETRY_RATE_HZ = 25.0  # requested rate of the position-velocity and attitude streams: 5 samples a step
# (50 Hz for five vehicles was more than the plant's callbacks kept up with on 2 cores next to five PX4s)
PARAM_TIMEOUT_S = 5.0  # longest the hover-throttle parameter read may take (else: no thrust rescaling)
PARAM_SET_TIMEOUT_S = 5.0  # longest one parameter write may take at start-up
CLOSE_TIMEOUT_S = 5.0  # longest each close() step (stop offboard, land) may take per vehicle
_COS_MIN = 1e-3  # clamp of cos θ in the Euler-rate kinematics (θ = ±90° is singular)
_ADDRESS = re.compile(r"^(?P<scheme>[a-z]+)://(?P<host>\[[^\]]*\]|[^:/]*):(?P<port>\d+)$")



class Px4Error(RuntimeError):
    """PX4 SITL could not be reached, prepared or commanded (names the vehicle and what failed)."""


# --------------------------------------------------------------------------------------------------------
# Pure conversions


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to [−π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def unwrap_angle(previous_rad: float, angle_rad: float) -> float:
    """``angle_rad`` shifted by a multiple of 2π to within π of ``previous_rad`` (continuous yaw)."""
    return previous_rad + wrap_angle(angle_rad - previous_rad)


def rotation_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The rotation R = Rz(yaw) Ry(pitch) Rx(roll) from body to world (Z-Y-X Euler angles)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _clamped_cos(pitch_rad: float) -> float:
    c = math.cos(pitch_rad)
    return math.copysign(max(abs(c), _COS_MIN), c)


def body_to_euler_rates(roll_rad: float, pitch_rad: float, omega_body: Sequence[float]) -> np.ndarray:
    """Z-Y-X Euler-angle rates (φ̇, θ̇, ψ̇) from the body angular velocity (p, q, r), same body frame (rad/s)."""
    p, q, r = omega_body
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    cp = _clamped_cos(pitch_rad)
    tp = math.sin(pitch_rad) / cp
    return np.array([p + sr * tp * q + cr * tp * r, cr * q - sr * r, (sr * q + cr * r) / cp])


def euler_to_body_rates(roll_rad: float, pitch_rad: float, euler_rates: Sequence[float]) -> np.ndarray:
    """The body angular velocity (p, q, r) from Z-Y-X Euler-angle rates (φ̇, θ̇, ψ̇) (rad/s)."""
    droll, dpitch, dyaw = euler_rates
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    return np.array([droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw])


def ned_to_enu_state(pos_ned: Sequence[float], vel_ned: Sequence[float], euler_ned_deg: Sequence[float],
                     rates_body_frd: Sequence[float],
                     origin_enu: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Our 12-state ξ (ENU, SPEC section 2) from PX4's telemetry.

    Args:
        pos_ned: local position (north, east, down) relative to the vehicle's EKF origin (m).
        vel_ned: velocity (north, east, down) (m/s).
        euler_ned_deg: roll, pitch, yaw of the FRD body in NED, Z-Y-X (deg).
        rates_body_frd: body angular velocity (roll, pitch, yaw rate) in FRD (rad/s).
        origin_enu: where the vehicle's EKF origin is in our world (m, ENU).

    Returns:
        ξ = [x ẋ y ẏ z ż φ φ̇ θ θ̇ ψ ψ̇] with ψ wrapped to [−π, π).
    """
    n, e, d = (float(v) for v in pos_ned)
    vn, ve, vd = (float(v) for v in vel_ned)
    roll_n, pitch_n, yaw_n = (math.radians(float(a)) for a in euler_ned_deg)
    # Euler rates in NED from FRD body rates; ENU rates are (φ̇, −θ̇, −ψ̇) of those (the angles map that way)
    droll, dpitch, dyaw = body_to_euler_rates(roll_n, pitch_n, [float(w) for w in rates_body_frd])
    ox, oy, oz = (float(v) for v in origin_enu)
    return np.array([
        e + ox, ve,
        n + oy, vn,
        -d + oz, -vd,
        roll_n, droll,
        -pitch_n, -dpitch,
        wrap_angle(math.pi / 2 - yaw_n), -dyaw,
    ])


@dataclass(frozen=True)
class NedState:
    """A vehicle state as PX4 reports it.

    Attributes:
        pos_ned: local position (north, east, down) (m).
        vel_ned: velocity (north, east, down) (m/s).
        euler_ned_deg: roll, pitch, yaw (deg), yaw wrapped to [−180, 180).
        rates_body_frd: body angular velocity in FRD (rad/s).
    """

    pos_ned: np.ndarray
    vel_ned: np.ndarray
    euler_ned_deg: np.ndarray
    rates_body_frd: np.ndarray


def enu_state_to_ned(xi: Sequence[float], origin_enu: Sequence[float] = (0.0, 0.0, 0.0)) -> NedState:
    """The inverse of :func:`ned_to_enu_state`: PX4's view of our state ξ."""
    x = np.asarray(xi, dtype=float)
    ox, oy, oz = (float(v) for v in origin_enu)
    roll_e, pitch_e, yaw_e = x[6], x[8], x[10]
    roll_n, pitch_n, yaw_n = roll_e, -pitch_e, wrap_angle(math.pi / 2 - yaw_e)
    rates = euler_to_body_rates(roll_n, pitch_n, [x[7], -x[9], -x[11]])
    return NedState(
        pos_ned=np.array([x[2] - oy, x[0] - ox, -(x[4] - oz)]),
        vel_ned=np.array([x[3], x[1], -x[5]]),
        euler_ned_deg=np.degrees([roll_n, pitch_n, yaw_n]),
        rates_body_frd=rates,
    )


def model_hover_fraction(af: Airframe) -> float:
    """The model's hover thrust as a fraction of its maximum, m g / (4 F_max)."""
    return af.hover_thrust_n / af.thrust_max_n


def thrust_fraction(collective_n: float, af: Airframe, hover_thrust_fraction: float | None = None) -> float:
    """PX4's normalised thrust for the model's collective thrust U4.

    Args:
        collective_n: U4 = F1 + F2 + F3 + F4 (N).
        af: the model's airframe (F_max, m, g).
        hover_thrust_fraction: PX4's hover throttle (``MPC_THR_HOVER``); None: no rescaling.

    Returns:
        U4 / (4 F_max), rescaled so that m g maps to ``hover_thrust_fraction`` when it is given; in [0, 1].
    """
    fraction = collective_n / (4.0 * af.thrust_max_n)
    if hover_thrust_fraction is not None:
        fraction *= hover_thrust_fraction / model_hover_fraction(af)
    return float(min(max(fraction, 0.0), 1.0))


def sample_prediction(prediction: np.ndarray, steps: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The plan's state ``steps`` (fractional) sampling periods after its first row, and its acceleration.

    Positions and velocities are interpolated linearly between the rows; the acceleration is the velocity's
    change over the row interval (the zero-order-hold thrust of that step gives a constant acceleration).
    Before the first row the first is used; past the last, the last, with no acceleration.

    Args:
        prediction: (n, 12) states ξ(k), ξ(k+1), … (n ≥ 1).
        steps: how far past step k (sampling periods, ≥ 0 is the useful range).
        dt_s: the sampling period Δt (s).

    Returns:
        ξ at that time (12,) and (ẍ, ÿ, z̈) (m/s², ENU).
    """
    n = len(prediction)
    if n == 1 or steps >= n - 1:
        return np.array(prediction[-1], dtype=float), np.zeros(3)
    s = max(steps, 0.0)
    j = int(s)
    w = s - j
    state = (1.0 - w) * prediction[j] + w * prediction[j + 1]
    accel = (prediction[j + 1, list(VEL)] - prediction[j, list(VEL)]) / dt_s
    return np.asarray(state, dtype=float), np.asarray(accel, dtype=float)


@dataclass(frozen=True)
class PositionSetpoint:
    """An offboard position + velocity + acceleration setpoint in PX4's local frame (NED).

    Attributes:
        pos_ned: north, east, down relative to the vehicle's EKF origin (m).
        vel_ned: velocity feed-forward (m/s).
        acc_ned: acceleration feed-forward (m/s²).
        yaw_deg: heading, clockwise from north (deg).
    """

    pos_ned: tuple[float, float, float]
    vel_ned: tuple[float, float, float]
    acc_ned: tuple[float, float, float]
    yaw_deg: float


@dataclass(frozen=True)
class AttitudeSetpoint:
    """An offboard attitude + collective thrust setpoint (MAVSDK ``Attitude``).

    Attributes:
        roll_deg, pitch_deg, yaw_deg: the FRD body's Z-Y-X Euler angles in NED (deg).
        thrust: collective thrust, normalised to [0, 1].
    """

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    thrust: float


def position_setpoint(state: np.ndarray, accel_enu: np.ndarray, origin_enu: Sequence[float],
                      yaw_rad: float | None = None) -> PositionSetpoint:
    """PX4's position setpoint for our state ξ and acceleration (ENU, world) of a vehicle with this origin; its
    heading is ``yaw_rad`` (ENU ψ) when given, else the state's ψ."""
    ned = enu_state_to_ned(state, origin_enu)
    ax, ay, az = (float(a) for a in accel_enu)
    yaw_deg = float(ned.euler_ned_deg[2]) if yaw_rad is None else math.degrees(wrap_angle(math.pi / 2 - yaw_rad))
    return PositionSetpoint(tuple(float(v) for v in ned.pos_ned), tuple(float(v) for v in ned.vel_ned),  # type: ignore[arg-type]
                            (ay, ax, -az), yaw_deg)


def attitude_setpoint(state: np.ndarray, thrusts: np.ndarray, af: Airframe,
                      hover_thrust_fraction: float | None) -> AttitudeSetpoint:
    """PX4's attitude setpoint: the plan's attitude at that time, the step's collective thrust U4 (2)."""
    ned = enu_state_to_ned(state)
    u4 = float((allocation_matrix(af) @ np.asarray(thrusts, dtype=float))[3])
    roll, pitch, yaw = (float(a) for a in ned.euler_ned_deg)
    return AttitudeSetpoint(roll, pitch, yaw, thrust_fraction(u4, af, hover_thrust_fraction))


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


PARAMETERS_FILE = Path(__file__).with_name("px4_params.toml")


def autopilot_parameters(cfg: PlantConfig) -> dict[str, int | float]:
    """Every PX4 parameter the plant sets at start-up: ``px4_params.toml``, the SIH vehicle of the airframe when
    the file asks for it, then the scenario's ``px4.parameters`` (later ones win)."""
    data = tomllib.loads(PARAMETERS_FILE.read_text())
    out: dict[str, int | float] = dict(sih_parameters(cfg.airframe)) if data.get("sih_vehicle_from_airframe") else {}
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


# --------------------------------------------------------------------------------------------------------
# The backend


@dataclass
class _Command:
    """What a vehicle flies: the newest control received, on the wall clock of the step it belongs to."""

    t0: float  # time.monotonic() when the states of the plan's first row were read
    thrust: np.ndarray
    prediction: np.ndarray


@dataclass
class _Vehicle:
    """One PX4 instance and what the plant knows of it (samples are written on the loop thread)."""

    id: int
    address: str
    origin: np.ndarray
    initial_yaw_rad: float
    mavsdk: Any = None
    system: Any = None
    telemetry: Any = None
    action: Any = None
    offboard: Any = None
    hover_fraction: float | None = None
    armed: bool = False
    pos_vel: Any = None
    euler: Any = None
    rates: Any = None
    flight_mode: Any = None
    updated: float = 0.0
    hold: Any = None  # the setpoint PX4 holds until the first plan arrives (the take-off point)
    command: _Command | None = None
    setpoints_sent: int = 0
    setpoint_errors: int = 0
    tasks: list[asyncio.Task[None]] = field(default_factory=list)


class Px4Plant:
    """The plant backend that drives one PX4 SITL per vehicle (see the module docstring).

    Construction sets the autopilots' parameters, connects, arms, takes off and starts offboard control of
    every vehicle, and returns once all hover at the take-off altitude with the scenario's initial heading.
    From then on a setpoint streamer per vehicle samples the newest plan prediction at the wall-clock time and
    sends it at ``px4.setpoint_rate_hz``; :meth:`command`, :meth:`apply` and :meth:`states` never wait on PX4.

    Raises:
        ConfigError: the configuration does not fit the PX4 backend.
        Px4Error: a vehicle could not be reached or prepared within ``px4.connect_timeout_s`` per phase.
    """

    def __init__(self, cfg: PlantConfig) -> None:
        addresses = validate(cfg)
        import mavsdk.asyncio  # noqa: F401  (MAVSDK only when PX4 is used; fails here if it is missing)

        self.cfg = cfg
        self.parameters = autopilot_parameters(cfg)
        origins = origin_offsets(cfg)
        self._vehicles = {
            v.id: _Vehicle(v.id, addr, origins[v.id], float(v.initial_state[ANG[2]]))
            for v, addr in zip(cfg.vehicles, addresses, strict=True)
        }
        self._lock = threading.Lock()
        self._yaw: dict[int, float] = {}  # last published ψ per vehicle, for unwrapping
        self._stale_warned: set[int] = set()
        self._closed = False
        self._streaming = False
        _route_mavsdk_log()
        self._loop = asyncio.new_event_loop()
        # Every MAVSDK call runs in an executor thread: enough of them that a vehicle whose calls hang cannot
        # starve the others' setpoints or telemetry.
        self._loop.set_default_executor(concurrent.futures.ThreadPoolExecutor(
            max_workers=8 * len(self._vehicles) + 4, thread_name_prefix="px4-mavsdk"))
        self._thread = threading.Thread(target=self._run_loop, name="px4-plant-loop", daemon=True)
        self._thread.start()
        if cfg.disturbance.bound > 0 or cfg.disturbance.gusts:
            log.info("px4: the scenario's disturbance model and gusts are not applied to PX4 SITL")
        try:
            self._call(self._setup_all(), timeout_s=None)
        except BaseException:
            self.close()
            raise

    # -- loop plumbing ---------------------------------------------------------------------------------

    def _run_loop(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_forever()

    def _call(self, coro: Coroutine[Any, Any, T], timeout_s: float | None) -> T:
        """Run ``coro`` on the loop thread and wait for its result (start-up and close only)."""
        future = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return future.result(timeout=timeout_s)
        except BaseException:  # a timeout, or Ctrl-C while waiting: the coroutine must not go on alone
            future.cancel()
            raise

    # -- start-up --------------------------------------------------------------------------------------

    async def _setup_all(self) -> None:
        tasks = [asyncio.ensure_future(self._setup(v)) for v in self._vehicles.values()]
        try:
            await asyncio.gather(*tasks)
        finally:
            for task in tasks:
                task.cancel()  # once one vehicle failed, the others need not go on
            await asyncio.gather(*tasks, return_exceptions=True)
        for v in self._vehicles.values():
            v.tasks.append(asyncio.ensure_future(self._stream(v)))
        self._streaming = True
        log.info("px4: %d vehicles hover at %.1f m in offboard mode; %s setpoints at %.0f Hz", len(tasks),
                 self.cfg.px4.takeoff_altitude_m, self.cfg.px4.setpoint, self.cfg.px4.setpoint_rate_hz)

    async def _setup(self, v: _Vehicle) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        timeout = self.cfg.px4.connect_timeout_s
        alt = self.cfg.px4.takeoff_altitude_m
        where = f"vehicle {v.id} ({v.address}, PX4 SITL instance {instance_of(v.address)})"
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout  # discovery and health share one bound
        try:
            v.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            await v.mavsdk.add_any_connection(v.address)
        except MavsdkError as exc:
            raise Px4Error(f"{where}: cannot open the connection: {exc}") from exc
        try:
            async with asyncio.timeout_at(deadline):
                v.system = await _discover_autopilot(v.mavsdk)
        except TimeoutError:
            raise Px4Error(f"{where}: no PX4 autopilot heard within {timeout:.1f} s (is the SITL instance "
                           f"running and sending MAVLink to this port?)") from None
        v.telemetry = TelemetryAsync(v.system)
        v.action = ActionAsync(v.system)
        v.offboard = OffboardAsync(v.system)
        try:
            v.tasks = [asyncio.ensure_future(t) for t in (
                self._request_rates(v),  # acknowledged commands: in the background, off the bounded path
                self._follow(v, v.telemetry.subscribe_position_velocity_ned(), "pos_vel"),
                self._follow(v, v.telemetry.subscribe_attitude_euler(), "euler"),
                self._follow(v, v.telemetry.subscribe_attitude_angular_velocity_body(), "rates"),
                self._follow(v, v.telemetry.subscribe_flight_mode(), "flight_mode"),
            )]
            health = await _first(v.telemetry.subscribe_health(),
                                  lambda h: h.is_armable and h.is_local_position_ok,
                                  max(deadline - loop.time(), 0.0), timeout,
                                  f"{where}: not armable with a valid local position")
            log.info("px4: %s healthy (%s)", where, _describe_health(health))
            await self._set_parameters(v, where)  # before arming: the vehicle and the failsafes it flies with
            v.hover_fraction = await self._hover_fraction(v)
            await v.action.set_takeoff_altitude(alt)
            await v.action.arm()
            v.armed = True
            await v.action.takeoff()
            pv = await _first(v.telemetry.subscribe_position_velocity_ned(),
                              lambda pv: -pv.position.down_m >= TAKEOFF_FRACTION * alt,
                              timeout, timeout, f"{where}: take-off to {alt:.1f} m not reached")
            yaw_ned_deg = math.degrees(wrap_angle(math.pi / 2 - v.initial_yaw_rad))
            v.hold = PositionNedYaw(pv.position.north_m, pv.position.east_m, -alt, yaw_ned_deg)
            await v.offboard.set_position_ned(v.hold)
            await v.offboard.start()
            tolerance = math.radians(HEADING_TOLERANCE_DEG)
            await _first(v.telemetry.subscribe_attitude_euler(),
                         lambda e: abs(wrap_angle(math.radians(e.yaw_deg - yaw_ned_deg))) <= tolerance,
                         timeout, timeout, f"{where}: heading {yaw_ned_deg:.0f}° (NED) not reached")
            # the flight mode comes with PX4's 1 Hz heartbeat: wait until it says offboard, so that the run's
            # check (a vehicle that leaves offboard fails the run) never reads the mode from before the start
            await _first(v.telemetry.subscribe_flight_mode(), lambda m: getattr(m, "name", "") == "OFFBOARD",
                         timeout, timeout, f"{where}: offboard mode not reported")
        except MavsdkError as exc:
            raise Px4Error(f"{where}: {exc}") from exc
        log.info("px4: %s in offboard hold, hover throttle %s", where,
                 "unknown" if v.hover_fraction is None else f"{v.hover_fraction:.3f}")

    async def _set_parameters(self, v: _Vehicle, where: str) -> None:
        """Write :func:`autopilot_parameters` (bounded per write; a refused one is a start-up error)."""
        from mavsdk.asyncio import MavsdkError
        from mavsdk.asyncio.plugins.param import ParamAsync

        param = ParamAsync(v.system)
        for name, value in self.parameters.items():
            setter = param.set_param_int if isinstance(value, int) else param.set_param_float
            try:
                await asyncio.wait_for(setter(name, value), PARAM_SET_TIMEOUT_S)
            except (MavsdkError, TimeoutError) as exc:
                raise Px4Error(f"{where}: parameter {name} = {value!r} not set: {exc or 'timeout'}") from exc
        log.info("px4: %s: %d parameters set", where, len(self.parameters))

    @staticmethod
    async def _request_rates(v: _Vehicle) -> None:
        from mavsdk.asyncio import MavsdkError

        for setter in (v.telemetry.set_rate_position_velocity_ned, v.telemetry.set_rate_attitude_euler):
            try:
                await setter(TELEMETRY_RATE_HZ)
            except MavsdkError as exc:  # PX4 keeps its default rate; the state is then older
                log.warning("px4: vehicle %d: %s: %s", v.id, setter.__name__, exc)

    @staticmethod
    async def _hover_fraction(v: _Vehicle) -> float | None:
        from mavsdk.asyncio import MavsdkError
        from mavsdk.asyncio.plugins.param import ParamAsync

        try:
            value = float(await asyncio.wait_for(ParamAsync(v.system).get_param_float("MPC_THR_HOVER"),
                                                 PARAM_TIMEOUT_S))
        except (MavsdkError, TimeoutError) as exc:
            log.warning("px4: vehicle %d: MPC_THR_HOVER unreadable (%s); thrust not rescaled", v.id, exc)
            return None
        return value if 0.0 < value < 1.0 else None

    async def _follow(self, v: _Vehicle, stream: AsyncIterator[Any], attr: str) -> None:
        """Keep the latest sample of a telemetry stream (until cancelled)."""
        async for sample in stream:
            with self._lock:
                setattr(v, attr, sample)
                if attr == "pos_vel":
                    v.updated = time.monotonic()

    # -- the setpoint streamer -------------------------------------------------------------------------

    async def _stream(self, v: _Vehicle) -> None:
        """Send vehicle v's setpoint at ``setpoint_rate_hz``: the newest plan sampled at the wall-clock time.

        Each send is awaited before the next, so a vehicle that stops answering holds up only its own stream
        (counted, logged once); the plant's clock never waits here.
        """
        from mavsdk.asyncio.plugins.offboard import AccelerationNed, Attitude, PositionNedYaw, VelocityNedYaw

        px4 = self.cfg.px4
        period = 1.0 / px4.setpoint_rate_hz
        steps_per_s = self.cfg.realtime_factor / self.cfg.dt_s
        yaw = v.initial_yaw_rad if px4.yaw == "initial" else None
        next_at = time.monotonic()
        while True:
            with self._lock:
                cmd = v.command
            try:
                if cmd is None or len(cmd.prediction) == 0:
                    await v.offboard.set_position_ned(v.hold)  # no plan yet: the take-off point
                else:
                    steps = (time.monotonic() - cmd.t0 + px4.setpoint_lead_s) * steps_per_s
                    state, accel = sample_prediction(cmd.prediction, steps, self.cfg.dt_s)
                    if px4.setpoint == "attitude":
                        a = attitude_setpoint(state, cmd.thrust, self.cfg.airframe, v.hover_fraction)
                        await v.offboard.set_attitude(Attitude(a.roll_deg, a.pitch_deg, a.yaw_deg, a.thrust))
                    else:
                        p = position_setpoint(state, accel, v.origin, yaw)
                        pos, vel = PositionNedYaw(*p.pos_ned, p.yaw_deg), VelocityNedYaw(*p.vel_ned, p.yaw_deg)
                        if px4.setpoint == "position-velocity":
                            await v.offboard.set_position_velocity_ned(pos, vel)
                        else:
                            await v.offboard.set_position_velocity_acceleration_ned(pos, vel,
                                                                                    AccelerationNed(*p.acc_ned))
                v.setpoints_sent += 1
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # refused (PX4 left offboard, ...): counted; the state check reports it
                v.setpoint_errors += 1
                if v.setpoint_errors == 1:
                    log.warning("px4: vehicle %d: setpoint refused: %s", v.id, exc)
            next_at = max(next_at + period, time.monotonic())
            await asyncio.sleep(next_at - time.monotonic())

    # -- the PlantBackend protocol ---------------------------------------------------------------------

    def _current(self, v: _Vehicle) -> np.ndarray:
        with self._lock:
            pv, euler, rates, updated, mode = v.pos_vel, v.euler, v.rates, v.updated, v.flight_mode
        if pv is None or euler is None or rates is None:
            raise Px4Error(f"vehicle {v.id}: no telemetry yet")
        age = time.monotonic() - updated
        if age > self.cfg.px4.telemetry_timeout_s:
            raise Px4Error(f"vehicle {v.id} ({v.address}): no telemetry for {age:.1f} s "
                           f"(px4.telemetry_timeout_s = {self.cfg.px4.telemetry_timeout_s:.1f} s): the autopilot "
                           f"stopped answering")
        if self._streaming and mode is not None and getattr(mode, "name", str(mode)) != "OFFBOARD":
            raise Px4Error(f"vehicle {v.id} ({v.address}) left offboard control: flight mode "
                           f"{getattr(mode, 'name', mode)}")
        if age > 0.5 and v.id not in self._stale_warned:
            self._stale_warned.add(v.id)
            log.warning("px4: vehicle %d: telemetry %.1f s old", v.id, age)
        return ned_to_enu_state(
            (pv.position.north_m, pv.position.east_m, pv.position.down_m),
            (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s),
            (euler.roll_deg, euler.pitch_deg, euler.yaw_deg),
            (rates.roll_rad_s, rates.pitch_rad_s, rates.yaw_rad_s),
            v.origin,
        )

    def states(self) -> dict[int, np.ndarray]:
        """The latest state of every vehicle (ENU, origin offsets added, ψ unwrapped over time).

        Raises:
            Px4Error: a vehicle's telemetry is older than ``px4.telemetry_timeout_s``, or it left offboard.
        """
        out = {}
        for i, v in self._vehicles.items():
            xi = self._current(v)
            xi[10] = unwrap_angle(self._yaw.get(i, v.initial_yaw_rad), xi[10])
            self._yaw[i] = float(xi[10])
            out[i] = xi
        return out

    def command(self, vehicle: int, k: int, thrust: np.ndarray, prediction: np.ndarray, t0: float) -> None:
        """The vehicle's streamer flies this control from now on (returns at once)."""
        cmd = _Command(t0, np.asarray(thrust, dtype=float), np.asarray(prediction, dtype=float))
        with self._lock:
            self._vehicles[vehicle].command = cmd

    def apply(self, k: int, thrusts: dict[int, np.ndarray]) -> None:
        """Nothing to integrate: PX4 flies on the wall clock. A vehicle whose control for k did not arrive
        keeps flying the newest plan it has (its prediction runs on; the sim plant holds the thrusts)."""

    def counters(self) -> dict[str, int]:
        """Setpoints sent and refused per vehicle."""
        out = {}
        for i, v in self._vehicles.items():
            out[f"setpoints_sent/{i}"] = v.setpoints_sent
            out[f"setpoint_errors/{i}"] = v.setpoint_errors
        return out

    def close(self) -> None:
        """Stop offboard control, land, release MAVSDK and end the loop thread (idempotent, bounded)."""
        if self._closed:
            return
        self._closed = True
        self._streaming = False
        if self._loop.is_running():
            try:
                self._call(self._shutdown(), timeout_s=4 * CLOSE_TIMEOUT_S + 5.0)
            except Exception as exc:  # closing must not mask why the run ended
                log.warning("px4: shutdown incomplete: %s", exc)
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=CLOSE_TIMEOUT_S)
        if not self._thread.is_alive():
            self._loop.close()
        _unroute_mavsdk_log()

    async def _shutdown(self) -> None:
        async def one(v: _Vehicle) -> None:
            for task in v.tasks:  # the streamer first: it must not send setpoints after offboard stops
                task.cancel()
            await asyncio.gather(*v.tasks, return_exceptions=True)
            if v.armed:  # PX4 holds on offboard stop, then lands; an unarmed vehicle is left alone
                for step in (v.offboard.stop, v.action.land):
                    try:
                        await asyncio.wait_for(step(), CLOSE_TIMEOUT_S)
                    except Exception as exc:
                        log.debug("px4: vehicle %d: %s on close: %s", v.id, step.__name__, exc)

        await asyncio.gather(*(one(v) for v in self._vehicles.values()), return_exceptions=True)
        # MAVSDK calls still blocked in executor threads (a command waiting for its ack) end by their own
        # timeouts; the instances are destroyed only after that, never under a running call.
        await self._loop.shutdown_default_executor()
        for v in self._vehicles.values():
            if v.mavsdk is not None:
                v.mavsdk.destroy()


async def _discover_autopilot(mavsdk: Any) -> Any:
    """Wait for a connected autopilot on this ``Mavsdk`` instance (unbounded: the caller bounds it).

    Waits on ``on_new_system()`` rather than ``Mavsdk.first_autopilot()``: in mavsdk 4.1.0, cancelling a
    pending ``first_autopilot()`` (one vehicle failed, the others' waits are cancelled) can make its timeout
    callback run into a released ctypes trampoline; that crashed the process here (SIGSEGV).
    """
    changed = asyncio.Event()

    async def watch() -> None:
        async for _ in mavsdk.on_new_system():
            changed.set()

    watcher = asyncio.ensure_future(watch())
    try:
        await asyncio.sleep(0)  # one turn of the loop, not a timed wait: the watcher subscribes first
        while True:
            for system in await mavsdk.get_systems():
                if await system.has_autopilot() and await system.is_connected():
                    return system
            await changed.wait()
            changed.clear()
    finally:
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)


async def _first(stream: AsyncIterator[T], pred: Callable[[T], bool], remaining_s: float, timeout_s: float,
                 what: str) -> T:
    """Wait for the first sample of ``stream`` that satisfies ``pred``.

    Args:
        stream: a telemetry subscription.
        pred: the condition.
        remaining_s: how long to wait (s).
        timeout_s: the configured bound the message names (s).
        what: what is awaited, for the message.

    Raises:
        Px4Error: no sample did within ``remaining_s``, or the stream ended.
    """
    last: T | None = None
    try:
        async with asyncio.timeout(remaining_s):
            async for sample in stream:
                last = sample
                if pred(sample):
                    return sample
    except TimeoutError:
        raise Px4Error(f"{what} within {timeout_s:.1f} s (last sample: {_describe(last)})") from None
    finally:
        aclose = getattr(stream, "aclose", None)
        if aclose is not None:
            await aclose()
    raise Px4Error(f"{what}: the telemetry stream ended")


def _describe_health(h: object) -> str:
    names = ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok",
             "is_magnetometer_calibration_ok", "is_local_position_ok", "is_global_position_ok",
             "is_home_position_ok", "is_armable")
    return ", ".join(f"{n.removeprefix('is_')}={getattr(h, n, '?')}" for n in names)


def _describe(sample: object) -> str:
    if sample is None:
        return "none"
    if hasattr(sample, "is_armable"):
        return _describe_health(sample)
    return repr(vars(sample)) if hasattr(sample, "__dict__") else repr(sample)


_LEVELS = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}
_mavsdk_log = logging.getLogger("mavsdk")
_log_routes = [0]


def _route_mavsdk_log() -> None:
    """Send the MAVSDK library's own log lines to the ``mavsdk`` logger instead of stdout."""
    from mavsdk.logging import log_subscribe

    def forward(level: int, message: str, _file: str | None, _line: int) -> bool:
        _mavsdk_log.log(_LEVELS.get(int(level), logging.INFO), "%s", message)
        return True  # handled: MAVSDK does not print it too

    if _log_routes[0] == 0:
        log_subscribe(forward)
    _log_routes[0] += 1


def _unroute_mavsdk_log() -> None:
    from mavsdk.logging import log_unsubscribe

    _log_routes[0] -= 1
    if _log_routes[0] == 0:
        log_unsubscribe()


__all__ = ["AttitudeSetpoint", "NedState", "PositionSetpoint", "Px4Error", "Px4Plant", "attitude_setpoint",
           "autopilot_parameters", "body_to_euler_rates", "enu_state_to_ned", "euler_to_body_rates", "instance_of",
           "model_hover_fraction", "ned_to_enu_state", "origin_offsets", "position_setpoint", "rotation_zyx",
           "sample_prediction", "sih_parameters", "thrust_fraction", "unwrap_angle", "validate",
           "vehicle_addresses", "wrap_angle"]
