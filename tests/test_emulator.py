"""The lockstep deliveries, on an in-memory bus: the network node closes step k from the senders' controls of
step k − 1 and the plans they name (lockstep, docs/processes.md), and a receiver holds what it is handed for step k
until it steps k."""

from __future__ import annotations

import numpy as np
import pytest

from agents.agent import Agent
from agents.node import AgentNode
from network import wire
from network.bus import InMemoryBus, KeySpace
from network.emulator import NetworkNode
from orchestrator.scenarios import load_scenario, resolve

pytestmark = pytest.mark.unit


def _plan(sender: int, seq: int, k: int) -> bytes:
    return wire.encode(wire.PlanMessage(id=sender, seq=seq, k=k, states=np.zeros((30, 12)),
                                        frames=np.repeat(np.eye(3)[None], 30, axis=0), genuine=26))


def _control(sender: int, k: int, plan_seq: int = -1) -> bytes:
    return wire.encode(wire.ControlMessage(id=sender, seq=k, k=k, thrust=np.full(4, 4.9), plan_seq=plan_seq))


@pytest.fixture
def net() -> tuple[InMemoryBus, KeySpace, NetworkNode, list[wire.DeliveriesMessage]]:
    resolved = resolve(load_scenario("paper", delay_profile="none", duration_s=2.0))  # τ = 1 on every link
    bus, keys = InMemoryBus(), KeySpace("net")
    node = NetworkNode(resolved.network, bus, keys)
    closed: list[wire.DeliveriesMessage] = []
    bus.subscribe(keys.deliveries(), lambda _k, p: closed.append(wire.decode(p, wire.DeliveriesMessage)))
    return bus, keys, node, closed


def test_a_step_closes_once_every_sender_and_every_named_plan_is_in(net) -> None:
    bus, keys, node, closed = net
    assert node.senders == [1, 2, 3]  # the paper's tree: 4 and 5 send to nobody
    bus.publish(keys.ctrl(1), _control(1, 0, plan_seq=1))  # 1 broadcast plan 1 at step 0 ...
    bus.publish(keys.ctrl(2), _control(2, 0))
    bus.publish(keys.ctrl(4), _control(4, 0))  # not a sender: not waited for, not even read
    bus.pump()
    assert closed == []  # 3's control of step 0 is missing
    bus.publish(keys.ctrl(3), _control(3, 0))
    bus.pump()
    assert closed == []  # ... and 1's plan has not come yet: its control overtook it
    bus.publish(keys.tx(1), _plan(1, 1, 0))
    bus.pump()
    assert [m.k for m in closed] == [1]  # nothing is due at step 0: the first deliveries close step 1
    assert closed[0].delivered.tolist() == [[1, 2, 1], [1, 3, 1]]  # τ = 1: at step 1, to 1's out-neighbours
    assert bus.counts[keys.rx(2, 1)] == bus.counts[keys.rx(3, 1)] == 1


def test_repeated_and_last_step_controls_are_ignored(net) -> None:
    bus, keys, node, closed = net
    steps = node.cfg.steps
    for k in range(steps):
        for src in node.senders:
            bus.publish(keys.ctrl(src), _control(src, k))
        bus.pump()
    assert [m.k for m in closed] == list(range(1, steps))  # the last step's controls close nothing
    for src in node.senders:  # a restarted agent's repeat of an old step
        bus.publish(keys.ctrl(src), _control(src, 3))
    bus.pump()
    assert len(closed) == steps - 1 and node.status().counters["rejected"] == 0


