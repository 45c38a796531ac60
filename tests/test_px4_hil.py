"""The ``hil`` PX4 plant without PX4: its sensor models, its airframe parameters, its simulator link against a
scripted PX4 (pymavlink on the other end of the TCP link), the ground and the estimate's conversions."""

from __future__ import annotations

import math
import socket
import threading
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from common.config import ConfigError, build
from plant.model import allocation_matrix, hover_linearisation, load_airframe
from plant.px4.hil import ground_contact, quaternion_to_euler
from plant.px4.params import hil_airframe_parameters
from plant.px4.sensors import (
    EKF2_NOISE_FLOOR,
    SensorConfig,
    SensorModel,
    ekf2_parameters,
    enu_to_geodetic,
    geodetic_to_enu,
    isa_pressure_hpa,
)
from plant.px4.simulator import AutopilotLost, SimulatorServer
from tests.conftest import wait_for

pytestmark = pytest.mark.unit
AF = load_airframe("paper")


def hover_state(yaw: float = 0.0) -> np.ndarray:
    x = np.zeros(12)
    x[4], x[10] = 3.0, yaw
    return x


def test_perfect_imu_at_hover_reads_gravity_in_frd_and_no_rotation() -> None:
    m = SensorModel(SensorConfig(preset="perfect"), AF, seed=0, vehicle=1)
    s = m.imu(hover_state(), np.zeros(12), with_mag=True, with_baro=True)
    np.testing.assert_allclose(s.accel, [0.0, 0.0, -AF.gravity_mps2], atol=1e-12)  # PX4 reads -g on z at rest
    np.testing.assert_allclose(s.gyro, 0.0, atol=1e-12)
    assert s.pressure_hpa == pytest.approx(isa_pressure_hpa(488.0 + 3.0))


def test_magnetometer_turns_with_the_heading() -> None:
    m = SensorModel(SensorConfig(preset="perfect"), AF, seed=0, vehicle=1)
    field = SensorConfig().magnetic_field.ned()
    # facing north (ENU psi = pi/2) the FRD body is aligned with NED: the body reads the NED field itself
    np.testing.assert_allclose(m.imu(hover_state(math.pi / 2), np.zeros(12), True, False).mag, field, atol=1e-12)
    # facing east (psi = 0): body x is east, body y (right) is south
    east = m.imu(hover_state(0.0), np.zeros(12), True, False).mag
    np.testing.assert_allclose(east, [field[1], -field[0], field[2]], atol=1e-12)


def test_body_rates_reach_the_gyro_in_frd() -> None:
    m = SensorModel(SensorConfig(preset="perfect"), AF, seed=0, vehicle=1)
    x, xd = hover_state(), np.zeros(12)
    xd[[6, 8, 10]] = [0.1, 0.2, 0.3]  # level: the angles' rates are body rates (FLU)
    np.testing.assert_allclose(m.imu(x, xd, False, False).gyro, [0.1, -0.2, -0.3], atol=1e-12)


def test_typical_noise_has_the_data_sheet_sigma_and_is_seeded() -> None:
    cfg = SensorConfig(preset="typical")
    a, b = (SensorModel(cfg, AF, seed=3, vehicle=2) for _ in range(2))
    gyro = np.array([a.imu(hover_state(), np.zeros(12), False, False).gyro for _ in range(4000)])
    again = np.array([b.imu(hover_state(), np.zeros(12), False, False).gyro for _ in range(4000)])
    np.testing.assert_array_equal(gyro, again)  # one seeded stream per vehicle
    sigma = cfg.gyro_noise_density * math.sqrt(cfg.imu_rate_hz)
    assert np.std(np.diff(gyro, axis=0)) / math.sqrt(2) == pytest.approx(sigma, rel=0.1)
    # EKF2 is told the noise, never below its floor (PX4's default for the IMU)
    assert ekf2_parameters(cfg)["EKF2_GYR_NOISE"] == pytest.approx(max(sigma, EKF2_NOISE_FLOOR["EKF2_GYR_NOISE"]))
    noisy = SensorConfig(preset="typical", gyro_noise_density=0.002)
    assert ekf2_parameters(noisy)["EKF2_GYR_NOISE"] == pytest.approx(0.002 * math.sqrt(250.0))


def test_gps_round_trip_and_gauss_markov_error() -> None:
    cfg = SensorConfig(preset="typical")
    p = np.array([12.5, -30.25, 4.0])
    np.testing.assert_allclose(geodetic_to_enu(*enu_to_geodetic(p, cfg), cfg), p, atol=1e-6)
    m = SensorModel(cfg, AF, seed=0, vehicle=1)
    x = hover_state()
    errors = np.array([geodetic_to_enu(f.lat_deg, f.lon_deg, f.alt_m, cfg) - x[[0, 2, 4]]
                       for f in (m.gps(x, np.zeros(12)) for _ in range(3000))])
    assert 0.3 * cfg.gps_sigma_h_m < np.std(errors[:, 0]) < 3 * cfg.gps_sigma_h_m
    # correlated over the fixes (tau = 60 s at 10 Hz), not white
    assert np.corrcoef(errors[:-1, 0], errors[1:, 0])[0, 1] > 0.9


def test_sensor_presets_and_their_errors() -> None:
    assert build(SensorConfig, {"preset": "perfect", "baro_noise_m": 0.5}).baro_noise_m == 0.5
    with pytest.raises(ConfigError, match="preset"):
        build(SensorConfig, {"preset": "military"})
    with pytest.raises(ConfigError, match="gyro_noise_density"):
        build(SensorConfig, {"gyro_noise_density": -1.0})


