"""The PX4 backend without PX4: frame conversions, the command mapping, configuration, failing to connect.

There is no PX4 SITL on the test machines, so nothing here flies: the conversions are checked against rotation
matrices built independently of them, the command mapping against the model's own dynamics, and the backend
only as far as it can go without a vehicle (validation, lazy import, a bounded, clean failure to connect).
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError
from plant.config import PlantConfig, Px4Config, VehicleSpec
from plant.model import dynamics, load_airframe
from plant.px4.frames import (
    attitude_setpoint,
    body_to_euler_rates,
    climb_only,
    enu_state_to_ned,
    euler_to_body_rates,
    model_hover_fraction,
    ned_to_enu_state,
    position_setpoint,
    rotation_zyx,
    sample_prediction,
    thrust_fraction,
    unwrap_angle,
    wrap_angle,
)
from plant.px4.link import Px4Error
from plant.px4.params import autopilot_parameters, origin_offsets, sih_parameters, validate, vehicle_addresses
from plant.px4.sensors import SensorConfig
from plant.px4.sih import SihPlant as Px4Plant

pytestmark = pytest.mark.unit

AF = load_airframe("paper")
ROOT = Path(__file__).resolve().parents[1]
T_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED -> ENU, written out here
S_BODY = np.diag([1.0, -1.0, -1.0])  # FRD -> FLU
RNG = np.random.default_rng(20240601)


def euler_zyx(r: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw of a rotation matrix R = Rz Ry Rx (away from θ = ±90°)."""
    return math.atan2(r[2, 1], r[2, 2]), -math.asin(r[2, 0]), math.atan2(r[1, 0], r[0, 0])


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def expm_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation exp([w]×)."""
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = skew(w / th)
    return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k


def random_euler_deg(n: int) -> np.ndarray:
    return np.column_stack([RNG.uniform(-60, 60, n), RNG.uniform(-60, 60, n), RNG.uniform(-180, 180, n)])


def plant_config(n: int = 2, **px4: object) -> PlantConfig:
    vehicles = tuple(VehicleSpec(i, (float(i), 0, -2.0 * i, 0, 0.5, 0, 0, 0, 0, 0, 0.1 * i, 0))
                     for i in range(1, n + 1))
    return PlantConfig(backend="px4", clock="realtime", dt_s=0.2, steps=10, rk4_substeps=2, airframe=AF,
                       vehicles=vehicles, px4=Px4Config(**{"simulator": "sih", **px4}))  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- angles


def test_wrap_and_unwrap() -> None:
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert unwrap_angle(3.1, -3.1) == pytest.approx(2 * math.pi - 3.1)  # no jump across ±π
    assert unwrap_angle(10.0, wrap_angle(10.05)) == pytest.approx(10.05)


# ---------------------------------------------------------------------------------------------- frames


def test_known_poses() -> None:
    """Level, at rest: north/east/down to x/y/z, headings north and east, a nose-up pitch."""
    xi = ned_to_enu_state((1.0, 2.0, -3.0), (0.1, 0.2, -0.3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(xi, [2.0, 0.2, 1.0, 0.1, 3.0, 0.3, 0, 0, 0, 0, math.pi / 2, 0], atol=1e-12)
    facing_east = ned_to_enu_state((0, 0, 0), (0, 0, 0), (0.0, 0.0, 90.0), (0, 0, 0))
    assert facing_east[10] == pytest.approx(0.0)
    facing_west = ned_to_enu_state((0, 0, 0), (0, 0, 0), (0.0, 0.0, -90.0), (0, 0, 0))
    assert abs(facing_west[10]) == pytest.approx(math.pi)
    nose_up = ned_to_enu_state((0, 0, 0), (0, 0, 0), (0.0, 10.0, 90.0), (0, 0, 0))  # facing east, nose up
    assert nose_up[8] == pytest.approx(-math.radians(10.0))
    # nose up while facing east: the thrust axis leans back, towards −x (west), in the model too
    f = np.full(4, AF.hover_thrust_n)
    assert dynamics(nose_up, f, AF)[1] < 0
    xi = ned_to_enu_state((0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), origin_enu=(5.0, -5.0, 0.5))
    np.testing.assert_allclose(xi[[0, 2, 4]], [5.0, -5.0, 0.5])


@pytest.mark.parametrize("euler_deg", random_euler_deg(20).tolist())
def test_attitude_is_the_same_rotation(euler_deg: list[float]) -> None:
    """The converted Euler angles give R_ENU←FLU = T R_NED←FRD S, rotation matrices built here."""
    r_ned = rotation_zyx(*np.radians(euler_deg))
    xi = ned_to_enu_state((0, 0, 0), (0, 0, 0), euler_deg, (0, 0, 0))
    np.testing.assert_allclose(rotation_zyx(xi[6], xi[8], xi[10]), T_WORLD @ r_ned @ S_BODY, atol=1e-12)


def test_rotation_zyx_is_rz_ry_rx() -> None:
    a, b, c = 0.3, -0.4, 1.1
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(rotation_zyx(a, b, c), rz @ ry @ rx, atol=1e-15)
    assert euler_zyx(rotation_zyx(a, b, c)) == pytest.approx((a, b, c))


@pytest.mark.parametrize("case", range(12))
def test_rates_match_finite_differences(case: int) -> None:
    """ENU Euler rates from FRD body rates agree with the attitude a rotation at those body rates reaches."""
    euler_deg = random_euler_deg(1)[0]
    omega_frd = RNG.uniform(-1.5, 1.5, 3)
    h = 1e-6
    r0 = rotation_zyx(*np.radians(euler_deg))
    r1 = r0 @ expm_so3(omega_frd * h)  # body-frame angular velocity
    xi = ned_to_enu_state((0, 0, 0), (0, 0, 0), euler_deg, omega_frd)
    e0 = np.array(euler_zyx(T_WORLD @ r0 @ S_BODY))
    e1 = np.array(euler_zyx(T_WORLD @ r1 @ S_BODY))
    d = (e1 - e0)
    d[2] = wrap_angle(d[2])
    np.testing.assert_allclose(xi[[7, 9, 11]], d / h, rtol=1e-4, atol=1e-4)


def test_euler_rate_kinematics_invert() -> None:
    for _ in range(50):
        roll, pitch = RNG.uniform(-1.2, 1.2, 2)
        w = RNG.uniform(-2, 2, 3)
        np.testing.assert_allclose(euler_to_body_rates(roll, pitch, body_to_euler_rates(roll, pitch, w)), w,
                                   atol=1e-10)


def test_round_trips() -> None:
    origin = (3.0, -4.0, 0.25)
    for _ in range(50):
        xi = RNG.uniform(-5, 5, 12)
        xi[[6, 8]] = RNG.uniform(-1.2, 1.2, 2)
        xi[10] = RNG.uniform(-math.pi, math.pi)
        ned = enu_state_to_ned(xi, origin)
        back = ned_to_enu_state(ned.pos_ned, ned.vel_ned, ned.euler_ned_deg, ned.rates_body_frd, origin)
        np.testing.assert_allclose(back, xi, atol=1e-9)
        again = enu_state_to_ned(back, origin)
        for a, b in ((ned.pos_ned, again.pos_ned), (ned.vel_ned, again.vel_ned),
                     (ned.euler_ned_deg, again.euler_ned_deg), (ned.rates_body_frd, again.rates_body_frd)):
            np.testing.assert_allclose(a, b, atol=1e-9)


@pytest.mark.parametrize("euler_deg", random_euler_deg(10).tolist())
def test_model_thrust_points_along_px4_thrust(euler_deg: list[float]) -> None:
    """The model's acceleration (1) is the thrust along PX4's −z_FRD axis, mapped to ENU, minus gravity."""
    xi = ned_to_enu_state((0, 0, 0), (0, 0, 0), euler_deg, (0, 0, 0))
    f = np.full(4, 6.0)
    acc = dynamics(xi, f, AF)[[1, 3, 5]]
    thrust_ned = rotation_zyx(*np.radians(euler_deg)) @ np.array([0.0, 0.0, -f.sum() / AF.mass_kg])
    np.testing.assert_allclose(acc, T_WORLD @ thrust_ned - [0, 0, AF.gravity_mps2], atol=1e-12)


# ---------------------------------------------------------------------------------------------- commands


def test_thrust_fraction_scales_and_clips() -> None:
    assert thrust_fraction(4 * AF.thrust_max_n, AF) == pytest.approx(1.0)
    assert thrust_fraction(0.0, AF) == 0.0
    assert thrust_fraction(-1.0, AF) == 0.0
    assert thrust_fraction(4 * AF.thrust_max_n, AF, hover_thrust_fraction=0.6) == 1.0  # clipped
    half = AF.mass_kg * AF.gravity_mps2 / 2
    assert thrust_fraction(half, AF, hover_thrust_fraction=0.6) == pytest.approx(0.3)
    assert thrust_fraction(AF.mass_kg * AF.gravity_mps2, AF) == pytest.approx(model_hover_fraction(AF))


def straight_plan(n: int, v: np.ndarray, dt: float, a: np.ndarray | None = None) -> np.ndarray:
    """States of a point moving from (1, 2, 3) with velocity v and constant acceleration a."""
    a = np.zeros(3) if a is None else a
    t = np.arange(n)[:, None] * dt
    p = np.array([1.0, 2.0, 3.0]) + v * t + 0.5 * a * t**2
    x = np.zeros((n, 12))
    x[:, [0, 2, 4]] = p
    x[:, [1, 3, 5]] = v + a * t
    x[:, 10] = 0.3
    return x


def test_sample_prediction_interpolates_and_holds_the_end() -> None:
    dt = 0.2
    a = np.array([0.5, -1.0, 2.0])
    plan = straight_plan(6, np.array([1.0, 0.0, -0.5]), dt, a)
    state, acc = sample_prediction(plan, 2.5, dt)
    np.testing.assert_allclose(state, 0.5 * (plan[2] + plan[3]))
    np.testing.assert_allclose(acc, a, atol=1e-12)  # the velocity's change over the row interval
    np.testing.assert_allclose(sample_prediction(plan, -3.0, dt)[0], plan[0])  # before the plan: its start
    end, end_acc = sample_prediction(plan, 9.0, dt)  # past its end: the last state, no acceleration
    np.testing.assert_allclose(end, plan[-1])
    np.testing.assert_allclose(end_acc, 0.0)
    one, _ = sample_prediction(plan[:1], 0.7, dt)
    np.testing.assert_allclose(one, plan[0])


def test_position_setpoint_is_the_state_in_px4s_frame() -> None:
    xi = np.zeros(12)
    xi[[0, 1, 2, 3, 4, 5, 10]] = [3.0, 0.5, -1.0, 0.25, 5.0, -0.1, 0.0]  # ψ = 0: facing east
    sp = position_setpoint(xi, np.array([0.1, 0.2, 0.3]), origin_enu=(1.0, 1.0, 0.0))
    assert sp.pos_ned == pytest.approx((-2.0, 2.0, -5.0))  # north = y − oy, east = x − ox, down = −z
    assert sp.vel_ned == pytest.approx((0.25, 0.5, 0.1))
    assert sp.acc_ned == pytest.approx((0.2, 0.1, -0.3))
    assert sp.yaw_deg == pytest.approx(90.0)  # east, clockwise from north


def test_climb_only_keeps_the_plans_climb_over_the_start() -> None:
    """Before lift-off (px4.liftoff_height_m) PX4 is sent the plan's height, climb rate and vertical acceleration
    over the start's horizontal position, standing still there: no tilt against the ground."""
    xi = np.arange(12, dtype=float) + 1.0
    state, acc = climb_only(xi, np.array([2.0, -3.0, 4.0]), (-5.0, 0.5, 0.0))
    np.testing.assert_allclose(state[[0, 2]], [-5.0, 0.5])  # x, y: the start
    np.testing.assert_allclose(state[[1, 3]], 0.0)  # no horizontal velocity
    np.testing.assert_allclose(acc, [0.0, 0.0, 4.0])
    keep = [4, 5, 6, 7, 8, 9, 10, 11]  # z, ż, the attitude and its rates: the plan's
    np.testing.assert_allclose(state[keep], xi[keep])
    assert xi[0] == 1.0  # the plan itself is not changed


