"""The one quadrotor dynamics definition: (1)-(2) of the paper in the ENU reading of docs/method.md.

The same function body yields a CasADi expression (for the agents' OCP) and a numeric NumPy step (for the sim
plant): :func:`dynamics` is written against a tiny math backend, so the two cannot drift apart
(``tests/test_model.py`` asserts they agree).

State ξ = [x ẋ y ẏ z ż φ φ̇ θ θ̇ ψ ψ̇] (m, m/s, rad, rad/s), world frame ENU (z up).
Input: the four motor thrusts F1..F4 (N), mapped to U = [U1 U2 U3 U4] by the allocation (2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from common.config import ConfigError, build, check, parse_toml
from common.state import ANG, NX, POS, RATES, VEL  # noqa: F401  (the state layout, re-exported for the physics' users)

NU = 4


@dataclass(frozen=True)
class Airframe:
    """Physical parameters of one quadrotor (Table 1).

    Attributes:
        name: airframe name (the TOML file's stem).
        mass_kg: mass m (kg).
        gravity_mps2: gravitational acceleration g (m/s²).
        ixx_kgm2: moment of inertia about body x (kg·m²).
        iyy_kgm2: moment of inertia about body y (kg·m²).
        izz_kgm2: moment of inertia about body z (kg·m²).
        arm_m: arm length d (m).
        yaw_moment_ratio_m: κ = c_r / c_t, yaw torque per newton of thrust (m).
        thrust_min_n: lower motor thrust bound (N).
        thrust_max_n: upper motor thrust bound (N).
    """

    name: str
    mass_kg: float
    gravity_mps2: float
    ixx_kgm2: float
    iyy_kgm2: float
    izz_kgm2: float
    arm_m: float
    yaw_moment_ratio_m: float
    thrust_min_n: float
    thrust_max_n: float

    def __post_init__(self) -> None:
        for name in ("mass_kg", "gravity_mps2", "ixx_kgm2", "iyy_kgm2", "izz_kgm2", "arm_m", "yaw_moment_ratio_m"):
            check(getattr(self, name) > 0, name, f"must be positive, got {getattr(self, name)}")
        check(self.thrust_min_n >= 0, "thrust_min_n", f"must be >= 0, got {self.thrust_min_n}")
        check(
            self.thrust_max_n > self.hover_thrust_n,
            "thrust_max_n",
            f"must exceed the hover thrust m g / 4 = {self.hover_thrust_n:.3f} N, got {self.thrust_max_n}",
        )

    @property
    def hover_thrust_n(self) -> float:
        """Per-motor thrust that balances gravity, m g / 4 (N)."""
        return self.mass_kg * self.gravity_mps2 / 4.0


def load_airframe(name_or_path: str) -> Airframe:
    """Load an airframe by name (``plant/airframes/NAME.toml``) or from a TOML file path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        text = path.read_text()
    else:
        res = resources.files("plant") / "airframes" / f"{name_or_path}.toml"
        if not res.is_file():
            raise ConfigError("airframe", f"no airframe {name_or_path!r} (no file plant/airframes/{name_or_path}.toml)")
        text = res.read_text()
    return build(Airframe, parse_toml(text, "airframe", name_or_path), "airframe")


def allocation_matrix(af: Airframe) -> np.ndarray:
    """The 4x4 map F -> U of (2), with the yaw row corrected to κ(−F1 + F2 − F3 + F4) (docs/method.md).

    As printed, (2) gives the yaw row the roll row's sign pattern, which makes the matrix singular.
    """
    d, k = af.arm_m, af.yaw_moment_ratio_m
    return np.array(
        [
            [-d, d, d, -d],  # U1, roll torque
            [-d, -d, d, d],  # U2, pitch torque
            [-k, k, -k, k],  # U3, yaw torque
            [1.0, 1.0, 1.0, 1.0],  # U4, collective thrust
        ]
    )


class _NumpyMath:
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)

    @staticmethod
    def stack(items: list[Any]) -> np.ndarray:
        return np.array(items, dtype=float)

    @staticmethod
    def matvec(m: np.ndarray, v: Any) -> Any:
        return m @ v


class _CasadiMath:
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)

    @staticmethod
    def stack(items: list[Any]) -> ca.MX | ca.SX:
        return ca.vertcat(*items)

    @staticmethod
    def matvec(m: np.ndarray, v: Any) -> Any:
        return ca.mtimes(ca.DM(m), v)


