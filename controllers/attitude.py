"""A hierarchical PD attitude/thrust controller: desired acceleration in, motor thrusts out.

The outer law asks for a world acceleration a_d; the thrust vector m (a_d + g ẑ) gives the collective along the
body's current z axis and the attitude that points that axis along it (the model's Rz(ψ) Ry(θ) Rx(φ), ψ_d
given); a PD on roll, pitch and yaw gives the torques; the allocation (2) gives F1..F4, clipped to the
airframe's bounds. The structure of gym-pybullet-drones' DSLPIDControl, run here at the controller's own rate:
the thrusts are held over Δt (0.2 s in the paper's scenarios), so the attitude loop's bandwidth stays well
below 1/Δt (ω_n = 4 rad/s, ζ = 1 by default, the plant's failsafe's: ω_n Δt = 0.8 at Δt = 0.2 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import check
from plant.model import Airframe, allocation_matrix


@dataclass(frozen=True)
class AttitudeGains:
    """Gains of the attitude loop (torque = inertia × (kp error − kd rate)).

    Attributes:
        kp_rp: roll/pitch angle gain (1/s²).
        kd_rp: roll/pitch rate gain (1/s).
        kp_yaw: yaw angle gain (1/s²).
        kd_yaw: yaw rate gain (1/s).
        max_tilt_rad: the largest roll or pitch asked for (rad).
    """

    kp_rp: float = 16.0
    kd_rp: float = 8.0
    kp_yaw: float = 4.0
    kd_yaw: float = 4.0
    max_tilt_rad: float = 0.5

    def __post_init__(self) -> None:
        for name in ("kp_rp", "kd_rp", "kp_yaw", "kd_yaw"):
            check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")
        check(0 < self.max_tilt_rad < math.pi / 2, "max_tilt_rad", f"must lie in (0, pi/2), got {self.max_tilt_rad}")


def thrusts_for_acceleration(state: np.ndarray, accel_mps2: np.ndarray, airframe: Airframe,
                             gains: AttitudeGains | None = None, yaw_rad: float = 0.0) -> np.ndarray:
    """Motor thrusts F1..F4 (N) that steer the vehicle in ``state`` towards the world acceleration ``accel_mps2``.

    Args:
        state: ξ (12).
        accel_mps2: desired acceleration (3), ENU (m/s²).
        airframe: the vehicle.
        gains: the attitude loop's gains (default :class:`AttitudeGains`).
        yaw_rad: desired heading ψ_d (rad).
    """
    g = gains or AttitudeGains()
    phi, p, theta, q, psi, r = state[6], state[7], state[8], state[9], state[10], state[11]
    f = airframe.mass_kg * (np.asarray(accel_mps2, dtype=float) + np.array([0.0, 0.0, airframe.gravity_mps2]))
    f[2] = max(f[2], 0.1 * airframe.mass_kg * airframe.gravity_mps2)  # never ask to push downwards
    horizontal = math.hypot(f[0], f[1])
    limit = f[2] * math.tan(g.max_tilt_rad)
    if horizontal > limit:  # keep the tilt within max_tilt_rad, altitude first
        f[:2] *= limit / horizontal
    c, s = math.cos(psi), math.sin(psi)
    n = np.array([c * f[0] + s * f[1], -s * f[0] + c * f[1], f[2]]) / np.linalg.norm(f)  # Rz(−ψ) f / |f|
    phi_d = -math.asin(max(-1.0, min(1.0, n[1])))
    theta_d = math.atan2(n[0], n[2])
    b3 = np.array([c * math.sin(theta) * math.cos(phi) + s * math.sin(phi),
                   s * math.sin(theta) * math.cos(phi) - c * math.sin(phi), math.cos(phi) * math.cos(theta)])
    yaw_err = (yaw_rad - psi + math.pi) % (2 * math.pi) - math.pi
    u = np.array([airframe.ixx_kgm2 * (g.kp_rp * (phi_d - phi) - g.kd_rp * p),
                  airframe.iyy_kgm2 * (g.kp_rp * (theta_d - theta) - g.kd_rp * q),
                  airframe.izz_kgm2 * (g.kp_yaw * yaw_err - g.kd_yaw * r),
                  max(float(f @ b3), 0.0)])
    return np.clip(np.linalg.solve(allocation_matrix(airframe), u), airframe.thrust_min_n, airframe.thrust_max_n)
