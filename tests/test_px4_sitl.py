"""Both PX4 plants against real PX4 SITL: the hil plant (PX4 as the testbed's simulator, lockstep) through take-off,
hold and landing, an autopilot that never becomes healthy, the paper run and a killed agent; the sih plant (PX4's
own physics, wall clock) through start-up, setpoints, a frozen autopilot, landing and the paper run.

The PX4 build is found at ``$EDMPC_PX4_SITL``, else ``../shared/px4-sitl`` beside the project (docs/px4.md says how
to make one); the tests skip only where there is none, saying so. Every PX4 instance runs in a process group of its
test and is ended through it; each test takes a block of PX4 instances whose MAVLink ports are free, so runs do not
cross-talk.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from orchestrator.px4_sitl import autopilots, default_build
from plant.config import PlantConfig, Px4Config, VehicleSpec
from plant.model import load_airframe
from plant.px4.hil import HilPlant
from plant.px4.link import Px4Error
from plant.px4.sih import SihPlant
from tests.conftest import PX4_FIVE_REALTIME_FACTOR, assert_hil_paper_flight, pid_alive, wait_for

ROOT = Path(__file__).resolve().parents[1]
BUILD = default_build(ROOT)
pytestmark = [pytest.mark.px4, pytest.mark.skipif(
    BUILD is None, reason="no PX4 SITL build at ../shared/px4-sitl or $EDMPC_PX4_SITL: the px4 backend is untested")]
AF = load_airframe("paper")


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def free_instances(n: int) -> int:
    """The first of n consecutive PX4 instances whose MAVLink ports are all free (instances 0..9 have ports of
    their own: PX4 sends every higher one to 14549)."""
    for first in range(0, 10 - n + 1):
        ports = [base + first + i for i in range(n) for base in (14540, 14580, 18570, 14280, 13030, 19450)]
        if all(_udp_free(p) for p in ports):
            return first
    pytest.fail("no block of free PX4 MAVLink ports")


def one_vehicle(first: int, simulator: str = "sih", **px4: object) -> PlantConfig:
    """One vehicle on PX4 instance ``first``: PX4's SIH on the wall clock, or the hil plant in lockstep."""
    clock, steps = ("realtime", 100) if simulator == "sih" else ("lockstep", 75)
    return PlantConfig(backend="px4", clock=clock, dt_s=0.2, steps=steps, rk4_substeps=2, airframe=AF,  # type: ignore[arg-type]
                       vehicles=(VehicleSpec(1, (0.0,) * 12),),
                       px4=Px4Config(system_address_base=f"udpin://0.0.0.0:{14540 + first}", simulator=simulator,  # type: ignore[arg-type]
                                     **px4))  # type: ignore[arg-type]


@pytest.fixture
def sitl(tmp_path: Path) -> Iterator[list[subprocess.Popen[bytes]]]:
    """PX4 processes a test starts; each in its own process group, all ended (and checked gone) at the end."""
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    assert not [p.pid for p in procs if pid_alive(p.pid)]


def start_px4(cfg: PlantConfig, run_dir: Path, procs: list[subprocess.Popen[bytes]]) -> list[Path]:
    logs = []
    for ap in autopilots(BUILD, run_dir, cfg):  # type: ignore[arg-type]
        log_path = ap.cwd / "px4.log"
        with open(log_path, "wb") as log_file:
            procs.append(subprocess.Popen(list(ap.command), cwd=ap.cwd, env={**os.environ, **ap.env},
                                          stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                          start_new_session=True))
        logs.append(log_path)
    return logs