def test_attitude_setpoint_is_the_plans_attitude_and_collective_thrust() -> None:
    xi = np.zeros(12)
    xi[[6, 8, 10]] = [0.1, 0.2, math.pi / 2]  # ψ = 90°: facing north
    sp = attitude_setpoint(xi, np.full(4, AF.hover_thrust_n), AF, hover_thrust_fraction=0.5)
    assert (sp.roll_deg, sp.pitch_deg, sp.yaw_deg) == pytest.approx((math.degrees(0.1), -math.degrees(0.2), 0.0))
    assert sp.thrust == pytest.approx(0.5)  # the model's hover is PX4's hover throttle


def test_autopilot_parameters_file_then_scenario() -> None:
    import dataclasses

    cfg = plant_config(1)
    params = autopilot_parameters(cfg)
    assert params["COM_OBL_RC_ACT"] == 4 and isinstance(params["COM_OBL_RC_ACT"], int)
    assert params["SIH_KDV"] == 0.0 and isinstance(params["SIH_KDV"], float)
    over = autopilot_parameters(dataclasses.replace(cfg, px4=Px4Config(simulator="sih",
                                                                       parameters={"SIH_KDV": 0.5, "MY_P": 2})))
    assert over["SIH_KDV"] == 0.5 and over["MY_P"] == 2
    sih = sih_parameters(AF)
    assert sih["SIH_MASS"] == AF.mass_kg and sih["SIH_T_MAX"] == AF.thrust_max_n
    assert sih["MPC_THR_HOVER"] == pytest.approx(model_hover_fraction(AF))
    with pytest.raises(ConfigError, match="parameters.bad name"):
        Px4Config(parameters={"bad name": 1})