def test_px4_rotor_geometry_is_the_models_allocation() -> None:
    """PX4's effectiveness of rotors at CA_ROTORn_(PX, PY) with moment ratio KM, thrust along −z of FRD, is our
    allocation (2) seen in FRD: roll the same, pitch and yaw with the sign of the flipped y and z axes."""
    p = hil_airframe_parameters(AF)
    eff = np.zeros((4, 4))
    for n in range(4):
        px, py, km = p[f"CA_ROTOR{n}_PX"], p[f"CA_ROTOR{n}_PY"], p[f"CA_ROTOR{n}_KM"]
        # moment = r x (0, 0, -1) - km (0, 0, -1) per newton; thrust magnitude 1
        eff[:, n] = [-py, px, km, 1.0]
    frd = np.diag([1.0, -1.0, -1.0, 1.0]) @ allocation_matrix(AF)
    np.testing.assert_allclose(eff, frd)
    assert p["MPC_THR_HOVER"] == pytest.approx(AF.hover_thrust_n / AF.thrust_max_n, abs=1e-4)
    hover_linearisation(AF, 0.2, 2)  # the same airframe file feeds both


def test_ground_holds_a_vehicle_that_would_sink() -> None:
    x = np.zeros((12, 2))
    x[4], x[5], x[6] = [-0.01, 1.0], [-0.5, 0.2], [0.1, 0.0]
    g = ground_contact(x)
    assert g[4, 0] == 0.0 and g[5, 0] == 0.0 and g[6, 0] == 0.0  # on the ground: level, still
    np.testing.assert_array_equal(g[:, 1], x[:, 1])  # in the air: untouched


def test_quaternion_to_euler_inverts_zyx() -> None:
    roll, pitch, yaw = 0.1, -0.2, 2.5
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy)
    np.testing.assert_allclose(quaternion_to_euler(*q), (roll, pitch, yaw), atol=1e-12)


# ------------------------------------------------------------------------ the simulator link, scripted PX4


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ScriptedPx4:
    """The PX4 end of the link: connects, answers ``answers`` sensor messages with ``HIL_ACTUATOR_CONTROLS`` (after
    ``skip_first`` unanswered ones), then stays connected and silent, as a frozen PX4."""

    def __init__(self, port: int, answers: int, skip_first: int = 2) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.answers, self.skip_first = answers, skip_first
        self.sensors: list[int] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except OSError:
                return
            if not data:
                return
            for msg in self.mav.parse_buffer(data) or ():
                if msg.get_msgId() != mavlink.MAVLINK_MSG_ID_HIL_SENSOR:
                    continue
                self.sensors.append(msg.time_usec)
                if self.skip_first < len(self.sensors) <= self.answers:  # silent while PX4 starts, then answers
                    self.sock.sendall(mavlink.MAVLink_hil_actuator_controls_message(
                        msg.time_usec, [0.3, 0.3, 0.3, 0.3] + [0.0] * 12, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0
                    ).pack(self.mav))


@pytest.fixture
def link() -> Iterator[tuple[SimulatorServer, int]]:
    port = free_port()
    server = SimulatorServer({1: port})
    yield server, port
    server.close()


def test_the_link_steps_on_until_px4_answers_then_waits_for_each_answer(link) -> None:
    server, port = link
    px4 = ScriptedPx4(port, answers=40, skip_first=2)
    assert server.accept(5.0) == set()
    imu = SensorModel(SensorConfig(preset="perfect"), AF, 0, 1).imu(hover_state(), np.zeros(12), False, False)
    got = []
    for t in range(1, 31):
        server.send_sensors(t * 4000, {1: imu})
        if not got or got[-1] is None:  # before PX4's first answer nothing is waited for: let it read this one
            wait_for(lambda t=t: len(px4.sensors) >= t, 5, f"the scripted PX4 to read sensor message {t}")
        a = server.actuators(5.0)[1]
        got.append(None if a is None else a.time_usec)
    assert px4.sensors[:30] == [t * 4000 for t in range(1, 31)]
    first = next(n for n, g in enumerate(got) if g is not None)
    # from PX4's first answer on, every sensor message's own answer (matched by its stamp) was waited for
    assert got[first + 1:] == [t * 4000 for t in range(first + 2, 31)]


def test_a_px4_that_stops_answering_is_named_within_the_timeout(link) -> None:
    server, port = link
    px4 = ScriptedPx4(port, answers=4, skip_first=0)
    assert server.accept(5.0) == set()
    imu = SensorModel(SensorConfig(preset="perfect"), AF, 0, 1).imu(hover_state(), np.zeros(12), False, False)
    server.send_sensors(4000, {1: imu})
    wait_for(lambda: server.actuators(0.5)[1] is not None, 5, "the scripted PX4's first answer")
    with pytest.raises(AutopilotLost, match=rf"vehicle 1 \(simulator port {port}\).*within 0\.5 s"):
        for t in range(2, 10):
            server.send_sensors(t * 4000, {1: imu})
            server.actuators(0.5)
    assert len(px4.sensors) == 5  # it answered four, then the fifth was waited for in vain


def test_a_px4_missing_at_start_is_reported(link) -> None:
    server, _port = link
    assert server.accept(0.2) == {1}