def test_sih_one_vehicle_takes_off_flies_a_setpoint_survives_a_freeze_and_lands(sitl, tmp_path: Path) -> None:
    first = free_instances(1)
    cfg = one_vehicle(first, takeoff_altitude_m=2.0, telemetry_timeout_s=1.0, connect_timeout_s=60.0)
    (log,) = start_px4(cfg, tmp_path, sitl)
    plant = SihPlant(cfg)  # discovery, health, parameters, arm, take-off, offboard hold: all waited on
    try:
        x0 = plant.states()[1]
        assert x0[4] == pytest.approx(2.0, abs=0.3)  # hovering at the take-off altitude (ENU z up)
        # the scenario's heading ψ = 0 (east); under SIH's in-flight IMU noise EKF2's heading wanders by up to
        # about 0.2 rad (plant/px4/sih_params.toml; 10.6° seen once in CI against a 10° bound that ignored it, 15.2°
        # in a fresh-clone CI run of 2026-12-23 on a loaded machine): a wrong frame or sign is 90° or more off
        assert abs(x0[10]) < np.radians(20)
        # a plan that holds a point 1 m east, 0.5 m higher: the streamer flies it
        target = x0.copy()
        target[[0, 4]] += [1.0, 0.5]
        target[[1, 3, 5, 7, 9, 11]] = 0.0
        plant.command(1, 0, np.full(4, AF.hover_thrust_n), target[None, :], time.monotonic())
        wait_for(lambda: np.linalg.norm(plant.states()[1][[0, 4]] - target[[0, 4]]) < 0.15, 20,
                 "the vehicle at the commanded point")

        os.kill(sitl[0].pid, signal.SIGSTOP)  # the autopilot stops answering
        try:
            t0 = time.monotonic()
            plant.command(1, 1, np.full(4, AF.hover_thrust_n), target[None, :], time.monotonic())
            assert time.monotonic() - t0 < 0.05  # never waits on PX4

            def stale() -> bool:
                try:
                    plant.states()
                except Px4Error as exc:
                    assert "stopped answering" in str(exc) and "vehicle 1" in str(exc)
                    return True
                return False

            wait_for(stale, 5, "the frozen autopilot reported")
        finally:
            os.kill(sitl[0].pid, signal.SIGCONT)

        def answering() -> bool:
            try:
                plant.states()
            except Px4Error:
                return False
            return True

        wait_for(answering, 10, "telemetry again after SIGCONT")
    finally:
        plant.close()  # stops offboard and lands
    wait_for(lambda: "Landing detected" in log.read_text(errors="replace"), 60, "PX4 to detect the landing")


@pytest.mark.parametrize("simulator", ["sih", "hil"])
def test_an_autopilot_that_never_becomes_healthy_is_named_within_the_timeout(simulator: str, sitl,
                                                                            tmp_path: Path) -> None:
    first = free_instances(1)
    # PX4 runs and answers, but never has a valid local position: SIH without a GPS fix (SIM_GPS_USED = 0 from
    # boot), the hil plant's PX4 without GPS fusion (EKF2_GPS_CTRL = 0)
    no_position = {"sih": {"SIM_GPS_USED": 0}, "hil": {"EKF2_GPS_CTRL": 0}}[simulator]
    cfg = one_vehicle(first, simulator, connect_timeout_s=15.0, parameters=no_position)
    start_px4(cfg, tmp_path, sitl)
    t0 = time.monotonic()
    with pytest.raises(Px4Error, match=rf"vehicle 1 \(udpin://0\.0\.0\.0:{14540 + first}, PX4 SITL instance "
                                       rf"{first}\).*not armable with a valid local position within 15\.0 s"):
        (SihPlant if simulator == "sih" else HilPlant)(cfg)
    assert time.monotonic() - t0 < 15.0 + 15.0


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def test_sih_paper_scenario_flies_on_five_px4_autopilots_started_by_up(cli, tmp_path: Path) -> None:
    first = free_instances(5)
    run_dir = tmp_path / "px4run"
    up = cli("up", "--plant", "px4", "--px4-simulator", "sih", "--px4-sitl", str(BUILD), "--duration", "30", "--quiet",
             "--set", f'px4.system_address_base="udpin://0.0.0.0:{14540 + first}"',
             "--set", f"realtime.factor={PX4_FIVE_REALTIME_FACTOR}", out=run_dir)
    code = up.wait(600)
    out = up.output()
    assert code == 0, out
    manifest = json.loads((run_dir / "manifest.json").read_text())
    autopilot_entries = [p for p in manifest["processes"] if p["role"] == "px4"]
    assert sorted(p["id"] for p in autopilot_entries) == [1, 2, 3, 4, 5]
    assert all(p["exit_code"] is not None for p in autopilot_entries)
    assert all((run_dir / "logs" / f"px4-{i}.log").stat().st_size > 0 for i in range(1, 6))
    m = _metrics(run_dir)
    assert m["steps"] == 150
    assert m["totals"]["solver_failures"] == 0
    misses = m["totals"]["deadline_misses"]
    # the 1 % of missed deadlines aimed at is met by the 60 s runs on a quiet machine (docs/px4.md: 1 of 1500);
    # 30 s holds the fly-in's slow first solves at a larger share, and a loaded machine misses more (13 and 16 of
    # 750 seen): a realtime count, so the bound is the 5 % where a starved run, not a busy one, fails
    assert misses <= 0.05 * 5 * m["steps"], misses
    f = m["formation"]
    # t in [20, 30] s; on failure the per-follower figures and the run's counts say which vehicle and why. The hil
    # flight's bounds (conftest.assert_hil_paper_flight): at a quarter speed, runs here reached [-0.41, +0.69],
    # [-0.44, +0.54] and [-0.45, +0.51] m, and a fresh-clone CI run +1.40 m (2026-12-18: follower 4 2.06 m off its
    # reference at 26 s and back by 29.6 s, 0 deadlines missed, rms 0.41 m), the follower excursions that PX4 flights
    # show on the lockstep hil plant too (docs/px4.md, Determinism): not the machine's load. A wrong frame or sign
    # sends the followers metres away.
    assert -1.0 <= f["distance_error_min_m"] and f["distance_error_max_m"] <= 3.0, (f, m["totals"])
    assert f["distance_error_rms_m"] <= 0.6, (f, m["totals"])


