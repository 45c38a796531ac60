"""The one dynamics definition: hover, signs, CasADi against NumPy, allocation, bounds, disturbance."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ConfigError, build, to_mapping
from plant.model import (
    NX,
    Airframe,
    allocation_matrix,
    attitude_quaternion,
    casadi_dynamics,
    casadi_step,
    dynamics,
    failsafe_thrust,
    load_airframe,
    rk4_step,
)
from plant.sim import Disturbance

pytestmark = pytest.mark.unit
AF = load_airframe("paper")


def test_table1_airframe() -> None:
    assert (AF.mass_kg, AF.ixx_kgm2, AF.iyy_kgm2, AF.izz_kgm2, AF.arm_m) == (2.0, 0.456, 0.456, 0.641, 0.15)
    assert AF.hover_thrust_n == pytest.approx(2.0 * 9.81 / 4)


def test_hover_holds_position() -> None:
    x0 = np.zeros(NX)
    x0[[0, 2, 4]] = (1.0, -2.0, 5.0)
    x = x0
    for _ in range(50):
        x = rk4_step(x, np.full(4, AF.hover_thrust_n), AF, 0.2, 2)
    np.testing.assert_allclose(x, x0, atol=1e-12)


@pytest.mark.parametrize(
    ("angle_index", "accel_index", "sign"),
    [(8, 1, +1.0), (6, 3, -1.0)],  # pitch θ > 0 accelerates +x; roll φ > 0 accelerates −y (ENU, ψ = 0)
)
def test_tilt_accelerates_as_the_model_says(angle_index: int, accel_index: int, sign: float) -> None:
    x = np.zeros(NX)
    x[angle_index] = 0.1
    dx = dynamics(x, np.full(4, AF.hover_thrust_n), AF)
    assert np.sign(dx[accel_index]) == sign
    assert dx[5] < 0  # tilted at hover thrust: it sinks (z up)


def test_roll_torque_spins_up_roll_rate() -> None:
    f = np.full(4, AF.hover_thrust_n)
    f[[1, 2]] += 0.5  # (2): U1 = d(−F1 + F2 + F3 − F4) > 0
    f[[0, 3]] -= 0.5
    dx = dynamics(np.zeros(NX), f, AF)
    assert dx[7] == pytest.approx(AF.arm_m * 2.0 / AF.ixx_kgm2)
    assert dx[9] == pytest.approx(0.0) and dx[11] == pytest.approx(0.0)


def test_casadi_and_numeric_agree() -> None:
    rng = np.random.default_rng(3)
    f_sym, step_sym = casadi_dynamics(AF), casadi_step(AF, 0.2, 2)
    for _ in range(20):
        x = rng.normal(scale=0.5, size=NX)
        u = rng.uniform(0, 15, size=4)
        np.testing.assert_allclose(np.array(f_sym(x, u)).ravel(), dynamics(x, u, AF), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.array(step_sym(x, u)).ravel(), rk4_step(x, u, AF, 0.2, 2), rtol=1e-12,
                                   atol=1e-12)


def test_allocation_is_invertible_with_corrected_yaw_row() -> None:
    a = allocation_matrix(AF)
    assert abs(np.linalg.det(a)) > 1e-6
    # yaw and roll rows differ (as printed, (2) repeats roll's sign pattern and is singular)
    assert not np.allclose(np.sign(a[0]), np.sign(a[2]))
    u = np.array([0.1, -0.2, 0.01, 19.62])
    np.testing.assert_allclose(a @ np.linalg.solve(a, u), u)


def test_airframe_bounds_are_validated() -> None:
    data = to_mapping(AF)
    data["thrust_max_n"] = 4.0  # below hover
    with pytest.raises(ConfigError, match="thrust_max_n"):
        build(Airframe, data, "airframe")
    data = to_mapping(AF)
    data["mass_kg"] = -1.0
    with pytest.raises(ConfigError, match="airframe.mass_kg"):
        build(Airframe, data, "airframe")


def test_unknown_airframe_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="no airframe"):
        load_airframe("nope")


def test_disturbance_is_bounded_and_seeded_per_vehicle() -> None:
    a, b, c = Disturbance(0.015, 0, 1), Disturbance(0.015, 0, 1), Disturbance(0.015, 0, 2)
    wa = np.array([a.draw() for _ in range(500)])
    wb = np.array([b.draw() for _ in range(500)])
    wc = np.array([c.draw() for _ in range(500)])
    norms = np.linalg.norm(wa, axis=1)
    assert norms.max() <= 0.015 + 1e-15
    assert norms.mean() == pytest.approx(0.0075, rel=0.1)  # magnitude uniform in [0, ω̄]
    np.testing.assert_array_equal(wa, wb)
    assert not np.allclose(wa, wc)


def test_attitude_quaternion_rotates_the_thrust_axis_as_the_dynamics_do() -> None:
    """The scene's vehicle orientation is the model's: R(q) e_z is the direction (1) accelerates along."""
    af = AF
    rng = np.random.default_rng(3)
    for phi, theta, psi in rng.uniform(-1.0, 1.0, (20, 3)):
        xi = np.zeros(12)
        xi[6], xi[8], xi[10] = phi, theta, psi
        acc = dynamics(xi, np.full(4, 2 * af.hover_thrust_n), af)[[1, 3, 5]] + [0, 0, af.gravity_mps2]
        x, y, z, w = attitude_quaternion(phi, theta, psi)
        axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])  # R(q)[:, 2]
        assert np.allclose(axis * np.linalg.norm(acc), acc, atol=1e-9)
        assert np.isclose(x * x + y * y + z * z + w * w, 1.0)


def test_the_failsafe_levels_a_tumbling_vehicle_and_stops_its_sink() -> None:
    """From 0.4 rad of roll, −0.3 of pitch, spinning and sinking at 2 m/s, 3 s of failsafe thrust leave it level,
    still, and hardly sinking; its thrusts stay within the airframe's bounds."""
    xi = np.zeros(NX)
    xi[5], xi[6], xi[7], xi[8], xi[9], xi[11] = -2.0, 0.4, 1.0, -0.3, -0.5, 0.8
    for _ in range(15):
        thrust = failsafe_thrust(xi, AF)
        assert np.all((AF.thrust_min_n <= thrust) & (thrust <= AF.thrust_max_n))
        xi = rk4_step(xi, thrust, AF, 0.2, 4)
    assert np.abs(xi[[6, 7, 8, 9, 11]]).max() < 0.02, xi
    assert abs(xi[5]) < 0.2, xi[5]
    level = np.zeros(NX)
    assert np.allclose(failsafe_thrust(level, AF), AF.hover_thrust_n)  # at rest it hovers
