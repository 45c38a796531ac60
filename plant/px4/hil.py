"""The ``hil`` PX4 plant: the testbed is PX4's simulator, and PX4's clock is the testbed's (lockstep).

Every PX4 SITL instance (airframe ``none_iris``, no physics of its own) connects to its :class:`SimulatorServer`
port. The plant integrates the vehicles with :mod:`plant.model` (the dynamics the MPC plans with, Table 1's
airframe, the scenario's disturbance and gusts) one IMU period h at a time, serves every PX4 its sensors of that
instant (:mod:`plant.px4.sensors`), and waits for its motor commands before it integrates the next h. PX4's time
advances only with the sensor stamps, so a testbed step k is exactly Δt / h sensor periods of every autopilot,
taken once every control of step k is in: nobody misses a deadline, however slow the machine.

Per step, in simulated time:
1. the MPC's plan (the control message's prediction) is sampled every ``px4.setpoint_rate_hz`` and sent as an
   offboard setpoint through MAVSDK, one sensor period ahead of PX4's clock, as an onboard computer streams it;
2. the vehicles fly Δt under PX4's motor commands (F = u F_max, PX4's rotor n is our motor n + 1);
3. the state published for step k + 1 is the truth the plant integrated (scored by the metrics) and PX4's own
   estimate (its EKF's ``ODOMETRY``, stamped with PX4's simulated time: the sample of the last odometry period
   before t_{k+1}), which the agents measure.

Start-up, all in simulated time: PX4 boots on the ground at the scenario's ξ(0), becomes healthy (armable, a
valid local position), is given the testbed's parameters, armed and switched to offboard with a setpoint below where
it stands (so its take-off waits for the first plan); step 0 then starts from the ground, as the sim plant's does.
Until a vehicle is ``px4.liftoff_height_m`` up, it is sent only its plan's climb (climb first, then move). Every
wait is bounded in wall time (``px4.connect_timeout_s``); a PX4 that never connects or never becomes healthy is
named in a :class:`Px4Error`. A PX4 that closes its link or does not answer its sensors within
``px4.autopilot_timeout_s`` is named too, so lockstep never hangs. At the end every vehicle lands in simulated
time; one whose agent went silent gets no setpoints any more (its MAVSDK link is cut), so PX4's offboard-loss
failsafe lands it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant.config import PlantConfig
from plant.model import NX, POS, rk4_step
from plant.px4.frames import climb_only, ned_to_enu_state, position_setpoint, sample_prediction, unwrap_angle
from plant.px4.link import Px4Error, describe_health, route_mavsdk_log, unroute_mavsdk_log
from plant.px4.params import autopilot_parameters, instance_of, validate
from plant.px4.sensors import SensorModel, geodetic_to_enu, state_derivative
from plant.px4.simulator import SIMULATOR_PORT_0, AutopilotLost, SimulatorServer
from plant.sim import Disturbance, gust_acceleration

log = logging.getLogger(__name__)

ODOMETRY_RATE_HZ = 100.0  # PX4's estimate is streamed every 10 ms of simulated time; step k takes the newest one
# PX4 sends a stream when its interval has passed on its own loop, so stamps come 10-12 ms apart, and the sample of
# the last period before t_k may leave only after PX4's next sensor: step k takes the newest sample that is at most
# ESTIMATE_WINDOWS periods old, waiting ESTIMATE_SETTLE_S of wall time for a sample of the last period
ESTIMATE_WINDOWS = 3
ESTIMATE_SETTLE_S = 0.002
# Before step 0 PX4 is sent a setpoint this far below the ground (m, NED down), so that its take-off waits for the
# first plan in every vehicle alike. At the ground itself, PX4 began its take-off once its estimate, drifting, sank
# below the setpoint: 3 of 5 vehicles before step 0 in every flight of seed 0 (2026-12-24), which then left the
# ground 1.6 s before the other two, whose plans their followers' references are made of (docs/px4.md).
PRE_START_DEPTH_M = 1.0
START_AT_S = 15.0  # step 0 starts at this simulated time of every PX4 (s; the start-up takes 5-8 s)
START_STEP_S = 5.0  # ... or at a later whole multiple of this, if the start-up took longer
PROGRESS_EVERY_S = 10.0  # the plant logs its simulated and wall time this often (simulated s)
_SETUP_POLL_TICKS = 5  # start-up: sensor periods between two looks at a condition


@dataclass
class _Vehicle:
    """One PX4 instance and what the plant knows of it (telemetry is written on MAVSDK's threads)."""

    id: int
    index: int
    address: str
    mavsdk: Any = None
    system: Any = None
    telemetry: Any = None
    action: Any = None
    offboard: Any = None
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    health: Any = None
    odometry: Any = None
    odometry_window: Any = None  # the newest odometry sample of the current window, for the step's estimate
    flight_mode: str = ""
    armed: bool = False
    link_cut: bool = False
    command_k: int = -1
    prediction: np.ndarray = field(default_factory=lambda: np.zeros((0, NX)))
    setpoints_sent: int = 0
    setpoint_errors: int = 0
    climb_only_setpoints: int = 0  # sent before lift-off: the plan's climb only (px4.liftoff_height_m)
    lifted: bool = False  # PX4's estimate has been px4.liftoff_height_m above the start: the whole plan from now


def ground_contact(x: np.ndarray) -> np.ndarray:
    """States (12, n) with the ground at z = 0: a vehicle at or below it rests there, level and still (the model
    has no ground; PX4 boots, arms and takes off from it)."""
    below = x[4] <= 0.0
    if np.any(below):
        x = x.copy()
        x[4, below] = 0.0
        x[np.ix_([1, 3, 5, 6, 7, 8, 9, 11], np.flatnonzero(below))] = 0.0
    return x


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Z-Y-X Euler angles (rad) of the rotation of this unit quaternion (PX4's FRD body in NED)."""
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def odometry_state(odo: Any, origin_enu: np.ndarray) -> np.ndarray:
    """ξ (ENU, our world) of a MAVSDK ``Odometry``: position NED about the EKF origin, attitude quaternion of the
    FRD body, velocity in NED (this PX4 sends ODOMETRY's velocity in the local frame: measured against the truth),
    body rates in FRD."""
    q = odo.q
    roll, pitch, yaw = quaternion_to_euler(q.w, q.x, q.y, q.z)
    p, v, w = odo.position_body, odo.velocity_body, odo.angular_velocity_body
    return ned_to_enu_state((p.x_m, p.y_m, p.z_m), (v.x_m_s, v.y_m_s, v.z_m_s),
                            (math.degrees(roll), math.degrees(pitch), math.degrees(yaw)),
                            (w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s), origin_enu)


class HilPlant:
    """The plant backend that is PX4's simulator (see the module docstring).

    Raises:
        ConfigError: the configuration does not fit the PX4 plant.
        Px4Error: an autopilot did not connect, become healthy, arm or reach offboard within the bounds.
    """

    def __init__(self, cfg: PlantConfig) -> None:
        addresses = validate(cfg)
        from mavsdk import ComponentType, Configuration, Mavsdk  # only when PX4 is used

        self.cfg = cfg
        px4 = cfg.px4
        self.sensors = px4.sensors
        self.h = 1.0 / self.sensors.imu_rate_hz
        self.ticks_per_step = int(round(cfg.dt_s / self.h))
        self._setpoint_every = max(1, int(round(self.sensors.imu_rate_hz / px4.setpoint_rate_hz)))
        self._every = {name: max(1, int(round(self.sensors.imu_rate_hz / rate))) for name, rate in (
            ("mag", self.sensors.mag_rate_hz), ("baro", self.sensors.baro_rate_hz),
            ("gps", self.sensors.gps_rate_hz))}
        self.parameters = autopilot_parameters(cfg)
        self.ids = [v.id for v in cfg.vehicles]
        self._vehicles = {v.id: _Vehicle(v.id, n, a) for n, (v, a) in enumerate(zip(cfg.vehicles, addresses,
                                                                                      strict=True))}
        for v in self._vehicles.values():  # only a vehicle that starts on the ground climbs first
            v.lifted = px4.liftoff_height_m == 0 or cfg.vehicles[v.index].initial_state[POS[2]] > 0
        self._x = ground_contact(np.array([v.initial_state for v in cfg.vehicles], dtype=float).T)
        self._thrust = np.zeros((4, len(self.ids)))
        self._models = [SensorModel(self.sensors, cfg.airframe, cfg.seed, i) for i in self.ids]
        self._dist = [Disturbance(cfg.disturbance.bound, cfg.seed, i) for i in self.ids]
        self._w = np.zeros((NX, len(self.ids)))
        self._tick = 0
        self._k = 0  # the step the next apply() flies
        self._t0_tick = 0  # the tick of step 0
        self._lock = threading.Lock()
        self._estimates: dict[int, np.ndarray] = {}
        self.motors_armed: dict[int, bool] = {i: False for i in self.ids}
        self._yaw: dict[int, float] = {}
        self.estimate_age_us: dict[int, int] = {}
        self._closed = False
        self._landed = False
        self._started_at = time.monotonic()
        route_mavsdk_log()
        ports = {v.id: SIMULATOR_PORT_0 + px4.simulator_port_offset + instance_of(v.address)
                 for v in self._vehicles.values()}
        self._server = SimulatorServer(ports, px4.simulator_host)
        try:
            for v in self._vehicles.values():
                v.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
                v.mavsdk.add_any_connection(v.address)
            self._start()
        except BaseException:
            self.close()
            raise

    # -- simulated time ----------------------------------------------------------------------------------

    @property
    def time_usec(self) -> int:
        """PX4's clock: the stamp of the current sensor period (µs; it starts at one period, never at 0)."""
        return (self._tick + 1) * int(round(self.h * 1e6))

    def _sense(self) -> None:
        """Serve every PX4 the sensors of the current instant and wait for its motor commands (bounded)."""
        t = self.time_usec
        xd = state_derivative(self._x, self._thrust, self.cfg.airframe, self._w)
        resting = (self._x[4] <= 0.0) & (xd[5] <= 0.0)
        xd[:, resting] = 0.0  # the ground carries it: it does not move
        mag, baro = self._tick % self._every["mag"] == 0, self._tick % self._every["baro"] == 0
        samples = {i: m.imu(self._x[:, n], xd[:, n], mag, baro) for n, (i, m) in enumerate(zip(self.ids, self._models,
                                                                                                  strict=True))}
        live = [i for i in self.ids if i in self._server.connected]
        self._server.send_sensors(t, {i: samples[i] for i in live})
        if self._tick % self._every["gps"] == 0:
            self._server.send_gps(t, {i: self._models[n].gps(self._x[:, n], xd[:, n])
                                      for i, n in ((i, self._vehicles[i].index) for i in live)})
        answers = self._server.actuators(self.cfg.px4.autopilot_timeout_s, live)
        fmax = self.cfg.airframe.thrust_max_n
        for i, a in answers.items():
            n = self._vehicles[i].index
            self._thrust[:, n] = np.clip(a.motors, 0.0, 1.0) * fmax if a is not None and a.armed else 0.0
            self.motors_armed[i] = a is not None and a.armed  # what PX4 says on its simulator link

    def _advance(self) -> None:
        """Integrate one sensor period under PX4's motor commands, then serve the sensors of the new instant."""
        x = rk4_step(self._x, self._thrust, self.cfg.airframe, self.h, 1, disturbance=self._w)
        self._x = ground_contact(x)
        self._tick += 1
        self._sense()

    def _run_until(self, done: Callable[[], list[str]], what: str) -> None:
        """Fly sensor periods until ``done()`` names nothing left (wall clock bounded by px4.connect_timeout_s).

        Raises:
            Px4Error: naming what is still missing.
        """
        timeout = self.cfg.px4.connect_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            missing = done()
            if not missing:
                return
            if time.monotonic() > deadline:
                raise Px4Error(f"{'; '.join(missing)}: {what} within {timeout:.1f} s (px4.connect_timeout_s, wall "
                               f"clock; {self._tick * self.h:.1f} s of simulated time flown)")
            for _ in range(_SETUP_POLL_TICKS):
                self._advance()

    def _in_background(self, calls: dict[int, Callable[[], Any]], what: str) -> None:
        """Run one blocking MAVSDK call per vehicle (each needs PX4's clock to move: an ack is sent on it) while
        the sensors go on; a call that raised is a Px4Error naming the vehicle."""
        errors: dict[int, BaseException] = {}

        def run(i: int, fn: Callable[[], Any]) -> None:
            try:
                fn()
            except BaseException as exc:  # reported below, on the plant's thread
                errors[i] = exc

        threads = {i: threading.Thread(target=run, args=(i, fn), daemon=True) for i, fn in calls.items()}
        for th in threads.values():
            th.start()
        self._run_until(lambda: [self._where(i) for i, th in threads.items() if th.is_alive()], what)
        if errors:
            raise Px4Error("; ".join(f"{self._where(i)}: {what}: {exc}" for i, exc in sorted(errors.items())))

    def _where(self, i: int) -> str:
        v = self._vehicles[i]
        return f"vehicle {i} ({v.address}, PX4 SITL instance {instance_of(v.address)})"

    # -- start-up -------------------------------------------------------------------------------------

    def _start(self) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard, PositionNedYaw
        from mavsdk.plugins.telemetry import Telemetry

        px4 = self.cfg.px4
        missing = self._server.accept(px4.connect_timeout_s)
        if missing:
            raise Px4Error(f"{', '.join(self._where(i) for i in sorted(missing))}: PX4 did not connect to its "
                           f"simulator port within {px4.connect_timeout_s:.1f} s (is the SITL instance running with "
                           f"PX4_SIM_MODEL=none_iris?)")
        self._sense()
        vs = self._vehicles.values()

        def undiscovered() -> list[str]:
            for v in vs:
                if v.system is None:
                    v.system = next((s for s in v.mavsdk.get_systems() if s.has_autopilot() and s.is_connected()),
                                    None)
            return [self._where(v.id) for v in vs if v.system is None]

        self._run_until(undiscovered, "no PX4 autopilot heard on MAVLink")
        for v in vs:
            v.telemetry, v.action, v.offboard = Telemetry(v.system), Action(v.system), Offboard(v.system)
            self._follow(v)
        def unhealthy() -> list[str]:
            return [f"{self._where(v.id)} ({describe_health(v.health)})" for v in vs
                    if not (v.health is not None and v.health.is_armable and v.health.is_local_position_ok)]

        self._run_until(unhealthy, "not armable with a valid local position")
        self._in_background({v.id: (lambda v=v: self._set_parameters(v)) for v in vs}, "parameters")
        self._in_background({v.id: (lambda v=v: v.telemetry.set_rate_odometry(ODOMETRY_RATE_HZ)) for v in vs},
                            "odometry rate")
        for v in vs:
            v.origin = self._ekf_origin(v)
        yaw = {v.id: math.degrees(math.pi / 2 - self.cfg.vehicles[v.index].initial_state[10]) for v in vs}
        for v in vs:  # below where it stands: offboard needs a setpoint before it starts (PRE_START_DEPTH_M)
            v.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, PRE_START_DEPTH_M, yaw[v.id]))
        self._in_background({v.id: v.action.arm for v in vs}, "arming")
        self._in_background({v.id: v.offboard.start for v in vs}, "offboard start")
        self._run_until(lambda: [f"{self._where(v.id)} (mode {v.flight_mode or 'unknown'})" for v in vs
                                 if v.flight_mode != "OFFBOARD" or not v.armed], "armed in offboard mode not reported")
        window = int(1e6 / ODOMETRY_RATE_HZ)

        def no_estimate() -> list[str]:
            with self._lock:
                return [self._where(v.id) for v in vs if v.odometry is None
                        or v.odometry.time_usec <= self.time_usec - ESTIMATE_WINDOWS * window]

        self._run_until(no_estimate, f"no estimate (ODOMETRY at {ODOMETRY_RATE_HZ:g} Hz)")
        self._settle()
        self._t0_tick = self._tick
        self._wait_estimates()
        self._started_at = time.monotonic()
        log.info("px4 hil: %d vehicles armed in offboard on the ground after %.1f s of simulated time; %d sensor "
                 "periods a step", len(self.ids), self._tick * self.h, self.ticks_per_step)

    def _settle(self) -> None:
        """Step 0 at a fixed simulated time, with the sensors' noise streams started afresh there.

        How long the start-up takes in simulated time depends on when MAVSDK's acknowledgements arrive in wall
        time (5.4 to 8.2 s of simulated time seen over eight runs), so without this two runs of one seed would
        start step 0 from different noise histories and times on the ground (their true positions differed by
        4e-8 m at step 0, which the fly-in amplified to 0.18 m by step 8). The vehicles wait on the ground until
        START_AT_S (or the next whole multiple of START_STEP_S if the start-up took longer), where the sensors'
        streams are seeded again.
        """
        t = self._tick * self.h
        start = START_AT_S if t <= START_AT_S else START_AT_S + START_STEP_S * math.ceil((t - START_AT_S)
                                                                                         / START_STEP_S)
        while self._tick * self.h < start - self.h / 2:
            self._advance()
        self._models = [SensorModel(self.sensors, self.cfg.airframe, self.cfg.seed, i) for i in self.ids]

    def _follow(self, v: _Vehicle) -> None:
        def on_health(h: Any, _: Any) -> None:
            v.health = h

        def on_odometry(o: Any, _: Any) -> None:
            with self._lock:
                v.odometry = o

        def on_mode(m: Any, _: Any) -> None:
            v.flight_mode = getattr(m, "name", str(m))

        def on_armed(a: Any, _: Any) -> None:
            v.armed = bool(a)

        v.telemetry.subscribe_health(on_health)
        v.telemetry.subscribe_odometry(on_odometry)
        v.telemetry.subscribe_flight_mode(on_mode)
        v.telemetry.subscribe_armed(on_armed)

    def _set_parameters(self, v: _Vehicle) -> None:
        from mavsdk.plugins.param import Param

        param = Param(v.system)
        for name, value in self.parameters.items():
            (param.set_param_int if isinstance(value, int) else param.set_param_float)(name, value)

    def _ekf_origin(self, v: _Vehicle) -> np.ndarray:
        """Where the vehicle's EKF origin is in our world: its GPS origin."""
        result: list[Any] = []
        self._in_background({v.id: lambda: result.append(v.telemetry.get_gps_global_origin())}, "EKF origin")
        o = result[0]
        return geodetic_to_enu(o.latitude_deg, o.longitude_deg, o.altitude_m, self.sensors)

    # -- the step --------------------------------------------------------------------------------------

    def _send_setpoints(self) -> None:
        """Each vehicle's plan sampled one sensor period ahead of PX4's clock (simulated time)."""
        from mavsdk.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

        px4 = self.cfg.px4
        steps = ((self._tick + 1 - self._t0_tick) * self.h) / self.cfg.dt_s
        for v in self._vehicles.values():
            if v.link_cut or len(v.prediction) == 0:
                continue
            state, accel = sample_prediction(v.prediction, steps - v.command_k, self.cfg.dt_s)
            if not v.lifted:  # climb first, then move (px4.liftoff_height_m)
                start = self.cfg.vehicles[v.index].initial_state
                state, accel = climb_only(state, accel, (start[POS[0]], start[POS[1]]))
                v.climb_only_setpoints += 1
            yaw = float(self.cfg.vehicles[v.index].initial_state[10]) if px4.yaw == "initial" else None
            p = position_setpoint(state, accel, v.origin, yaw)
            try:
                pos, vel = PositionNedYaw(*p.pos_ned, p.yaw_deg), VelocityNedYaw(*p.vel_ned, p.yaw_deg)
                if px4.setpoint == "position-velocity":
                    v.offboard.set_position_velocity_ned(pos, vel)
                else:
                    v.offboard.set_position_velocity_acceleration_ned(pos, vel, AccelerationNed(*p.acc_ned))
                v.setpoints_sent += 1
            except Exception as exc:  # refused (PX4 left offboard, ...): counted; the mode check reports it
                v.setpoint_errors += 1
                if v.setpoint_errors == 1:
                    log.warning("px4 hil: vehicle %d: setpoint refused: %s", v.id, exc)

    def _wait_estimates(self) -> None:
        """PX4's estimate of the current instant: the odometry sample of the last period before it (stamped with
        PX4's simulated time), waited for in wall time (bounded)."""
        now = self.time_usec
        window = int(1e6 / ODOMETRY_RATE_HZ)
        deadline = time.monotonic() + self.cfg.px4.autopilot_timeout_s
        settle_until: float | None = None
        while True:
            with self._lock:
                odo = {i: v.odometry for i, v in self._vehicles.items()}
            late = [i for i, o in odo.items() if o is None or o.time_usec <= now - ESTIMATE_WINDOWS * window]
            if not late:
                if all(o.time_usec > now - window for o in odo.values()):
                    break
                settle_until = settle_until or time.monotonic() + ESTIMATE_SETTLE_S
                if time.monotonic() > settle_until:
                    break
            elif time.monotonic() > deadline:
                raise Px4Error(f"{', '.join(self._where(i) for i in late)}: no estimate (ODOMETRY) of t = "
                               f"{now / 1e6:.3f} s within {self.cfg.px4.autopilot_timeout_s:.1f} s "
                               f"(px4.autopilot_timeout_s): the autopilot stopped answering")
            time.sleep(0.0005)  # MAVSDK's thread delivers it; PX4's clock does not move meanwhile
        for i, o in odo.items():
            v = self._vehicles[i]
            xi = odometry_state(o, v.origin)
            xi[10] = unwrap_angle(self._yaw.get(i, float(self.cfg.vehicles[v.index].initial_state[10])), xi[10])
            self._yaw[i] = float(xi[10])
            self._estimates[i] = xi
            self.estimate_age_us[i] = now - int(o.time_usec)
            if not v.lifted:  # decided once a step, on the estimate the agents get (px4.liftoff_height_m)
                height = xi[POS[2]] - self.cfg.vehicles[v.index].initial_state[POS[2]]
                v.lifted = height >= self.cfg.px4.liftoff_height_m
                if v.lifted:
                    log.info("px4 hil: vehicle %d lifted off at step %d, %.2f m up: its whole plan from now (%d "
                             "setpoints of its climb only before)", i, self._k + 1, height, v.climb_only_setpoints)

    def _check_modes(self) -> None:
        for v in self._vehicles.values():
            if not v.link_cut and (v.flight_mode != "OFFBOARD" or not v.armed):
                raise Px4Error(f"{self._where(v.id)} left offboard control: flight mode {v.flight_mode}, "
                               f"{'armed' if v.armed else 'disarmed'}")

    # -- the PlantBackend protocol ---------------------------------------------------------------------

    def states(self) -> dict[int, np.ndarray]:
        """The true state of every vehicle, as the plant integrates it (what the metrics score)."""
        return {i: self._x[:, n].copy() for n, i in enumerate(self.ids)}

    def measured(self) -> dict[int, np.ndarray]:
        """PX4's estimate of every vehicle's state at the current step (what the agents measure)."""
        return {i: x.copy() for i, x in self._estimates.items()}

    def command(self, vehicle: int, k: int, thrust: np.ndarray, prediction: np.ndarray, t0: float) -> None:
        """Vehicle's plan for step k: PX4 is sent setpoints sampled from it while step k is flown."""
        v = self._vehicles[vehicle]
        v.command_k, v.prediction = k, np.asarray(prediction, dtype=float)

    def apply(self, k: int, thrusts: dict[int, np.ndarray]) -> None:
        """Fly step k: Δt / h sensor periods of every PX4 (the MPC's thrusts are not applied: PX4 flies)."""
        self._w = np.array([d.draw() + gust_acceleration(self.cfg.disturbance, i, k * self.cfg.dt_s)
                            for i, d in zip(self.ids, self._dist, strict=True)]).T
        try:
            for j in range(self.ticks_per_step):
                if j % self._setpoint_every == 0:
                    self._send_setpoints()
                self._advance()
            self._wait_estimates()
        except AutopilotLost as exc:
            raise Px4Error(str(exc)) from None
        self._k = k + 1
        self._check_modes()
        if self._k % max(1, round(PROGRESS_EVERY_S / self.cfg.dt_s)) == 0:
            log.info("px4 hil: %.1f s simulated, %.1f s of wall time since step 0", self._k * self.cfg.dt_s,
                     time.monotonic() - self._started_at)

    def agent_lost(self, vehicle: int) -> None:
        """The vehicle's onboard computer is gone: no more setpoints reach PX4 (its offboard-loss failsafe acts)."""
        v = self._vehicles[vehicle]
        if not v.link_cut:
            v.link_cut = True
            if v.mavsdk is not None:
                v.mavsdk.destroy()  # MAVSDK would resend the last setpoint at 20 Hz otherwise
            log.warning("px4 hil: vehicle %d's agent is gone: its MAVLink link is cut, PX4's failsafe takes over",
                        vehicle)

    def counters(self) -> dict[str, int]:
        """Setpoints sent and refused, and the age of the last estimate, per vehicle."""
        out = {}
        for i, v in self._vehicles.items():
            out[f"setpoints_sent/{i}"] = v.setpoints_sent
            out[f"setpoint_errors/{i}"] = v.setpoint_errors
            out[f"climb_only_setpoints/{i}"] = v.climb_only_setpoints
            out[f"estimate_age_us/{i}"] = self.estimate_age_us.get(i, -1)
        out["simulated_us"] = self.time_usec
        return out

    def finish(self) -> None:
        """The run is flown: land every vehicle now, before the plant says it is done, so that the autopilots
        are still served however the run's processes are stopped after it (docker compose stops them all)."""
        self._land_once()

    def _land_once(self) -> None:
        if self._landed:
            return
        self._landed = True
        try:
            if self._server.connected and any(self.motors_armed.values()):
                self._land()
        except Exception as exc:  # closing must not mask why the run ended
            log.warning("px4 hil: landing incomplete: %s", exc)

    def close(self) -> None:
        """Land every vehicle in simulated time (bounded) if :meth:`finish` did not, then release PX4's links
        (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._land_once()
        for v in self._vehicles.values():
            if v.mavsdk is not None and not v.link_cut:
                v.mavsdk.destroy()
        self._server.close()
        unroute_mavsdk_log()

    def _land(self) -> None:
        """Every vehicle down: a vehicle whose agent went silent during the run by PX4's failsafe, the others by a
        land command; flown until all are disarmed, within ``px4.land_timeout_s`` simulated and
        ``px4.land_wall_timeout_s`` wall seconds (the orchestrator waits that much longer for the plant)."""
        commanded = {v.id: v.action.land for v in self._vehicles.values() if not v.link_cut and v.action is not None}
        threads = [threading.Thread(target=fn, daemon=True) for fn in commanded.values()]
        for th in threads:
            th.start()
        px4, tick0, wall0 = self.cfg.px4, self._tick, time.monotonic()
        t_end, wall_end = tick0 + int(px4.land_timeout_s / self.h), wall0 + px4.land_wall_timeout_s
        while any(self.motors_armed.values()) and self._tick < t_end and time.monotonic() < wall_end:
            self._advance()
        log.info("px4 hil: landing flown for %.1f s of simulated time in %.1f s of wall time",
                 (self._tick - tick0) * self.h, time.monotonic() - wall0)
        for v in self._vehicles.values():
            how = "PX4's offboard-loss failsafe" if v.link_cut else "a land command"
            log.info("px4 hil: vehicle %d %s by %s at z = %.2f m, %.1f s of simulated time", v.id,
                     "still armed, not landed" if self.motors_armed[v.id] else "landed and disarmed", how,
                     self._x[4, v.index], self._tick * self.h)


__all__ = ["HilPlant", "ground_contact", "odometry_state", "quaternion_to_euler"]
