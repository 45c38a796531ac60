"""The agent (Algorithm 1): start-up rule, first plan, open loop between triggers, solver-failure fallback."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents import separation as sep
from agents.agent import Agent
from agents.ocp import LocalOcp, OcpSolution
from agents.reference import Plan
from orchestrator.scenarios import load_scenario, resolve
from plant.model import RATES

pytestmark = pytest.mark.unit


def _sent(sender: int, seq: int, k: int, out) -> Plan:  # noqa: ANN001
    """The broadcast of ``out`` as its receivers hold it (the node numbers it ``seq``)."""
    b = out.broadcast
    return Plan(sender, seq, k, b.states, b.frames, b.genuine)


@pytest.fixture(scope="module")
def configs():  # noqa: ANN201
    return {c: resolve(load_scenario("paper", controller=c)).agents
            for c in ("edmpc", "dmpc", "decoupled", "edmpc-measured")}


def test_follower_holds_until_the_first_plan_then_triggers(configs) -> None:  # noqa: ANN001
    leader, follower = Agent(configs["edmpc"][0]), Agent(configs["edmpc"][1])
    out = follower.step(0, np.array(follower.cfg.initial_state))
    assert out.account.reason is None and out.broadcast is None
    np.testing.assert_allclose(out.thrust, follower.hover)
    lead = leader.step(0, np.array(leader.cfg.initial_state))
    assert lead.account.reason == "initial" and lead.broadcast is not None
    assert lead.broadcast.states.shape == (25 + 1 + leader.cfg.broadcast.pad_steps, 12)
    follower.receive(_sent(1, 1, 0, lead))
    out = follower.step(2, np.array(follower.cfg.initial_state))
    assert out.account.reason == "first_plan" and out.broadcast is not None
    assert out.account.plan_age_max == 2
    # the follower relays the leader's frame, sampled at the same absolute steps
    np.testing.assert_allclose(out.broadcast.frames[0], lead.broadcast.frames[2])


def test_between_triggers_the_stored_plan_runs_open_loop(configs) -> None:  # noqa: ANN001
    leader = Agent(configs["edmpc"][0])
    x = np.array(leader.cfg.initial_state)
    first = leader.step(0, x)
    stored = leader._plan
    assert stored is not None
    out = leader.step(1, stored.states[1])  # exactly on the prediction: no trigger
    assert out.account.reason is None
    np.testing.assert_allclose(out.thrust, stored.thrusts[1])
    assert first.broadcast is not None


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
    assert out.account.reason is not None and out.account.solver_failed and out.broadcast is None
    np.testing.assert_allclose(out.thrust, stored.thrusts[1])  # (11): the shifted previous plan
    assert np.all(np.isfinite(out.thrust))


def test_a_solve_past_its_budget_runs_the_shifted_plan_and_is_not_a_failure(configs) -> None:  # noqa: ANN001
    cfg = configs["dmpc"][0]
    leader = Agent(cfg)
    leader.step(0, np.array(cfg.initial_state))
    stored = leader._plan
    assert stored is not None
    budgeted = dataclasses.replace(cfg.ocp, solver=dataclasses.replace(cfg.ocp.solver, budget_s=1e-9))
    leader.ocp = LocalOcp(budgeted, cfg.airframe, cfg.dt_s, cfg.rk4_substeps)  # the same OCP, a budget too short
    out = leader.step(1, stored.states[1] + 0.3)  # off the plan: it triggers
    assert out.account.reason is not None and out.account.over_budget and not out.account.solver_failed
    np.testing.assert_allclose(out.thrust, stored.thrusts[1])  # (11): the shifted previous plan
    assert out.broadcast is None


def test_realtime_runs_give_the_solves_a_budget_and_lockstep_runs_none() -> None:
    realtime = resolve(load_scenario("paper", ["clock=\"realtime\"", "realtime.factor=0.5"]))
    assert {a.ocp.solver.budget_s for a in realtime.agents} == {0.2 / 0.5}  # the plant's wall-clock step
    own = resolve(load_scenario("paper", ["clock=\"realtime\"", "ocp.solver.budget_s=0.05"]))
    assert {a.ocp.solver.budget_s for a in own.agents} == {0.05}
    lockstep = resolve(load_scenario("paper", ["ocp.solver.budget_s=0.05"]))
    assert {a.ocp.solver.budget_s for a in lockstep.agents} == {None}


def test_decoupled_control_neither_waits_nor_broadcasts(configs) -> None:  # noqa: ANN001
    follower = Agent(configs["decoupled"][1])
    out = follower.step(0, np.array(follower.cfg.initial_state))
    assert out.account.reason == "initial" and out.broadcast is None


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


def _calm(agent: Agent) -> None:
    """Ten seconds of calm flight as the measured level sees them: one-step errors of 1.6 mm."""
    for _ in range(50):
        agent.trigger.observe(0.0016)


def test_measured_agent_fires_on_a_push_and_plans_against_it(configs) -> None:  # noqa: ANN001
    leader = Agent(configs["edmpc-measured"][0])
    leader.step(0, np.array(leader.cfg.initial_state))
    stored = leader._plan
    assert stored is not None
    _calm(leader)
    on_plan = leader.step(1, stored.states[1])  # the nominal model's step: no one-step error, no trigger
    assert on_plan.account.reason is None
    pushed = stored.states[2].copy()
    pushed[1] += 0.6  # one step of 3 m/s² along x
    out = leader.step(2, pushed)
    assert out.account.reason == "deviation" and out.broadcast is not None
    # the plan carries the push it met over ocp.disturbance_steps: it predicts moving on with it
    assert leader._plan.states[1, 1] > pushed[1] + 0.3  # type: ignore[union-attr]


def test_with_an_autopilot_flying_the_plan_the_one_step_error_is_taken_against_the_plan(configs) -> None:  # noqa: ANN001
    """PX4 flies the plan's states, not the MPC's thrusts: a vehicle that keeps to the plan's positions and
    velocities with its own attitude (PX4's loop is faster than the model's) met no disturbance. The nominal
    model counts that attitude as one (it would have pushed the vehicle sideways), the plan-based error does not;
    a push off the plan counts under both."""
    cfg = configs["edmpc-measured"][0]
    assert not cfg.flown_by_autopilot
    px4 = resolve(dataclasses.replace(load_scenario("paper", controller="edmpc-measured"), plant="px4")).agents[0]
    assert px4.flown_by_autopilot
    errors = {}
    for flown in (False, True):
        agent = Agent(dataclasses.replace(cfg, flown_by_autopilot=flown))
        agent.step(0, np.array(cfg.initial_state))
        plan = agent._plan
        assert plan is not None
        tilted = [plan.states[j].copy() for j in (1, 2, 3)]
        for x in tilted:
            x[6] += 0.1  # roll 0.1 rad off the plan's, held: the positions and velocities are the plan's
        agent.step(1, tilted[0])
        held = float(np.linalg.norm(agent._one_step_error(2, tilted[1])))
        agent.step(2, tilted[1])
        pushed = tilted[2].copy()
        pushed[1] += 0.6  # one step of 3 m/s² along x
        errors[flown] = held, float(np.linalg.norm(agent._one_step_error(3, pushed)))
    assert errors[False][0] > 0.1 and errors[True][0] < 1e-9, errors  # g tan(0.1) Δt: about 0.2 m/s
    assert errors[True][1] == pytest.approx(0.6) and errors[False][1] > 0.3, errors


def test_on_px4_the_ocp_starts_from_the_plans_rates_and_the_measured_angles(configs) -> None:  # noqa: ANN001
    """px4.ocp_rates = "plan" (the px4 plant's default): the OCP's initial state keeps the measured position,
    velocity and angles but takes the angular rates the plan in force predicts; "measured", and the sim plant,
    start from the measured state whole. A first solve (no plan yet) starts from the measured state."""
    from agents.ocp import recording_instances

    sc = dataclasses.replace(load_scenario("paper", controller="dmpc"), plant="px4")
    assert resolve(sc).agents[0].initial_rates == "plan"
    assert configs["dmpc"][0].initial_rates == "measured"
    measured = resolve(dataclasses.replace(sc, px4=dataclasses.replace(sc.px4, ocp_rates="measured"))).agents[0]
    assert measured.initial_rates == "measured"
    starts = {}
    for rates in ("plan", "measured"):
        agent = Agent(dataclasses.replace(configs["dmpc"][0], initial_rates=rates))
        x = np.array(agent.cfg.initial_state)
        x[list(RATES)] = 0.3  # PX4 turning fast: the first solve starts from it
        with recording_instances() as log:
            agent.step(0, x)
            plan = agent._plan
            assert plan is not None
            swung = plan.states[1].copy()
            swung[[0, 1, 6, 7, 8, 9, 11]] += [0.05, 0.2, 0.1, 0.8, -0.1, -0.8, 0.5]  # off the plan, rates too
            agent.step(1, swung)
        np.testing.assert_array_equal(log[0].x0, x)
        starts[rates] = log[1].x0, plan.states[1]
    x0, believed = starts["plan"]
    rest = [i for i in range(len(x0)) if i not in RATES]
    np.testing.assert_array_equal(x0[list(RATES)], believed[list(RATES)])
    np.testing.assert_array_equal(x0[rest], swung[rest])
    np.testing.assert_array_equal(starts["measured"][0], swung)


def test_follower_reacts_to_a_neighbour_plan_that_moves_its_reference(configs) -> None:  # noqa: ANN001
    leader, follower = Agent(configs["edmpc-measured"][0]), Agent(configs["edmpc-measured"][1])
    lead = leader.step(0, np.array(leader.cfg.initial_state))
    assert lead.broadcast is not None
    follower.receive(_sent(1, 1, 0, lead))
    follower.step(1, np.array(follower.cfg.initial_state))
    stored = follower._plan
    assert stored is not None
    _calm(follower)
    same = _sent(1, 2, 0, lead)
    follower.receive(same)  # newer, but it moves nothing
    assert follower.step(2, stored.states[1]).account.reason is None
    moved = lead.broadcast.states.copy()
    moved[:, 0] += 0.5  # the leader's new plan is half a metre further along x
    follower.receive(dataclasses.replace(_sent(1, 3, 0, lead), states=moved))
    assert follower.step(3, stored.states[2]).account.reason == "neighbour"


def _in_the_way(agent: Agent, sender: int, k: int) -> Plan:
    """A held plan of ``sender`` that sits 0.1 m from the agent's stored plan at every step."""
    states = agent._plan.ahead(k).copy()  # type: ignore[union-attr]
    states[:, 0] += 0.1
    return Plan(sender, 1, k, states, np.repeat(np.eye(3)[None], len(states), axis=0), len(states))


@pytest.mark.parametrize("solve_fails", [False, True])
def test_a_conflict_triggers_at_once_and_brakes_only_after_a_failed_solve(configs, monkeypatch,  # noqa: ANN001
                                                                          solve_fails: bool) -> None:
    cfg = resolve(load_scenario("paper", controller="edmpc-safe")).agents[0]
    leader = Agent(cfg)
    leader.step(0, np.array(cfg.initial_state))
    stored = leader._plan
    assert stored is not None and cfg.defence is not None and cfg.defence.defer_to_separation
    leader.receive(_in_the_way(leader, 2, 1))  # follower 2 via the safety graph: the leader hears it
    if solve_fails:
        def fail(*_args: object, **_kw: object) -> OcpSolution:
            return OcpSolution(False, np.full((26, 12), np.nan), np.full((25, 4), np.nan), 3, 1.0, "failed", 0.0,
                               False)

        monkeypatch.setattr(leader.ocp, "solve", fail)
    out = leader.step(1, stored.states[1])  # on its prediction: only the conflict fires
    assert out.account.reason == "conflict" and out.account.conflict_m >= 0
    if solve_fails:  # the stored plan still runs into follower 2: the braking law flies, not the plan
        assert out.account.mode == "braking"
        assert not np.allclose(out.thrust, stored.thrusts[1])
        # and the prediction an autopilot flies is the manoeuvre, from the state on, clear of follower 2's plan
        path = out.prediction
        assert path is not None and len(path) == cfg.defence.lookahead_steps + 1
        assert np.allclose(path[0], stored.states[1])
        other = _in_the_way(leader, 2, 1).states[: len(path), [0, 2, 4]]
        gap = np.linalg.norm(path[:, [0, 2, 4]] - other, axis=1)
        assert gap[0] == pytest.approx(0.1) and gap[-1] > cfg.defence.distance_m, gap
    else:  # a successful solve with the separation rows is trusted (defer_to_separation)
        assert out.account.mode == "path" and out.account.separation_rows > 0


@pytest.mark.parametrize("window", [25, 0])
def test_the_separation_margin_grows_by_the_tracking_errors_measured(window: int) -> None:
    cfg = resolve(load_scenario("paper", (f"safety.separation.tracking_window_steps={window}",),
                                controller="edmpc-safe")).agents[0]
    sc = cfg.ocp.separation
    assert sc is not None
    leader = Agent(cfg)
    leader.step(0, np.array(cfg.initial_state))
    stored = leader._plan
    assert stored is not None
    held = _in_the_way(leader, 2, 1)
    leader.receive(held)
    off = held.states[2:].copy()
    off[:, 2] += 0.1  # follower 2's next plan starts 0.1 m (along y) from where its plan held put it
    leader.receive(dataclasses.replace(held, seq=2, k=3, states=off))
    state = stored.states[3].copy()
    state[4] += 0.03  # and the leader is 3 cm above its own plan
    leader.step(3, state)
    _, obs = leader._separation(3, state, stored.shifted(3))
    base = sep.radius(sc, 0, cfg.dt_s, cfg.neighbour_consistency_m)[0]
    assert [o.sender for o in obs] == [2]
    # beyond what the fixed margin covers; with no window, no tracking term
    assert np.allclose(obs[0].radius_m - base, 0.13 - sc.margin_m if window else 0.0)