def dynamics(xi: Any, thrust: Any, af: Airframe, mathlib: Any = _NumpyMath) -> Any:
    """ξ̇ = f(ξ, F) of (1) in ENU: the one definition used by the plant and by the OCP.

    Args:
        xi: state ξ (12), or numbers only, a batch of states as the columns of a (12, n) array.
        thrust: motor thrusts F1..F4 (N), (4) or (4, n) with ``xi``.
        af: airframe parameters.
        mathlib: math backend (``_NumpyMath`` for numbers, ``_CasadiMath`` for symbols).
    """
    u = mathlib.matvec(allocation_matrix(af), thrust)
    u1, u2, u3, u4 = u[0], u[1], u[2], u[3]
    xd, yd, zd = xi[1], xi[3], xi[5]
    phi, p, theta, q, psi, r = xi[6], xi[7], xi[8], xi[9], xi[10], xi[11]
    s, c = mathlib.sin, mathlib.cos
    a = u4 / af.mass_kg
    return mathlib.stack(
        [
            xd,
            a * (c(psi) * s(theta) * c(phi) + s(psi) * s(phi)),
            yd,
            a * (s(psi) * s(theta) * c(phi) - c(psi) * s(phi)),
            zd,
            a * c(phi) * c(theta) - af.gravity_mps2,
            p,
            (u1 + q * r * (af.iyy_kgm2 - af.izz_kgm2)) / af.ixx_kgm2,
            q,
            (u2 + p * r * (af.izz_kgm2 - af.ixx_kgm2)) / af.iyy_kgm2,
            r,
            (u3 + p * q * (af.ixx_kgm2 - af.iyy_kgm2)) / af.izz_kgm2,
        ]
    )


def failsafe_thrust(xi: np.ndarray, af: Airframe) -> np.ndarray:
    """Motor thrusts that level the vehicle and stop its climb or sink, as a flight controller does when its
    commands stop (the plant's failsafe, docs/faults.md): attitude to level and rates damped (ω_n = 4 rad/s, ζ = 1 on
    roll and pitch, yaw rate damped), vertical speed to zero with the collective tilted up by 1/(cos φ cos θ).
    Horizontal drift is not stopped: that needs a position, which a failsafe does not have."""
    phi, p, theta, q, r, zd = xi[6], xi[7], xi[8], xi[9], xi[11], xi[5]
    kp, kd, kz = 16.0, 8.0, 1.0
    tilt = max(math.cos(phi) * math.cos(theta), 0.5)  # past 60° of tilt, do not ask for more than twice m g
    u = np.array([af.ixx_kgm2 * (-kp * phi - kd * p), af.iyy_kgm2 * (-kp * theta - kd * q), af.izz_kgm2 * (-kd * r),
                  af.mass_kg * (af.gravity_mps2 - kz * zd) / tilt])
    return np.clip(np.linalg.solve(allocation_matrix(af), u), af.thrust_min_n, af.thrust_max_n)


def attitude_quaternion(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the body-to-world rotation Rz(ψ) Ry(θ) Rx(φ) that :func:`dynamics` thrusts along."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def rk4_step(xi: Any, thrust: Any, af: Airframe, dt_s: float, substeps: int, mathlib: Any = _NumpyMath,
             disturbance: Any = None) -> Any:
    """Integrate (4) over one sampling period with zero-order-hold thrust (and disturbance), RK4 with sub-steps."""
    h = dt_s / substeps
    x = xi
    for _ in range(substeps):
        def f(z: Any) -> Any:
            dz = dynamics(z, thrust, af, mathlib)
            return dz if disturbance is None else dz + disturbance

        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def casadi_step(af: Airframe, dt_s: float, substeps: int) -> ca.Function:
    """The nominal discrete model ξ(k+1) = F(ξ(k), F(k)) as a CasADi function (for the OCP)."""
    x = ca.SX.sym("xi", NX)
    u = ca.SX.sym("F", NU)
    return ca.Function("step", [x, u], [rk4_step(x, u, af, dt_s, substeps, _CasadiMath)], ["xi", "F"], ["xi_next"])


def casadi_dynamics(af: Airframe) -> ca.Function:
    """ξ̇ = f(ξ, F) as a CasADi function."""
    x = ca.SX.sym("xi", NX)
    u = ca.SX.sym("F", NU)
    return ca.Function("f", [x, u], [dynamics(x, u, af, _CasadiMath)], ["xi", "F"], ["xi_dot"])


def hover_linearisation(af: Airframe, dt_s: float, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the discrete model linearised at hover (level, at rest, F = m g / 4)."""
    x = ca.SX.sym("xi", NX)
    u = ca.SX.sym("F", NU)
    nxt = rk4_step(x, u, af, dt_s, substeps, _CasadiMath)
    jac = ca.Function("hover_jacobians", [x, u], [ca.jacobian(nxt, x), ca.jacobian(nxt, u)])
    a, b = jac(np.zeros(NX), np.full(NU, af.hover_thrust_n))
    return np.array(a), np.array(b)