def test_hil_one_vehicle_takes_off_holds_and_lands_in_lockstep(sitl, tmp_path: Path) -> None:
    first = free_instances(1)
    cfg = one_vehicle(first, "hil", connect_timeout_s=60.0)
    start_px4(cfg, tmp_path, sitl)
    plant = HilPlant(cfg)  # connect, health, parameters, arm, offboard on the ground: all in simulated time
    try:
        x0, est0 = plant.states()[1], plant.measured()[1]
        assert x0[4] == 0.0  # on the ground, where the scenario starts it
        assert np.linalg.norm(est0[[0, 2, 4]] - x0[[0, 2, 4]]) < 0.2  # PX4's EKF knows where it is
        target = np.zeros(12)
        target[[0, 4]] = [1.0, 2.0]  # 1 m east and 2 m up from the first step
        errors, path = [], []
        t_us = plant.time_usec
        for k in range(75):  # 15 s of simulated time
            plant.command(1, k, np.full(4, AF.hover_thrust_n), target[None, :], 0.0)
            plant.apply(k, {})
            path.append(plant.states()[1][[0, 2, 4]])
            if k >= 50:  # after 10 s: holding
                errors.append(np.linalg.norm(plant.states()[1][[0, 2, 4]] - target[[0, 2, 4]]))
        # climbed first (px4.liftoff_height_m): sent the sideways setpoint on the ground, PX4's attitude integrators
        # wound up against the ground, which holds the vehicle level, and it swung by 1.4-4.4 m at lift-off in 4 of
        # 7 tries (docs/px4.md); nothing but the climb is sent until it is 0.3 m up
        path_m = np.array(path)
        low = path_m[:, 2] < 0.25
        assert low.any() and np.all(np.abs(path_m[low, :2]) < 0.05), path_m[low]
        assert np.all(path_m[:, 0] < 1.3) and np.all(np.abs(path_m[:, 1]) < 0.3), path_m  # no swing past it
        assert plant.counters()["climb_only_setpoints/1"] > 0
        # PX4's clock is the testbed's: exactly 75 steps of 50 sensor periods of 4 ms
        assert plant.time_usec - t_us == 75 * 50 * 4000
        assert max(errors) < 0.15, max(errors)  # the true state, as the plant integrates it
        est = plant.measured()[1]
        assert np.linalg.norm(est[[0, 2, 4]] - plant.states()[1][[0, 2, 4]]) < 0.2
        assert plant.counters()["setpoint_errors/1"] == 0
    finally:
        plant.close()  # lands in simulated time
    assert plant.states()[1][4] == 0.0 and not plant.motors_armed[1]  # down and disarmed


def test_hil_an_autopilot_that_stops_answering_is_named_and_lockstep_does_not_hang(sitl, tmp_path: Path) -> None:
    first = free_instances(1)
    cfg = one_vehicle(first, "hil", autopilot_timeout_s=3.0)
    start_px4(cfg, tmp_path, sitl)
    plant = HilPlant(cfg)
    try:
        plant.command(1, 0, np.full(4, AF.hover_thrust_n), np.zeros((1, 12)), 0.0)
        plant.apply(0, {})
        os.kill(sitl[0].pid, signal.SIGSTOP)  # PX4 frozen: it answers no sensor message any more
        t0 = time.monotonic()
        try:
            with pytest.raises(Px4Error, match=rf"vehicle 1 \(simulator port {4560 + first}\).*within 3\.0 s "
                                               rf"\(px4\.autopilot_timeout_s\)"):
                plant.apply(1, {})
            assert time.monotonic() - t0 < 3.0 + 2.0
        finally:
            os.kill(sitl[0].pid, signal.SIGCONT)
    finally:
        plant.close()


