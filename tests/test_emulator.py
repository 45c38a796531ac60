"""The network node in lockstep: it closes step k from the controls of step k − 1 of every agent on a link and the
plans they name (SPEC section 4), on an in-memory bus."""

from __future__ import annotations

import numpy as np
import pytest

from network import wire
from network.bus import InMemoryBus, KeySpace
from network.emulator import NetworkNode
from orchestrator.scenario import load_scenario, resolve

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


def test_a_step_closes_once_every_agent_on_a_link_and_every_named_plan_is_in(net) -> None:
    bus, keys, node, closed = net
    assert node.senders == [1, 2, 3] and node.stepping == [1, 2, 3, 4, 5]  # the paper's tree: 4, 5 only receive
    bus.publish(keys.ctrl(1), _control(1, 0, plan_seq=1))  # 1 broadcast plan 1 at step 0 ...
    for agent in (2, 3, 4):
        bus.publish(keys.ctrl(agent), _control(agent, 0))
    bus.pump()
    # 5 has not stepped 0: a plan due at step 1 must not reach a receiver that could still use it at step 0
    assert closed == []
    bus.publish(keys.ctrl(5), _control(5, 0))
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
        for agent in node.stepping:
            bus.publish(keys.ctrl(agent), _control(agent, k))
        bus.pump()
    assert [m.k for m in closed] == list(range(1, steps))  # the last step's controls close nothing
    for agent in node.stepping:  # a restarted agent's repeat of an old step
        bus.publish(keys.ctrl(agent), _control(agent, 3))
    bus.pump()
    assert len(closed) == steps - 1 and node.status().counters["rejected"] == 0