# ---------------------------------------------------------------------------------------------- config


def test_vehicle_addresses() -> None:
    assert vehicle_addresses("udpin://0.0.0.0:14540", 3) == (
        "udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542")
    assert vehicle_addresses("udp://:14540", 2) == ("udp://:14540", "udp://:14541")
    assert vehicle_addresses("tcpout://px4:5760", 1) == ("tcpout://px4:5760",)
    for bad in ("14540", "udp://14540", "udpin://0.0.0.0", "serial:///dev/ttyUSB0:57600", "udp://:x"):
        with pytest.raises(ConfigError, match="system_address_base"):
            vehicle_addresses(bad, 1)
    with pytest.raises(ConfigError, match="65535"):
        vehicle_addresses("udp://:65535", 2)


def test_the_hil_plant_is_allowed_its_landing_after_a_stop() -> None:
    """The orchestrator waits ``px4.land_wall_timeout_s`` longer for the hil plant (it lands the vehicles in
    lockstep first); PX4's SIH vehicles land on their own clock, and the sim plant has nothing to land."""
    hil = PlantConfig(backend="px4", clock="lockstep", dt_s=0.2, steps=1, rk4_substeps=1, airframe=AF,
                      vehicles=(VehicleSpec(1, (0.0,) * 12),), px4=Px4Config(land_wall_timeout_s=42.0))
    assert hil.stop_allowance_s == 42.0
    assert plant_config(1).stop_allowance_s == 0.0
    assert dataclasses.replace(hil, backend="sim").stop_allowance_s == 0.0
    with pytest.raises(ConfigError, match="land_wall_timeout_s"):
        Px4Config(land_wall_timeout_s=0.0)