def _liftoff_delays(run_dir: Path) -> dict[int, float]:
    """Per vehicle, the time from its first plan to when it leaves the ground (2 cm up), from timeseries.csv (s)."""
    first_plan: dict[int, float] = {}
    off: dict[int, float] = {}
    with (run_dir / "timeseries.csv").open() as f:
        for row in csv.DictReader(f):
            i, t = int(row["vehicle"]), float(row["t_s"])
            if row["triggered"] == "1":
                first_plan.setdefault(i, t)
            if float(row["z"]) > 0.02:
                off.setdefault(i, t)
    return {i: off[i] - first_plan[i] for i in sorted(off)}


def test_hil_paper_scenario_flies_on_five_px4_autopilots_in_lockstep(cli, tmp_path: Path) -> None:
    """The five-vehicle flight, 60 s, seed 0, typical sensors, started by ``up``: its bounds are
    tests.conftest.assert_hil_paper_flight's (docs/px4.md has the runs' figures; the paper's band is reported
    there, not assumed here)."""
    first = free_instances(5)
    run_dir = tmp_path / "hil"
    up = cli("up", "--plant", "px4", "--px4-sitl", str(BUILD), "--quiet",
             "--set", f'px4.system_address_base="udpin://0.0.0.0:{14540 + first}"', out=run_dir)
    code = up.wait(900)
    out = up.output()
    assert code == 0, out
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["clock"] == "lockstep"
    assert sorted(p["id"] for p in manifest["processes"] if p["role"] == "px4") == [1, 2, 3, 4, 5]
    assert_hil_paper_flight(_metrics(run_dir))
    # every vehicle through PX4's own take-off after its first plan, alike (hil.PRE_START_DEPTH_M): before, PX4
    # began the take-off of 3 of 5 on the ground before step 0, and those left it 0.2 s after their first plan,
    # the two others 1.6 s after theirs
    delays = _liftoff_delays(run_dir)
    assert sorted(delays) == [1, 2, 3, 4, 5] and max(delays.values()) - min(delays.values()) <= 0.4, delays
    # and PX4's take-off ramp at hil_params.toml's 0.5 s: 0.4 s after the first plan (1.6-1.8 s at PX4's 3 s)
    assert max(delays.values()) <= 1.0, delays
    # every vehicle down and disarmed before the autopilots were stopped: the landing takes about 7 s of simulated
    # time, 8.4-11.8 s of wall time here (px4.land_wall_timeout_s; 8 s, the bound before, cut such landings short)
    plant_log = (run_dir / "logs" / "plant-0.log").read_text(errors="replace")
    assert plant_log.count("landed and disarmed by a land command") == 5, plant_log[-3000:]


def test_hil_edmpc_safe_keeps_every_vehicle_in_formation_on_five_px4_autopilots(cli, tmp_path: Path) -> None:
    """edmpc-safe (issue 20) on PX4: before the measured trigger level was taken against the plan PX4 flies and
    capped at the paper's O, no deviation trigger ever fired on PX4, follower 3 swung 1-4 m about its reference
    and was lost at t = 40 s (42.6 m off, 0.091 m separation). With the OCP started from PX4's measured angular
    rates, 4 flights of 21 went 2.5-3.3 m off their slots (rms 0.55-1.01 m) and 2 of 3 on 2026-12-24 1.3 and 2.0 m;
    started from the plan's rates (``px4.ocp_rates = "plan"``, docs/px4.md), six flights stayed within +0.374 m
    (rms 0.063-0.084 m), so the distance error is held to 1.5 m and an rms of 0.3 m. Minimum separation: 0.169-0.373
    m in those six (0.3 m in five; the closest in the fly-in), and a CI run of 2026-12-22 kept 0.179 m (the leader
    and follower 2 at 2.4 s, in the take-off). With every vehicle's take-off alike and climbing first (2026-12-24),
    0.241-0.369 m in six flights (0.3 m in five): it is held to 0.15 m."""
    first = free_instances(5)
    run_dir = tmp_path / "safe"
    up = cli("up", "--plant", "px4", "--px4-sitl", str(BUILD), "--controller", "edmpc-safe", "--quiet",
             "--set", f'px4.system_address_base="udpin://0.0.0.0:{14540 + first}"', out=run_dir)
    assert up.wait(900) == 0, up.output()
    m = _metrics(run_dir)
    assert_hil_paper_flight(m, max_error_m=1.5, rms_m=0.3)
    assert m["totals"]["trigger_reasons"]["deviation"] > 0, m["totals"]  # the trigger is alive on PX4
    assert m["min_separation_m"] >= 0.15, (m["min_separation_m"], m["safety"]["per_pair"])


