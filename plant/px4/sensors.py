"""What PX4's sensors read off the true state: the IMU, magnetometer, barometer and GPS, each a seeded noise model
(the ``hil`` plant serves these to PX4 as ``HIL_SENSOR`` and ``HIL_GPS``).

The models (one seeded stream per vehicle, so a run is repeatable):
- IMU: specific force f = R_ENU←FLU^T (a + g ẑ) and body rates ω, both turned to PX4's FRD body, plus white noise
  of σ = noise density × √rate per sample and a bias that walks (σ_b = bias walk × √Δt per sample);
- magnetometer: the earth field of :class:`MagneticField` (NED, gauss) in the FRD body, plus white noise;
- barometer: the ISA pressure of the altitude above mean sea level, plus white noise in metres;
- GPS: position with a first-order Gauss–Markov error (σ, correlation time τ: PX4's own Gazebo GPS model is one),
  velocity with white noise; it reports ``eph``/``epv`` as the accuracies of the preset, which EKF2 weights it by.

Presets live in ``plant/px4/sensors.toml`` (``perfect``, ``typical``); a scenario picks one with
``px4.sensors.preset`` and may override any field.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from common.config import check
from plant.model import Airframe, dynamics
from plant.px4.frames import euler_to_body_rates, rotation_zyx

PRESETS_FILE = Path(__file__).with_name("sensors.toml")
EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH, so the two projections agree
_FLU_TO_FRD = np.array([1.0, -1.0, -1.0])


@functools.cache
def _presets() -> dict[str, dict[str, Any]]:
    return tomllib.loads(PRESETS_FILE.read_text())


@dataclass(frozen=True)
class MagneticField:
    """The earth's field at the home position (World Magnetic Model values; EKF2 is given the same declination).

    Attributes:
        strength_gauss: total intensity (gauss).
        inclination_deg: dip below the horizontal (deg, positive down).
        declination_deg: east of true north (deg).
    """

    strength_gauss: float = 0.48
    inclination_deg: float = 63.0
    declination_deg: float = 3.0

    def ned(self) -> np.ndarray:
        """The field in NED (gauss)."""
        inc, dec = math.radians(self.inclination_deg), math.radians(self.declination_deg)
        h = self.strength_gauss * math.cos(inc)
        return np.array([h * math.cos(dec), h * math.sin(dec), self.strength_gauss * math.sin(inc)])


@dataclass(frozen=True)
class SensorConfig:
    """The sensors of every vehicle of the ``hil`` plant (a preset of ``plant/px4/sensors.toml``, then overrides).

    Attributes:
        preset: the preset the other fields start from (``perfect``, ``typical``).
        imu_rate_hz: IMU samples a second; each one is a lockstep tick of PX4's clock (Δt must be a whole number
            of them).
        accel_noise_density: accelerometer white noise (m/s²/√Hz).
        accel_bias_walk: accelerometer bias random walk (m/s³/√Hz).
        gyro_noise_density: gyroscope white noise (rad/s/√Hz).
        gyro_bias_walk: gyroscope bias random walk (rad/s²/√Hz).
        mag_rate_hz: magnetometer samples a second.
        mag_noise_gauss: magnetometer white noise per sample (gauss).
        baro_rate_hz: barometer samples a second.
        baro_noise_m: barometer white noise per sample, as altitude (m).
        gps_rate_hz: GPS fixes a second.
        gps_sigma_h_m: horizontal Gauss–Markov position error, standard deviation (m).
        gps_sigma_v_m: vertical Gauss–Markov position error, standard deviation (m).
        gps_tau_s: its correlation time (s).
        gps_vel_noise_mps: velocity white noise per fix (m/s).
        gps_eph_m: horizontal accuracy the receiver reports (m).
        gps_epv_m: vertical accuracy the receiver reports (m).
        home_lat_deg: latitude of the world origin (deg).
        home_lon_deg: longitude of the world origin (deg).
        home_alt_m: altitude of the world origin above mean sea level (m).
        magnetic_field: the earth's field there.
    """

    preset: str = "typical"
    imu_rate_hz: float = 250.0
    accel_noise_density: float | None = None
    accel_bias_walk: float | None = None
    gyro_noise_density: float | None = None
    gyro_bias_walk: float | None = None
    mag_rate_hz: float = 50.0
    mag_noise_gauss: float | None = None
    baro_rate_hz: float = 50.0
    baro_noise_m: float | None = None
    gps_rate_hz: float = 10.0
    gps_sigma_h_m: float | None = None
    gps_sigma_v_m: float | None = None
    gps_tau_s: float | None = None
    gps_vel_noise_mps: float | None = None
    gps_eph_m: float | None = None
    gps_epv_m: float | None = None
    home_lat_deg: float = 47.397742  # PX4's default SITL home
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    magnetic_field: MagneticField = MagneticField()

    def __post_init__(self) -> None:
        presets = _presets()
        check(self.preset in presets, "preset", f"{self.preset!r} is not a sensor preset ({', '.join(presets)})")
        preset = presets[self.preset]
        for f in fields(self):  # a field left out takes the preset's value (every preset names them all)
            if getattr(self, f.name) is None:
                check(f.name in preset, f.name, f"missing (the preset {self.preset!r} has no value for it)")
                value = preset[f.name]
                object.__setattr__(self, f.name, float(value))
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not f.name.startswith("home_"):
                check(math.isfinite(value) and value >= 0, f.name, f"must be a finite number >= 0, got {value}")
        for name in ("imu_rate_hz", "mag_rate_hz", "baro_rate_hz", "gps_rate_hz", "gps_tau_s",
                     "gps_eph_m", "gps_epv_m"):
            check(getattr(self, name) > 0, name, f"must be positive, got {getattr(self, name)}")


# EKF2's noise is never told below these: what the HIL messages themselves carry (GPS velocity in cm/s, position in
# 1e-7 deg, 1.1 cm; float32 fields) and what keeps EKF2 robust. The IMU's floors are PX4's own defaults: told the
# ADIS16448's 0.032 m/s^2 and 0.0054 rad/s, EKF2 rejected one vehicle's GNSS fixes after take-off in 3 of 10 runs
# (its accelerometer-bias states jumped from -0.017 to -0.09 m/s^2 in 0.5 s, ULog estimator_states) and its estimate
# drifted 2.6-3.5 m from the truth; with these, at most 0.13 m. What makes the IMU and the fixes disagree at take-off
# was not found. Told the perfect preset's near-zero noise, EKF2 diverged (2.9 m).
EKF2_NOISE_FLOOR = {"EKF2_ACC_NOISE": 0.35, "EKF2_GYR_NOISE": 0.015, "EKF2_ACC_B_NOISE": 0.003,
                    "EKF2_GYR_B_NOISE": 0.001, "EKF2_BARO_NOISE": 0.05, "EKF2_MAG_NOISE": 0.001,
                    "EKF2_GPS_P_NOISE": 0.02, "EKF2_GPS_V_NOISE": 0.05}


def ekf2_parameters(s: SensorConfig) -> dict[str, int | float]:
    """EKF2 told the noise the sensors have, each at least :data:`EKF2_NOISE_FLOOR` (the IMU's: PX4's defaults)."""
    f = EKF2_NOISE_FLOOR
    imu_sigma_a = s.accel_noise_density * math.sqrt(s.imu_rate_hz)
    imu_sigma_g = s.gyro_noise_density * math.sqrt(s.imu_rate_hz)
    out: dict[str, int | float] = {
        "EKF2_ACC_NOISE": max(imu_sigma_a, f["EKF2_ACC_NOISE"]),
        "EKF2_GYR_NOISE": max(imu_sigma_g, f["EKF2_GYR_NOISE"]),
        "EKF2_ACC_B_NOISE": max(s.accel_bias_walk, f["EKF2_ACC_B_NOISE"]),
        "EKF2_GYR_B_NOISE": max(s.gyro_bias_walk, f["EKF2_GYR_B_NOISE"]),
        "EKF2_BARO_NOISE": max(s.baro_noise_m, f["EKF2_BARO_NOISE"]),
        "EKF2_MAG_NOISE": max(s.mag_noise_gauss, f["EKF2_MAG_NOISE"]),
        # the declination of our field, not PX4's world-magnetic-model lookup (so heading is exact)
        "EKF2_DECL_TYPE": 0,
        "EKF2_MAG_DECL": s.magnetic_field.declination_deg,
    }
    out["EKF2_GPS_P_NOISE"] = max(s.gps_sigma_h_m, f["EKF2_GPS_P_NOISE"])
    out["EKF2_GPS_V_NOISE"] = max(s.gps_vel_noise_mps, f["EKF2_GPS_V_NOISE"])
    out.update({"EKF2_GPS_CTRL": 7, "EKF2_HGT_REF": 1})  # GNSS position, altitude and velocity; height from GNSS
    return out


@dataclass(frozen=True)
class ImuSample:
    """One ``HIL_SENSOR`` (FRD body; gauss; hPa; °C). ``mag``/``baro`` are None on samples that carry none."""

    accel: np.ndarray
    gyro: np.ndarray
    mag: np.ndarray | None
    pressure_hpa: float | None
    pressure_alt_m: float | None
    temperature_c: float


@dataclass(frozen=True)
class GpsFix:
    """One ``HIL_GPS``: position (deg, deg, m above mean sea level), velocity NED (m/s), reported accuracies (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned: np.ndarray
    eph_m: float
    epv_m: float


def isa_pressure_hpa(alt_msl_m: float) -> float:
    """The International Standard Atmosphere's pressure at this altitude (hPa)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_msl_m) ** 5.25588


def enu_to_geodetic(pos_enu: np.ndarray, s: SensorConfig) -> tuple[float, float, float]:
    """Latitude, longitude (deg) and altitude (m MSL) of a world position, by the equirectangular projection about
    the home position (at formation scale it matches PX4's azimuthal projection to well under a millimetre)."""
    lat0 = math.radians(s.home_lat_deg)
    lat = s.home_lat_deg + math.degrees(pos_enu[1] / EARTH_RADIUS_M)
    lon = s.home_lon_deg + math.degrees(pos_enu[0] / (EARTH_RADIUS_M * math.cos(lat0)))
    return lat, lon, s.home_alt_m + float(pos_enu[2])


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float, s: SensorConfig) -> np.ndarray:
    """The inverse of :func:`enu_to_geodetic` (m, ENU)."""
    lat0 = math.radians(s.home_lat_deg)
    return np.array([math.radians(lon_deg - s.home_lon_deg) * EARTH_RADIUS_M * math.cos(lat0),
                     math.radians(lat_deg - s.home_lat_deg) * EARTH_RADIUS_M, alt_m - s.home_alt_m])


class SensorModel:
    """The sensors of one vehicle: a seeded stream of noise over the true state (see the module docstring)."""

    def __init__(self, cfg: SensorConfig, af: Airframe, seed: int, vehicle: int) -> None:
        self.cfg = cfg
        self.af = af
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 11, vehicle]))
        self._accel_bias = np.zeros(3)
        self._gyro_bias = np.zeros(3)
        self._mag_ned = cfg.magnetic_field.ned()
        h = 1.0 / cfg.imu_rate_hz
        self._sigma_a = cfg.accel_noise_density * math.sqrt(cfg.imu_rate_hz)
        self._sigma_g = cfg.gyro_noise_density * math.sqrt(cfg.imu_rate_hz)
        self._walk_a = cfg.accel_bias_walk * math.sqrt(h)
        self._walk_g = cfg.gyro_bias_walk * math.sqrt(h)
        g_dt = 1.0 / cfg.gps_rate_hz
        self._gm_a = math.exp(-g_dt / cfg.gps_tau_s)
        self._gm_sigma = np.array([cfg.gps_sigma_h_m, cfg.gps_sigma_h_m, cfg.gps_sigma_v_m])
        self._gps_error = self._gm_sigma * self._rng.standard_normal(3)  # a stationary start

    def _noise(self, sigma: float | np.ndarray, n: int = 3) -> np.ndarray:
        return sigma * self._rng.standard_normal(n) if np.any(np.asarray(sigma) > 0) else np.zeros(n)

    def imu(self, xi: np.ndarray, xi_dot: np.ndarray, with_mag: bool, with_baro: bool) -> ImuSample:
        """The IMU sample of true state ξ moving as ξ̇ (the disturbance included: it moves the vehicle, so the
        sensors feel it; on the ground, ξ̇ = 0)."""
        r = rotation_zyx(xi[6], xi[8], xi[10])  # body FLU -> world ENU
        specific = r.T @ (xi_dot[[1, 3, 5]] + np.array([0.0, 0.0, self.af.gravity_mps2]))
        # the angles' actual rates, not the rate states: the paper's ω acts on the angles too (docs/method.md)
        rates = euler_to_body_rates(xi[6], xi[8], xi_dot[[6, 8, 10]])
        self._accel_bias += self._noise(self._walk_a)
        self._gyro_bias += self._noise(self._walk_g)
        accel = _FLU_TO_FRD * specific + self._accel_bias + self._noise(self._sigma_a)
        gyro = _FLU_TO_FRD * rates + self._gyro_bias + self._noise(self._sigma_g)
        mag = None
        if with_mag:
            ned = self._mag_ned
            field_enu = np.array([ned[1], ned[0], -ned[2]])
            mag = _FLU_TO_FRD * (r.T @ field_enu) + self._noise(self.cfg.mag_noise_gauss)
        alt = self.cfg.home_alt_m + float(xi[4])
        pressure = pressure_alt = None
        if with_baro:
            pressure_alt = alt + float(self._noise(self.cfg.baro_noise_m, 1)[0])
            pressure = isa_pressure_hpa(pressure_alt)
        return ImuSample(accel, gyro, mag, pressure, pressure_alt, 15.0 - 0.0065 * alt)

    def gps(self, xi: np.ndarray, xi_dot: np.ndarray) -> GpsFix:
        """A GPS fix of true state ξ moving as ξ̇ (the Gauss–Markov error advances by one fix period)."""
        c = self.cfg
        self._gps_error = self._gm_a * self._gps_error + self._gm_sigma * math.sqrt(1 - self._gm_a ** 2) \
            * self._rng.standard_normal(3)
        pos = xi[[0, 2, 4]] + self._gps_error
        lat, lon, alt = enu_to_geodetic(pos, c)
        v = xi_dot[[0, 2, 4]] + self._noise(c.gps_vel_noise_mps)  # the position's actual rate
        return GpsFix(lat, lon, alt, np.array([v[1], v[0], -v[2]]), c.gps_eph_m, c.gps_epv_m)


def state_derivative(x: np.ndarray, thrust: np.ndarray, af: Airframe, disturbance: np.ndarray | None) -> np.ndarray:
    """ξ̇ of states ``x`` (12, n) under thrusts (4, n) and the additive disturbance ω (12, n) of (4)."""
    xd = np.asarray(dynamics(x, thrust, af))
    return xd if disturbance is None else xd + disturbance