def test_validate() -> None:
    assert validate(plant_config(3)) == ("udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542")
    with pytest.raises(ConfigError, match="clock"):  # PlantConfig itself refuses PX4's SIH with lockstep
        PlantConfig(backend="px4", clock="lockstep", dt_s=0.2, steps=1, rk4_substeps=1, airframe=AF,
                    vehicles=(VehicleSpec(1, (0.0,) * 12),), px4=Px4Config(simulator="sih"))
    # the PX4 simulator (hil) runs in lockstep; a step must be a whole number of sensor periods
    PlantConfig(backend="px4", clock="lockstep", dt_s=0.2, steps=1, rk4_substeps=1, airframe=AF,
                vehicles=(VehicleSpec(1, (0.0,) * 12),))
    with pytest.raises(ConfigError, match="px4.sensors.imu_rate_hz"):
        PlantConfig(backend="px4", clock="lockstep", dt_s=0.2, steps=1, rk4_substeps=1, airframe=AF,
                    vehicles=(VehicleSpec(1, (0.0,) * 12),), px4=Px4Config(sensors=SensorConfig(imu_rate_hz=240.5)))
    cfg = plant_config(2)
    for bad, field in (
        ({"px4": Px4Config(system_address_base="udpin://0.0.0.0:14000")}, "px4.system_address_base"),
        ({"vehicles": (VehicleSpec(1, (0.0,) * 12), VehicleSpec(3, (0.0,) * 12))}, "vehicles"),
        ({"backend": "sim"}, "backend"),
    ):
        with pytest.raises(ConfigError, match=field):
            validate(dataclasses.replace(cfg, **bad))  # type: ignore[arg-type]
        with pytest.raises(ConfigError, match=field):  # before any connection is tried
            Px4Plant(dataclasses.replace(cfg, **bad))  # type: ignore[arg-type]


