"""The ``sih`` PX4 plant: one PX4 SITL per vehicle with PX4's own SIH physics, on the wall clock, through MAVSDK.

The MAVSDK 4.x binding and what both PX4 plants share: :mod:`plant.px4.link`.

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

Frames: :mod:`plant.px4.frames`.

Command path
    The agents' control message carries the plan's prediction (the stored plan's states from step k on). A
    streamer task per vehicle samples the newest one at the wall-clock time (:func:`sample_prediction`) and
    sends it at ``px4.setpoint_rate_hz``: position + velocity + acceleration (``position``), position +
    velocity, or attitude + collective thrust (``attitude``). PX4's own loops close the inner (and, for the
    position setpoints, the position) loop, on SIH's vehicle: a robustness check of the controller against a
    different plant, not a replication of the paper. The scenario's disturbance and gusts are not applied.

Threads
    The plant node is synchronous: an asyncio loop runs in a background thread, telemetry streams keep the
    latest samples there, `SihPlant.states` reads them under a lock and `SihPlant.command` hands
    the newest control to the streamer; neither waits on PX4.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from plant.config import PlantConfig
from plant.model import ANG
from plant.px4.frames import (
    attitude_setpoint,
    ned_to_enu_state,
    position_setpoint,
    sample_prediction,
    unwrap_angle,
    wrap_angle,
)
from plant.px4.link import Px4Error, describe_health, discover_autopilot, first, route_mavsdk_log, unroute_mavsdk_log
from plant.px4.params import autopilot_parameters, instance_of, origin_offsets, validate

log = logging.getLogger(__name__)

T = TypeVar("T")

HEADING_TOLERANCE_DEG = 5.0  # start-up: heading error at which the vehicle counts as aligned
TAKEOFF_FRACTION = 0.95  # start-up: share of takeoff_altitude_m at which the take-off counts as done
TELEMETRY_RATE_HZ = 25.0  # requested rate of the position-velocity and attitude streams: 5 samples a step
# (50 Hz for five vehicles was more than the plant's callbacks kept up with on 2 cores next to five PX4s)
PARAM_TIMEOUT_S = 5.0  # longest the hover-throttle parameter read may take (else: no thrust rescaling)
PARAM_SET_TIMEOUT_S = 5.0  # longest one parameter write may take at start-up
CLOSE_TIMEOUT_S = 5.0  # longest each close() step (stop offboard, land) may take per vehicle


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


class SihPlant:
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
        route_mavsdk_log()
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
                v.system = await discover_autopilot(v.mavsdk)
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
            health = await first(v.telemetry.subscribe_health(),
                                  lambda h: h.is_armable and h.is_local_position_ok,
                                  max(deadline - loop.time(), 0.0), timeout,
                                  f"{where}: not armable with a valid local position")
            log.info("px4: %s healthy (%s)", where, describe_health(health))
            await self._set_parameters(v, where)  # before arming: the vehicle and the failsafes it flies with
            v.hover_fraction = await self._hover_fraction(v)
            await v.action.set_takeoff_altitude(alt)
            await v.action.arm()
            v.armed = True
            await v.action.takeoff()
            pv = await first(v.telemetry.subscribe_position_velocity_ned(),
                              lambda pv: -pv.position.down_m >= TAKEOFF_FRACTION * alt,
                              timeout, timeout, f"{where}: take-off to {alt:.1f} m not reached")
            yaw_ned_deg = math.degrees(wrap_angle(math.pi / 2 - v.initial_yaw_rad))
            v.hold = PositionNedYaw(pv.position.north_m, pv.position.east_m, -alt, yaw_ned_deg)
            await v.offboard.set_position_ned(v.hold)
            await v.offboard.start()
            tolerance = math.radians(HEADING_TOLERANCE_DEG)
            await first(v.telemetry.subscribe_attitude_euler(),
                         lambda e: abs(wrap_angle(math.radians(e.yaw_deg - yaw_ned_deg))) <= tolerance,
                         timeout, timeout, f"{where}: heading {yaw_ned_deg:.0f}° (NED) not reached")
            # the flight mode comes with PX4's 1 Hz heartbeat: wait until it says offboard, so that the run's
            # check (a vehicle that leaves offboard fails the run) never reads the mode from before the start
            await first(v.telemetry.subscribe_flight_mode(), lambda m: getattr(m, "name", "") == "OFFBOARD",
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

    def measured(self) -> None:
        """The states are PX4's own telemetry already (SIH's truth is not reachable)."""
        return None

    def agent_lost(self, vehicle: int) -> None:
        """Nothing: the streamer holds the newest plan; PX4's offboard loss acts once the plant stops."""

    def finish(self) -> None:
        """Nothing yet: the vehicles land on the wall clock in :meth:`close`."""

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
        unroute_mavsdk_log()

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


__all__ = ["SihPlant"]
