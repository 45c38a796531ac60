"""The in-memory closed loop: the same agent, network and plant nodes as the processes, on an in-memory bus.

Not a second simulator: the nodes here are the ones the processes run (``agents.node``, ``network.emulator``,
``plant.node``); only the transport differs. A lockstep run through Zenoh must give the same metrics.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from agents.node import AgentNode
from controllers.loader import make_controller
from network import wire
from network.bus import Bus, InMemoryBus, KeySpace
from network.emulator import NetworkNode
from orchestrator.results.record import Recording
from orchestrator.scenarios import Resolved
from plant.node import PlantNode
from plant.sim import SimPlant

log = logging.getLogger(__name__)

_RECORDED = {
    "clock": wire.ClockMessage,
    "ctrl": wire.ControlMessage,
    "links": wire.LinkRecordMessage,
    "status": wire.StatusMessage,
    "tx": wire.PlanMessage,
}


def attach_recorder(bus: Bus, keys: KeySpace, recording: Recording,
                    on_kept: Callable[[bytes], None] | None = None) -> None:
    """Record every step's states, every control (with the agent's account of the step), broadcast plan, link
    record and status message of the run; ``on_kept`` gets the payload of each message kept (the journal)."""

    def on_message(key: str, payload: bytes) -> None:
        kind = key.removeprefix(keys.prefix + "/").split("/", 1)[0]
        try:
            kept = recording.add(wire.decode(payload, _RECORDED[kind]))
        except wire.WireError as exc:
            log.debug("recorder rejected on %s: %s", key, exc)
            return
        if kept and on_kept is not None:
            on_kept(payload)

    # In this order: a polled bus (the orchestrator's) drains its subscriptions in order, and a plan and a link
    # record reach the recorder before the control that follows them (the agent's plan goes out before its
    # control, the network's records before the deliveries that let the agents step), so the journal never
    # holds a complete step without the plans and records of the steps before it
    for key_expr in (keys.tx("*"), keys.link_records(), keys.status("*", "*"), keys.ctrl("*"), keys.clock()):
        bus.subscribe(key_expr, on_message)


def record_timing(recording: Recording, wall_s: float, startup_s: float) -> None:
    """Fill the wall-clock figures; transport per step is the stepping time not spent on the slowest solve.

    In lockstep every step waits for its slowest agent, so (wall − Σ_k max_i solve_ms(k, i)) / K is what the
    bus, the network node, the plant and the recorder cost per step.
    """
    k = recording.steps_recorded
    solve = np.nan_to_num(recording.telemetry["solve_ms"][:k])
    critical_ms = float(solve.max(axis=1).sum()) if k else 0.0
    recording.timing.update({
        "wall_s": wall_s,
        "startup_s": startup_s,
        "transport_ms_per_step": max(wall_s * 1e3 - critical_ms, 0.0) / k if k else None,
    })


def run_in_memory(resolved: Resolved, run_id: str = "harness") -> Recording:
    """Run a lockstep scenario to its end in this process and return the recording."""
    if resolved.plant.clock != "lockstep" or resolved.plant.backend != "sim":
        raise ValueError("the in-memory harness runs the sim plant in lockstep only")
    bus = InMemoryBus()
    keys = KeySpace(run_id)
    recording = Recording(resolved.info)
    attach_recorder(bus, keys, recording)
    t0 = time.perf_counter()
    agents = [AgentNode(make_controller(cfg), bus, keys) for cfg in resolved.agents]
    network = NetworkNode(resolved.network, bus, keys)
    plant = PlantNode(resolved.plant, bus, keys, SimPlant(resolved.plant))
    t1 = time.perf_counter()
    try:
        plant.start()
        bus.pump()
        if not plant.done:
            raise RuntimeError(f"the in-memory run stalled at step {plant.k}")
        recording.add(network.status())
        for node in agents:
            recording.add(node.status())
    finally:
        bus.close()  # the nodes and the bus hold each other (subscribed callbacks): freed now, not at a full gc
    wall_s = time.perf_counter() - t1
    record_timing(recording, wall_s, t1 - t0)
    # one thread runs everything here: what the controllers' steps did not take is the testbed's (bench)
    k = max(recording.steps_recorded, 1)
    inside_ms = sum(node.step_s_total for node in agents) * 1e3
    recording.timing.update({"controller_ms_per_step": inside_ms / k,
                             "testbed_ms_per_step": max(wall_s * 1e3 - inside_ms, 0.0) / k})
    return recording
