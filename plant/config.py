"""The plant's resolved slice of the scenario."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from common.config import check
from plant.model import NX, Airframe
from plant.px4.sensors import SensorConfig

Clock = Literal["lockstep", "realtime"]
Backend = Literal["sim", "px4"]


@dataclass(frozen=True)
class Gust:
    """A gust unknown to every controller, added to the vehicle's acceleration.

    Attributes:
        vehicle: vehicle id.
        t0_s: start time (s).
        duration_s: duration (s).
        accel_mps2: acceleration added to (ẍ, ÿ, z̈) while the gust lasts (m/s², world ENU).
    """

    vehicle: int
    t0_s: float
    duration_s: float
    accel_mps2: tuple[float, float, float]

    def __post_init__(self) -> None:
        check(self.duration_s > 0, "duration_s", f"must be positive, got {self.duration_s}")


@dataclass(frozen=True)
class DisturbanceConfig:
    """The additive disturbance ω of (4), ‖ω‖ ≤ ω̄ (Assumption 2).

    Attributes:
        bound: ω̄; each step a direction uniform on the unit sphere of the 12-dimensional ξ̇ and a magnitude
            uniform in [0, ω̄] are drawn and held over the step, one seeded stream per vehicle.
        gusts: gusts beyond the paper.
    """

    bound: float = 0.015
    gusts: tuple[Gust, ...] = ()

    def __post_init__(self) -> None:
        check(self.bound >= 0, "bound", f"must be >= 0, got {self.bound}")


@dataclass(frozen=True)
class VehicleSpec:
    """A vehicle of the plant.

    Attributes:
        id: vehicle id (1 = leader).
        initial_state: ξ(0) (12).
    """

    id: int
    initial_state: tuple[float, ...]

    def __post_init__(self) -> None:
        check(len(self.initial_state) == NX, "initial_state", f"needs {NX} entries, got {len(self.initial_state)}")


Setpoint = Literal["position", "position-velocity", "attitude"]
Simulator = Literal["hil", "sih"]


@dataclass(frozen=True)
class Px4Config:
    """PX4 SITL backend settings (one PX4 instance per vehicle).

    Attributes:
        simulator: whose physics PX4 flies: ``hil`` (the testbed is PX4's simulator over ``simulator_mavlink``:
            PX4 flies the airframe the MPC plans with, on the lockstep clock, ``plant.px4.hil``) or ``sih`` (PX4's
            own SIH physics and vehicle, on the wall clock, ``plant.px4.sih``).
        sensors: ``hil``: the sensors PX4 is served (``plant/px4/sensors.toml`` presets, EKF2 told the same).
        simulator_host: ``hil``: the address the plant listens on for PX4's simulator links.
        simulator_port_offset: ``hil``: PX4 instance n connects to TCP port 4560 + n + this offset (PX4's own
            start-up script sets 4560 + n; an offset needs a PX4 started with its port moved).
        autopilot_timeout_s: ``hil``: wall-clock time a PX4 may take to answer its sensors or send its estimate
            before the run fails naming it (s).
        land_timeout_s: ``hil``: at the end of a run, the simulated time the vehicles may take to land and disarm
            (s; a land command from 5 m and PX4's land detector take about 8 s).
        land_wall_timeout_s: ... and the wall time the landing may take (s). Lockstep runs at PX4's speed, which
            was 0.5× real time with five autopilots on 2 cores. The orchestrator lets the plant this much longer
            than the other processes to end after a stop.
        system_address_base: MAVSDK address of vehicle 1; vehicle i uses port base + i − 1, which PX4 SITL
            instance ``port − 14540`` sends to (``up --px4-sitl`` starts those instances).
        takeoff_altitude_m: altitude reached by PX4's own takeoff before offboard control starts (m).
        connect_timeout_s: how long each start-up phase of a vehicle may take (discovery and health, take-off,
            heading) (s).
        setpoint: what PX4 is sent, sampled from the plan's prediction at the wall-clock time: ``position``
            (position, velocity and acceleration, PX4's position loop tracks the plan), ``position-velocity``
            (no acceleration feed-forward: PX4's velocity loop makes its own), or ``attitude``
            (attitude and collective thrust, PX4's attitude loop only; the MPC stays the position controller).
        yaw: the heading of position setpoints: ``initial`` (the vehicle's initial ψ throughout, the paper's
            ψ_r = 0) or ``plan`` (the plan's predicted ψ, which drifts with the yaw the MPC measures).
        ocp_rates: the angular rates each agent's OCP starts from: ``plan`` (the rates the plan in force
            predicts at the step) or ``measured`` (PX4's estimate, as the sim plant's truth). PX4's attitude loop
            is about eight times faster than the model's, so its measured rates, carried on by the model over the
            first samples PX4 flies, made the plans overshoot and the vehicles swing (docs/px4.md).
        liftoff_height_m: ``hil``: a vehicle is sent only its plan's climb (its start's horizontal position,
            no horizontal velocity or acceleration) until PX4's estimate has it this high above its start (m), as
            a pilot climbs before moving sideways: on the plant's ground, which holds a vehicle level, the plan's
            sideways motion wound up PX4's attitude loop and the vehicle swung at lift-off (docs/px4.md). 0: the
            whole plan from the first step (before 2026-12-24).
        setpoint_rate_hz: how often each vehicle's setpoint is sampled and sent (Hz, wall clock).
        setpoint_lead_s: the prediction is sampled this far ahead of the wall-clock time, against PX4's own
            tracking lag (s).
        telemetry_timeout_s: a vehicle whose telemetry is older than this fails the run (s, wall clock).
        parameters: PX4 parameters set at start-up over those of ``plant/px4/hil_params.toml`` or ``sih_params.toml``
            and the airframe-derived ones (name = value; integers are set as INT32, numbers with a point as FLOAT).
        sitl_dir: a PX4 SITL build folder (``bin/px4``, ``etc/``) from which ``up`` starts one autopilot per
            vehicle ("": connect to autopilots that run already; ``up --px4-sitl DIR`` sets it).
    """

    system_address_base: str = "udpin://0.0.0.0:14540"
    takeoff_altitude_m: float = 5.0  # the leader's path starts at 5 m: the run does not open with a climb
    connect_timeout_s: float = 60.0
    setpoint: Setpoint = "position"
    yaw: Literal["initial", "plan"] = "initial"
    ocp_rates: Literal["plan", "measured"] = "plan"
    liftoff_height_m: float = 0.3
    setpoint_rate_hz: float = 20.0
    setpoint_lead_s: float = 0.0
    telemetry_timeout_s: float = 2.0
    parameters: dict[str, int | float] = field(default_factory=dict)
    sitl_dir: str = ""
    simulator: Simulator = "hil"
    sensors: SensorConfig = field(default_factory=SensorConfig)
    simulator_host: str = "127.0.0.1"
    simulator_port_offset: int = 0
    autopilot_timeout_s: float = 10.0
    land_timeout_s: float = 30.0
    land_wall_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("takeoff_altitude_m", "connect_timeout_s", "setpoint_rate_hz", "telemetry_timeout_s",
                     "autopilot_timeout_s", "land_timeout_s", "land_wall_timeout_s"):
            value = getattr(self, name)
            check(value > 0, name, f"must be positive, got {value}")
        for name in ("setpoint_lead_s", "liftoff_height_m"):
            check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)}")
        for name in self.parameters:
            check(name.isascii() and name.replace("_", "").isalnum() and name.isupper() and len(name) <= 16,
                  f"parameters.{name}", "is not a PX4 parameter name (upper case, at most 16 characters)")


@dataclass(frozen=True)
class PlantConfig:
    """Everything the plant process needs.

    Attributes:
        backend: ``sim`` (integrate the model) or ``px4`` (drive PX4 SITL through MAVSDK).
        clock: ``lockstep`` (the plant owns time) or ``realtime`` (wall-clock paced).
        dt_s: sampling period Δt (s).
        steps: number of control steps K (the run covers K Δt seconds).
        rk4_substeps: RK4 sub-steps per Δt.
        airframe: the vehicles' airframe.
        vehicles: the vehicles, in id order.
        disturbance: the disturbance model.
        seed: the run's seed.
        realtime_factor: wall-clock speed-up in realtime mode (1 = real time); a control must arrive within
            its period Δt / realtime_factor or it is a deadline miss. PX4 SITL must run at the same speed
            (``PX4_SIM_SPEED_FACTOR``, which ``up --px4-sitl`` sets).
        lockstep_pace: lockstep only: a step is integrated no earlier than k Δt / lockstep_pace wall seconds
            after the start (0: as soon as every control is in). Slows a run down to be watched; same result.
        failsafe_after_steps: realtime: after this many steps in a row without a control from its agent, a
            vehicle flies :func:`plant.model.failsafe_thrust` (level, no climb or sink) instead of the last
            control, until a control comes again (0: hold the last control however long). PX4 has its own.
        px4: PX4 backend settings.
    """

    backend: Backend
    clock: Clock
    dt_s: float
    steps: int
    rk4_substeps: int
    airframe: Airframe
    vehicles: tuple[VehicleSpec, ...]
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    seed: int = 0
    realtime_factor: float = 1.0
    lockstep_pace: float = 0.0
    failsafe_after_steps: int = 5
    px4: Px4Config = field(default_factory=Px4Config)

    def __post_init__(self) -> None:
        check(self.dt_s > 0, "dt_s", f"must be positive, got {self.dt_s}")
        check(self.steps >= 1, "steps", f"must be >= 1, got {self.steps}")
        check(self.realtime_factor > 0, "realtime_factor", f"must be positive, got {self.realtime_factor}")
        check(self.lockstep_pace >= 0, "lockstep_pace", f"must be >= 0, got {self.lockstep_pace}")
        check(self.failsafe_after_steps >= 0, "failsafe_after_steps", f"must be >= 0, got {self.failsafe_after_steps}")
        check(len(self.vehicles) >= 1, "vehicles", "needs at least one vehicle")
        check(not (self.backend == "px4" and self.px4.simulator == "sih" and self.clock == "lockstep"), "clock",
              "PX4's SIH physics runs on the wall clock: px4.simulator = \"sih\" needs clock = \"realtime\"")
        if self.backend == "px4" and self.px4.simulator == "hil":
            # flown once with attitude setpoints from the plan: the MPC failed 131 times in 10 s of simulated time
            # and the formation fell apart; the hil plant sends position setpoints only
            check(self.px4.setpoint != "attitude", "px4.setpoint",
                  "'attitude' is for px4.simulator = \"sih\"; the hil plant flies 'position' or 'position-velocity'")
            periods = self.dt_s * self.px4.sensors.imu_rate_hz
            check(abs(periods - round(periods)) < 1e-9 and round(periods) >= 1, "px4.sensors.imu_rate_hz",
                  f"dt_s = {self.dt_s} s must be a whole number of sensor periods, got {periods:g}")

    @property
    def stop_allowance_s(self) -> float:
        """How much longer than the other processes the plant may take to end after a stop (s, wall clock): the
        hil plant lands the vehicles in lockstep first (``px4.land_wall_timeout_s``); the others end at once."""
        return self.px4.land_wall_timeout_s if self.backend == "px4" and self.px4.simulator == "hil" else 0.0