def test_px4_config_checks_its_fields() -> None:
    for bad, field in (({"takeoff_altitude_m": 0.0}, "takeoff_altitude_m"), ({"connect_timeout_s": -1.0},
                       "connect_timeout_s"), ({"setpoint_rate_hz": 0.0}, "setpoint_rate_hz"),
                       ({"setpoint_lead_s": -0.1}, "setpoint_lead_s"), ({"telemetry_timeout_s": 0.0},
                       "telemetry_timeout_s"), ({"liftoff_height_m": -0.3}, "liftoff_height_m")):
        with pytest.raises(ConfigError, match=field):
            Px4Config(**bad)  # type: ignore[arg-type]


def test_origin_offsets_are_the_initial_positions() -> None:
    offsets = origin_offsets(plant_config(2))
    np.testing.assert_allclose(offsets[1], [1.0, -2.0, 0.5])
    np.testing.assert_allclose(offsets[2], [2.0, -4.0, 0.5])


def test_mavsdk_is_imported_lazily() -> None:
    code = ("import sys, plant.px4.hil, plant.px4.sih, plant.__main__; "
            "sys.exit(1 if any(m == 'mavsdk' or m.startswith('mavsdk.') for m in sys.modules) else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------------------------------------- no SITL


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children_of_this_process() -> list[str]:
    pid = os.getpid()
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            out += Path(f"/proc/{pid}/task/{task}/children").read_text().split()
        except FileNotFoundError:
            pass  # the thread ended meanwhile
    return out


def test_no_sitl_fails_clearly_within_the_timeout() -> None:
    """Nothing listens: construction fails naming vehicle and address, in about connect_timeout_s, cleanly.

    MAVSDK 4.x runs in-process (no mavsdk_server), so "cleanly" means: no child process, the loop thread gone.
    """
    before = children_of_this_process()
    port = free_udp_port()
    cfg = plant_config(2, system_address_base=f"udpin://127.0.0.1:{port}", connect_timeout_s=0.5)
    t0 = time.monotonic()
    want = (rf"vehicle [12] \(udpin://127\.0\.0\.1:({port}|{port + 1}), PX4 SITL instance \d+\): "
            r"no PX4 autopilot heard within 0\.5 s")
    with pytest.raises(Px4Error, match=want):
        Px4Plant(cfg)
    elapsed = time.monotonic() - t0
    assert 0.5 <= elapsed < 4.0, elapsed
    assert not [t for t in threading.enumerate() if t.name == "px4-plant-loop"]
    assert children_of_this_process() == before


def test_unusable_address_fails_at_once() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        cfg = plant_config(1, system_address_base=f"udpin://127.0.0.1:{port}", connect_timeout_s=30.0)
        t0 = time.monotonic()
        with pytest.raises(Px4Error, match="cannot open the connection"):
            Px4Plant(cfg)
        assert time.monotonic() - t0 < 5.0


def test_heartbeat_only_autopilot_is_found_then_fails_on_health() -> None:
    """A MAVSDK instance posing as an autopilot (heartbeats only) is discovered; the health wait is bounded.

    Discovery and health share the one ``connect_timeout_s``; the error comes after it plus the time MAVSDK
    needs to give up on an unanswered command still in flight (the telemetry-rate requests), about 5 s.
    """
    from mavsdk import ComponentType, Configuration, Mavsdk

    port = free_udp_port()
    autopilot = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    try:
        assert autopilot.add_any_connection(f"udpout://127.0.0.1:{port}").name == "SUCCESS"
        cfg = plant_config(1, system_address_base=f"udpin://127.0.0.1:{port}", connect_timeout_s=1.5)
        t0 = time.monotonic()
        want = r"vehicle 1 \(udpin://.*\): not armable with a valid local position within 1\.5 s \(last"
        with pytest.raises(Px4Error, match=want):
            Px4Plant(cfg)
        assert 1.5 <= time.monotonic() - t0 < 15.0
    finally:
        autopilot.destroy()
    assert not [t for t in threading.enumerate() if t.name == "px4-plant-loop"]
