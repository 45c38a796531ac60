"""Frames and setpoints at the PX4 boundary (docs/method.md: ENU inside, NED only here), pure functions.

World: x_ENU = east = y_NED, y_ENU = north = x_NED, z_ENU = −z_NED; velocities alike. Body: ours is FLU (x forward,
y left, z up), PX4's is FRD. With the Z-Y-X Euler angles of both, R_ENU←FLU = T R_NED←FRD S (T the world swap,
S = diag(1, −1, −1)) gives φ_ENU = φ_NED, θ_ENU = −θ_NED, ψ_ENU = π/2 − ψ_NED (wrapped). The state's φ̇, θ̇, ψ̇ are
Euler-angle rates (the model (1) integrates them into φ, θ, ψ); PX4 reports body rates (FRD), which are converted
with the Z-Y-X kinematics (singular at θ = ±90°, clamped there).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plant.model import POS, VEL, Airframe, allocation_matrix

_COS_MIN = 1e-3  # clamp of cos θ in the Euler-rate kinematics (θ = ±90° is singular)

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
    """Our 12-state ξ (ENU, docs/method.md) from PX4's telemetry.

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


def climb_only(state: np.ndarray, accel_enu: np.ndarray, start_enu: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The vertical part of a plan's sample: its height, climb rate and vertical acceleration over the start's
    horizontal position, standing still there (ENU).

    A vehicle on the ground that is sent the plan's sideways motion tilts against a ground that holds it level,
    and PX4's attitude loop winds up until it lifts off (docs/px4.md): a pilot climbs first, then moves.
    """
    out = np.array(state, dtype=float)
    out[[POS[0], POS[1]]] = np.asarray(start_enu, dtype=float)[:2]
    out[[VEL[0], VEL[1]]] = 0.0
    acc = np.array(accel_enu, dtype=float)
    acc[:2] = 0.0
    return out, acc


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