def test_hil_an_agent_killed_mid_flight_is_landed_by_px4s_failsafe_and_the_run_stops(cli, tmp_path: Path) -> None:
    first = free_instances(5)
    run_dir = tmp_path / "kill"
    up = cli("up", "--plant", "px4", "--px4-sitl", str(BUILD), "--duration", "60", "--quiet",
             "--set", f'px4.system_address_base="udpin://0.0.0.0:{14540 + first}"', out=run_dir)
    plant_log = run_dir / "logs" / "plant-0.log"
    wait_for(lambda: plant_log.exists() and "10.0 s simulated" in plant_log.read_text(errors="replace"), 300,
             "the formation 10 s into its flight (the plant's progress line)")
    agent3 = next(p["pid"] for p in up.manifest()["processes"] if p["role"] == "agent" and p["id"] == 3)
    os.kill(agent3, signal.SIGKILL)
    assert up.wait(120) == 3
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert "agent 3" in manifest["failure"], manifest["failure"]
    pids = [p["pid"] for p in manifest["processes"] if p["role"] == "px4"]
    assert len(pids) == 5 and not [pid for pid in pids if pid_alive(pid)]
    text = plant_log.read_text(errors="replace")
    # vehicle 3 lost its onboard computer: no setpoints, so PX4's own offboard-loss failsafe (COM_OBL_RC_ACT = 4,
    # land) took it down in simulated time; the others were commanded to land
    assert "vehicle 3's agent is gone" in text, text[-3000:]
    assert "vehicle 3 landed and disarmed by PX4's offboard-loss failsafe" in text, text[-3000:]


def test_an_autopilot_stopped_by_a_signal_ends_0_once_the_run_is_over_and_130_during_it(tmp_path: Path) -> None:
    """``python -m orchestrator.px4_sitl`` as docker compose runs it: compose's ``--exit-code-from`` stops every
    container once the orchestrator has ended, possibly before the autopilot has seen the plant go (CI saw 130
    there). Once the run's stop message has come, SIGTERM is a normal end; before it, an interruption."""
    from common.config import to_mapping
    from network import wire
    from network.bus import KeySpace, ZenohBus, ZenohOptions, free_tcp_port, open_session, start_router

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    for over in (False, True):
        run_id = f"pilot-{os.getpid()}-{int(over)}"
        keys = KeySpace(run_id)
        payload = wire.encode_config({"plant": to_mapping(one_vehicle(free_instances(1), simulator="hil"))})
        log_path = tmp_path / f"pilot-{int(over)}.log"
        with start_router(endpoint), ZenohBus(open_session(ZenohOptions(connect=(endpoint,))),
                                              owns_session=True) as bus, open(log_path, "w") as log_file:
            bus.serve(keys.config("plant", 0), lambda payload=payload: payload)
            pilot = subprocess.Popen(
                [sys.executable, "-m", "orchestrator.px4_sitl", "--id", "1", "--run", run_id, "--connect", endpoint,
                 "--sitl", str(BUILD), "--work", str(tmp_path / f"work-{int(over)}")],
                stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)
            try:
                wait_for(lambda path=log_path: "PX4 SITL instance" in path.read_text(), 60, "the autopilot started PX4")
                if over:
                    bus.publish(keys.stop(), wire.encode(wire.StopMessage(id=0, seq=0, k=0, reason="completed")))
                    wait_for(lambda path=log_path: "the run is over" in path.read_text(), 10, "the stop message heard")
                pilot.send_signal(signal.SIGTERM)
                assert pilot.wait(timeout=30) == (0 if over else 130), log_path.read_text()[-2000:]
            finally:
                if pilot.poll() is None:
                    os.killpg(pilot.pid, signal.SIGKILL)
                pilot.wait(timeout=10)
        assert "stopping PX4 (SIGTERM" in log_path.read_text()