def test_a_late_receiver_holds_a_plan_due_at_k_until_it_steps_k() -> None:
    """The network closes step 1 from the senders' controls of step 0; a leaf still at step 0 (its state of step 0
    late) is handed step 1's deliveries first, and must step 0 as if they had not come."""
    resolved = resolve(load_scenario("paper", delay_profile="none", duration_s=2.0))
    leaf = next(cfg for cfg in resolved.agents if cfg.id == 4)  # 4 receives from 2, sends to nobody
    states = {cfg.id: np.asarray(cfg.initial_state, dtype=float) for cfg in resolved.agents}

    def controls_of_step(early_plan: bool) -> list[wire.ControlMessage]:
        bus, keys = InMemoryBus(), KeySpace("late")
        AgentNode(Agent(leaf), bus, keys)
        sent: list[wire.ControlMessage] = []
        bus.subscribe(keys.ctrl(4), lambda _k, p: sent.append(wire.decode(p, wire.ControlMessage)))
        plan = wire.decode(_plan(2, 1, 0), wire.PlanMessage)  # all at the origin: used early, it would show
        clock = [wire.ClockMessage(id=0, seq=k, k=k, vehicles=np.array([4]), states=states[4][None], t_s=0.1 * k)
                 for k in (0, 1)]
        if early_plan:  # step 1's deliveries overtake the leaf's state of step 0
            bus.publish(keys.rx(4, 2), wire.encode(plan))
            bus.publish(keys.deliveries(), wire.encode(wire.DeliveriesMessage(
                id=0, seq=1, k=1, delivered=np.array([[2, 4, 1]], dtype=np.int64))))
        bus.publish(keys.clock(), wire.encode(clock[0]))
        bus.pump()
        if not early_plan:
            bus.publish(keys.rx(4, 2), wire.encode(plan))
            bus.publish(keys.deliveries(), wire.encode(wire.DeliveriesMessage(
                id=0, seq=1, k=1, delivered=np.array([[2, 4, 1]], dtype=np.int64))))
        bus.publish(keys.clock(), wire.encode(clock[1]))
        bus.pump()
        return sent

    early, in_order = controls_of_step(True), controls_of_step(False)
    assert [c.k for c in early] == [c.k for c in in_order] == [0, 1]
    for a, b in zip(early, in_order, strict=True):
        assert np.array_equal(a.thrust, b.thrust) and a.reason == b.reason


def _placed_plan(sender: int, seq: int, k: int, position: tuple[float, float, float]) -> bytes:
    states = np.zeros((30, 12))
    states[:, [0, 2, 4]] = position
    return wire.encode(wire.PlanMessage(id=sender, seq=seq, k=k, states=states,
                                        frames=np.repeat(np.eye(3)[None], 30, axis=0), genuine=26))


def test_a_ranged_safety_link_carries_a_plan_only_while_its_agents_are_within_range() -> None:
    """Agents 1 (leader) and 5: 1 -> 5 is a safety link (not a formation edge), ranged at 3 m; 1 -> 2 a formation
    edge, never ranged. Where their broadcasts place them decides, at the step each plan is sent."""
    resolved = resolve(load_scenario("paper", ("safety.range_m=3.0",), controller="edmpc-safe",
                                     delay_profile="none", duration_s=2.0))
    assert {(link.src, link.dst): link.range_m for link in resolved.network.links}[(1, 5)] == 3.0
    bus, keys = InMemoryBus(), KeySpace("ranged")
    node = NetworkNode(resolved.network, bus, keys)

    def step(k: int, plans: dict[int, tuple[float, float, float]]) -> None:
        for src, position in plans.items():
            bus.publish(keys.tx(src), _placed_plan(src, k + 1, k, position))
        for src in node.senders:
            bus.publish(keys.ctrl(src), _control(src, k, plan_seq=k + 1 if src in plans else -1))
        bus.pump()

    step(0, {1: (0.0, 0.0, 0.0)})  # 5 not heard of yet: in range
    step(1, {5: (0.0, 5.0, 0.0)})  # 5 says it is 5 m away
    step(2, {1: (0.0, 0.0, 0.0)})  # out of range for 5, not for 2 (a formation edge)
    step(3, {5: (0.0, 2.0, 0.0), 1: (0.0, 0.0, 0.0)})  # both broadcast at step 3: 2 m apart
    step(4, {})
    assert bus.counts[keys.rx(5, 1)] == 2  # the plans of steps 0 and 3, not that of step 2
    assert bus.counts[keys.rx(2, 1)] == 3  # every plan on the formation edge
    assert bus.counts[keys.rx(1, 5)] == 1  # 5's plan of step 1 (5 m from where 1's plan placed 1) was not carried
    assert node.status().counters["out_of_range"] == 2
