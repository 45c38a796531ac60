"""The agent (Algorithm 1): start-up rule, first plan, open loop between triggers, solver-failure fallback."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents.agent import Agent, plan_from_message
from agents.ocp import OcpSolution
from orchestrator.scenario import load_scenario, resolve

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def configs():  # noqa: ANN201
    return {c: resolve(load_scenario("paper", controller=c)).agents for c in ("edmpc", "dmpc", "decoupled")}


def test_follower_holds_until_the_first_plan_then_triggers(configs) -> None:  # noqa: ANN001
    leader, follower = Agent(configs["edmpc"][0]), Agent(configs["edmpc"][1])
    out = follower.step(0, np.array(follower.cfg.initial_state))
    assert not out.control.triggered and out.plan is None
    np.testing.assert_allclose(out.control.thrust, follower.hover)
    lead = leader.step(0, np.array(leader.cfg.initial_state))
    assert lead.control.reason == "initial" and lead.plan is not None
    assert lead.plan.states.shape == (25 + 1 + leader.cfg.broadcast.pad_steps, 12)
    follower.receive(plan_from_message(lead.plan))
    out = follower.step(2, np.array(follower.cfg.initial_state))
    assert out.control.reason == "first_plan" and out.plan is not None
    assert out.control.plan_age_max == 2
    # the follower relays the leader's frame, sampled at the same absolute steps
    np.testing.assert_allclose(out.plan.frames[0], lead.plan.frames[2])


def test_between_triggers_the_stored_plan_runs_open_loop(configs) -> None:  # noqa: ANN001
    leader = Agent(configs["edmpc"][0])
    x = np.array(leader.cfg.initial_state)
    first = leader.step(0, x)
    stored = leader._plan
    assert stored is not None
    out = leader.step(1, stored.states[1])  # exactly on the prediction: no trigger
    assert not out.control.triggered
    np.testing.assert_allclose(out.control.thrust, stored.thrusts[1])
    assert first.plan is not None


def test_solver_failure_runs_the_shifted_plan_and_is_counted(configs, monkeypatch) -> None:  # noqa: ANN001
    leader = Agent(configs["dmpc"][0])
    leader.step(0, np.array(leader.cfg.initial_state))
    stored = leader._plan
    assert stored is not None

    def fail(*_args: object, **_kw: object) -> OcpSolution:
        return OcpSolution(False, np.full((26, 12), np.nan), np.full((25, 4), np.nan), 3, 1.0,
                           "Restoration_Failed", 0.0, False)

    monkeypatch.setattr(leader.ocp, "solve", fail)
    out = leader.step(1, stored.states[1])
    assert out.control.triggered and out.control.solver_failed and out.plan is None
    assert leader.solver_failures == 1
    np.testing.assert_allclose(out.control.thrust, stored.thrusts[1])  # (11): the shifted previous plan
    assert np.all(np.isfinite(out.control.thrust))


def test_decoupled_control_neither_waits_nor_broadcasts(configs) -> None:  # noqa: ANN001
    follower = Agent(configs["decoupled"][1])
    out = follower.step(0, np.array(follower.cfg.initial_state))
    assert out.control.reason == "initial" and out.plan is None


def test_dmpc_has_no_consistency_constraint(configs) -> None:  # noqa: ANN001
    agent = Agent(dataclasses.replace(configs["dmpc"][0]))
    agent.step(0, np.array(agent.cfg.initial_state))
    _, mask = agent._consistency(np.arange(1, 27))
    assert not mask.any()
    edmpc = Agent(configs["edmpc"][0])
    edmpc.step(0, np.array(edmpc.cfg.initial_state))
    _, mask = edmpc._consistency(np.arange(1, 27))
    # overlap: the plan of step 0 is genuine up to step 25; step 26 is its held padding
    assert mask[0] == 0 and mask[1:25].all() and mask[25] == 0
