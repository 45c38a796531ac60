"""Separation from the other agents' held plans (issue 20): the OCP's rows, their margin, the conflict test, braking."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agents import separation as sep
from agents.config import DefenceConfig, OcpConfig, SensingConfig, SeparationConfig, SolverConfig
from agents.ocp import LocalOcp
from agents.reference import Plan
from plant.model import load_airframe

pytestmark = pytest.mark.unit
AF = load_airframe("paper")
N = 25
CFG = SeparationConfig(steps=10, slots=2, penalty=1.0e4)  # above the multipliers of the pulls below


def _plan(sender: int, k: int, positions: np.ndarray, velocity: np.ndarray | None = None) -> Plan:
    states = np.zeros((len(positions), 12))
    states[:, [0, 2, 4]] = positions
    if velocity is not None:
        states[:, [1, 3, 5]] = velocity
    return Plan(sender, 1, k, states, np.repeat(np.eye(3)[None], len(positions), axis=0), len(positions))


def _line(start: np.ndarray, velocity: np.ndarray, n: int, dt: float = 0.2) -> np.ndarray:
    return start + np.arange(n)[:, None] * dt * velocity


def test_the_margin_grows_with_age_and_is_capped_and_counted() -> None:
    young, capped_young = sep.radius(CFG, 0, 0.2, None)
    old, capped_old = sep.radius(CFG, 200, 0.2, None)
    assert young[0] == pytest.approx(CFG.distance_m + CFG.margin_m + CFG.age_growth_mps * 0.2)
    assert np.all(np.diff(young) > 0) and not capped_young
    assert np.allclose(old, CFG.distance_m + CFG.max_margin_m) and capped_old


def test_the_consistency_bound_limits_the_drift() -> None:
    r, capped = sep.radius(CFG, 200, 0.2, 0.01)  # (10) with Δ_j = 1 cm: the age no longer matters
    assert np.allclose(r, CFG.distance_m + CFG.margin_m + 0.01) and not capped


def test_the_measured_tracking_errors_widen_the_margin_past_its_cap_up_to_their_own() -> None:
    r, capped = sep.radius(CFG, 0, 0.2, None, tracking_m=CFG.margin_m)  # what the fixed margin covers already
    assert np.allclose(r, sep.radius(CFG, 0, 0.2, None)[0]) and not capped
    r, capped = sep.radius(CFG, 0, 0.2, None, tracking_m=0.15)
    assert np.allclose(r - sep.radius(CFG, 0, 0.2, None)[0], 0.15 - CFG.margin_m) and not capped
    r, capped = sep.radius(CFG, 0, 0.2, None, tracking_m=1.0)
    assert np.allclose(r - sep.radius(CFG, 0, 0.2, None)[0], CFG.max_tracking_m) and capped


def test_tracking_errors_are_the_largest_in_their_window() -> None:
    errors = sep.TrackingErrors(window_steps=5)
    errors.observe(1, 0, 0.3)
    errors.observe(1, 3, 0.1)
    assert errors.largest(1, 4) == 0.3 and errors.largest(1, 5) == 0.1  # 0.3 (step 0) has left the window
    assert errors.largest(1, 8) == 0.0 and errors.largest(2, 0) == 0.0
    held = _plan(2, 10, _line(np.zeros(3), np.array([1.0, 0.0, 0.0]), 26))
    new = dataclasses.replace(_plan(2, 14, _line(np.array([0.8, 0.3, 0.0]), np.zeros(3), 26)), seq=2)
    errors.observe_plan(held, dataclasses.replace(new, seq=3))  # a plan between them was lost: not j's flight
    assert errors.largest(2, 14) == 0.0
    errors.observe_plan(held, new)
    assert errors.largest(2, 14) == pytest.approx(0.3)  # the held plan predicted (0.8, 0, 0) at step 14
    errors.observe_plan(held, _plan(2, 40, np.full((26, 3), 9.0)))  # past the held plan's genuine part
    errors.observe_plan(None, _plan(2, 15, np.full((26, 3), 9.0)))  # nothing held to compare with
    assert errors.largest(2, 15) == pytest.approx(0.3)


def test_obstacles_are_the_nearest_within_the_radius() -> None:
    own = np.zeros((CFG.steps, 3))
    plans = [_plan(j, 0, np.tile([d, 0.0, 0.0], (30, 1))) for j, d in ((2, 2.0), (3, 1.0), (4, 5.0), (5, 0.6))]
    found = sep.obstacles(CFG, 0, plans, own, 0.2, None)
    assert [o.sender for o in found] == [5, 3]  # 4 is beyond radius_m, 2 lost on slots = 2


def test_the_half_plane_implies_the_ball() -> None:
    rng = np.random.default_rng(1)
    own = rng.normal(size=(CFG.steps, 3))
    obs = [sep.Obstacle(2, rng.normal(size=(CFG.steps, 3)), np.full(CFG.steps, 0.5), False)]
    block = sep.parameters(CFG, own, obs).reshape(CFG.steps, CFG.slots, sep.ROW)
    for _ in range(2000):  # any point that satisfies n·(p − q) ≥ r lies at least r from q
        p = rng.normal(size=3) * 2
        s = rng.integers(CFG.steps)
        n, q, r = block[s, 0, 0:3], block[s, 0, 3:6], block[s, 0, 6]
        if n @ (p - q) >= r:
            assert np.linalg.norm(p - q) >= r - 1e-12
    assert np.all(block[:, 1] == 0)  # the unused slot: the row reads σ ≥ 0


def test_the_normal_tilts_vertically_only_where_the_warm_start_would_collide() -> None:
    cfg = dataclasses.replace(CFG, vertical_tilt=1.0)
    own = np.zeros((CFG.steps, 3))
    q = np.zeros((CFG.steps, 3))
    q[:, 0] = -np.linspace(0.2, 1.1, CFG.steps)  # behind along x: 0.2 m (a collision) to 1.1 m
    obs = [sep.Obstacle(1, q, np.full(CFG.steps, 0.48), False)]
    block = sep.parameters(cfg, own, obs, own_id=3).reshape(CFG.steps, CFG.slots, sep.ROW)
    n = block[:, 0, 0:3]
    colliding = np.linalg.norm(own - q, axis=1) < cfg.distance_m
    assert colliding.any() and not colliding.all()
    np.testing.assert_allclose(n[colliding], np.tile([1, 0, 1] / np.sqrt(2), (colliding.sum(), 1)))  # 3 > 1: up
    np.testing.assert_allclose(n[~colliding], np.tile([1.0, 0, 0], ((~colliding).sum(), 1)))  # the margin: as is
    low = sep.parameters(cfg, own, [dataclasses.replace(obs[0], sender=5)], own_id=3).reshape(block.shape)
    assert np.all(low[colliding, 0, 2] < 0)  # the lower id of the pair escapes downwards
    np.testing.assert_allclose(sep.parameters(CFG, own, obs, own_id=3), sep.parameters(CFG, own, obs))  # 0: off


def test_a_sensed_vehicle_moves_its_held_plan_by_where_it_is_now() -> None:
    cfg = SensingConfig(extrapolate_steps=2)
    plan = _plan(2, 10, _line(np.zeros(3), np.array([1.0, 0.0, 0.0]), 8), np.array([1.0, 0.0, 0.0]))
    sensed = np.zeros(12)
    sensed[[0, 2, 4]] = [0.4 + 0.1, 0.0, 0.3]  # at k = 12 the plan says (0.4, 0, 0): 0.1 ahead, 0.3 up
    sensed[[1, 3, 5]] = [1.0, 0.5, 0.0]  # and drifting sideways at 0.5 m/s
    moved = sep.sensed_plan(cfg, plan, 12, sensed, 0.2, ahead_steps=10)
    assert (moved.sender, moved.seq, moved.k, moved.genuine) == (plan.sender, plan.seq, plan.k, plan.genuine)
    steps = np.arange(12, 23)
    was, now = plan.sample(steps)[0], moved.sample(steps)[0]
    shift = now[:, [0, 2, 4]] - was[:, [0, 2, 4]]
    drift = np.minimum(np.arange(11), 2) * 0.2 * 0.5  # the velocity deviation, carried on for 2 steps
    np.testing.assert_allclose(shift, np.column_stack([np.full(11, 0.1), drift, np.full(11, 0.3)]), atol=1e-12)
    np.testing.assert_allclose(now[:2, 3] - was[:2, 3], 0.5)  # the velocity deviation while carried on
    np.testing.assert_allclose(now[2:, 3], was[2:, 3])
    assert len(moved.states) >= 12 - 10 + 10 + 1  # past the plan's end (8 samples) too
    np.testing.assert_allclose(moved.states[:2], plan.states[:2])  # the steps before k are not touched
    assert sep.sensed_plan(cfg, plan, 9, sensed, 0.2, 10) is plan  # a plan from after k: as it is


def test_own_deviation_moves_the_linearisation_points_by_where_the_vehicle_is_off_its_warm_start() -> None:
    cfg = dataclasses.replace(CFG, own_deviation=True, own_deviation_steps=2)
    own = np.zeros((cfg.steps + 1, 12))
    own[:, [0, 2, 4]] = _line(np.zeros(3), np.array([-1.0, 0.0, 0.0]), cfg.steps + 1)  # the warm start: -x at 1 m/s
    own[:, 1] = -1.0
    state = own[0].copy()
    state[[0, 2, 4]] = [0.06, 0.0, -0.02]  # a gust pushed the vehicle 6 cm back and 2 cm down
    state[1] = -0.4  # and braked it to 0.4 m/s
    moved = sep.deviated(cfg, own, state, 0.2)
    carried = np.minimum(np.arange(1, cfg.steps + 1), 2) * 0.2 * 0.6  # +0.6 m/s carried on for 2 steps
    expected = own[1:, [0, 2, 4]] + np.column_stack([0.06 + carried, np.zeros(cfg.steps), np.full(cfg.steps, -0.02)])
    np.testing.assert_allclose(moved, expected, atol=1e-12)
    np.testing.assert_allclose(sep.deviated(cfg, own, own[0], 0.2), own[1:, [0, 2, 4]])  # on its plan: as is
    # the conflict becomes visible: a plan 0.45 m behind the warm start is 0.45 - 0.06 - 0.24 = 0.15 m away at s = 2
    q = own[1:, [0, 2, 4]] + np.array([0.45, 0.0, -0.02])
    assert np.min(np.linalg.norm(own[1:, [0, 2, 4]] - q, axis=1)) > cfg.distance_m
    assert np.linalg.norm(moved[1] - q[1]) == pytest.approx(0.15)


@pytest.fixture(scope="module")
def ocp() -> LocalOcp:
    solver = SolverConfig(name="sqp-hpipm", max_iter=50, jit=False)
    return LocalOcp(OcpConfig(separation=CFG, solver=solver), AF, 0.2, 2)


def _hover(x: float, z: float = 5.0) -> np.ndarray:
    ref = np.zeros((N + 1, 12))
    ref[:, 0], ref[:, 4] = x, z
    return ref


def _solve(ocp: LocalOcp, x0: np.ndarray, ref: np.ndarray, others: list[Plan]):
    guess = ocp.initial_guess(x0)
    own = guess[0][1:CFG.steps + 1][:, [0, 2, 4]]
    obs = sep.obstacles(CFG, 0, others, own, 0.2, None)
    block = sep.parameters(CFG, own, obs)
    sol = ocp.solve(x0, ref, np.zeros((N + 1, 3)), np.zeros(N + 1), guess, separation=block)
    return sol, block, obs


def test_without_obstacles_the_rows_change_nothing(ocp: LocalOcp) -> None:
    plain = LocalOcp(OcpConfig(solver=dataclasses.replace(ocp.cfg.solver)), AF, 0.2, 2)
    x0, ref = _hover(0.0)[0], _hover(1.0)
    a, _, _ = _solve(ocp, x0, ref, [])
    b = plain.solve(x0, ref, np.zeros((N + 1, 3)), np.zeros(N + 1), plain.initial_guess(x0))
    assert a.success and b.success
    np.testing.assert_allclose(a.states, b.states, atol=1e-5)
    assert np.all(a.separation_slacks <= 1e-6)


def test_the_plan_keeps_clear_of_a_held_plan_in_its_way(ocp: LocalOcp) -> None:
    # the reference is 1 m along x; another agent hovers half way: without the rows the plan runs through it
    x0, ref = _hover(0.0)[0], _hover(1.0)
    other = _plan(2, 0, np.tile([0.5, 0.0, 5.0], (40, 1)))
    sol, block, obs = _solve(ocp, x0, ref, [other])
    assert sol.success and len(obs) == 1
    d = np.linalg.norm(sol.states[1:CFG.steps + 1][:, [0, 2, 4]] - obs[0].positions, axis=1)
    assert np.all(d >= obs[0].radius_m - 1e-3)
    rep = sep.report(CFG, block, sol.states[1:CFG.steps + 1][:, [0, 2, 4]], sol.separation_slacks, obs, 1e-4)
    assert rep.rows == CFG.steps and rep.slack_m == 0.0


def test_a_penalty_below_the_pull_relaxes_the_rows_and_says_so() -> None:
    # the exact penalty is exact only above the rows' multipliers: at 100 per m the pull of the reference wins
    weak = dataclasses.replace(CFG, penalty=100.0)
    solver = SolverConfig(name="sqp-hpipm", max_iter=50, jit=False)
    ocp = LocalOcp(OcpConfig(separation=weak, solver=solver), AF, 0.2, 2)
    x0, other = _hover(0.0)[0], _plan(2, 0, np.tile([0.5, 0.0, 5.0], (40, 1)))
    sol, block, obs = _solve(ocp, x0, _hover(1.0), [other])
    rep = sep.report(weak, block, sol.states[1:CFG.steps + 1][:, [0, 2, 4]], sol.separation_slacks, obs, 1e-4)
    assert sol.success and rep.slack_m > 0.05


def test_an_infeasible_separation_uses_the_counted_slack(ocp: LocalOcp) -> None:
    # the other agent's plan sits on the own start: no plan can be 0.44 m away at the first stage
    x0 = _hover(0.0)[0]
    other = _plan(2, 0, np.tile([0.05, 0.0, 5.0], (40, 1)))
    sol, block, obs = _solve(ocp, x0, _hover(0.0), [other])
    assert sol.success
    rep = sep.report(CFG, block, sol.states[1:CFG.steps + 1][:, [0, 2, 4]], sol.separation_slacks, obs, 1e-4)
    assert rep.slack_m > 0 and rep.active > 0


@pytest.mark.parametrize("yields", [False, True])
def test_a_solve_the_rows_and_the_consistency_constraint_cannot_share_is_solved_without_it(yields: bool) -> None:
    """Follower 4's solve at 9.4 s of an edmpc-safe flight on PX4 (tests/data, captured 2026-12-24): with the
    separation rows and (10) neither the SQP (150 iterations) nor IPOPT converged and the agent flew its shifted
    plan; without (10) the same instance converges (SeparationConfig.consistency_yields, docs/px4.md)."""
    data = np.load(Path(__file__).parent / "data" / "px4-separation-against-consistency.npz")
    cfg = resolve(load_scenario("paper", controller="edmpc-safe", plant="px4")).agents[3].ocp
    assert cfg.separation is not None and cfg.separation.consistency_yields  # the preset's default
    cfg = dataclasses.replace(cfg, separation=dataclasses.replace(cfg.separation, consistency_yields=yields),
                              solver=dataclasses.replace(cfg.solver, fallback="none"))  # the rung, not IPOPT
    sol = LocalOcp(cfg, AF, 0.2, 2).solve(data["x0"], data["reference"], data["previous_positions"],
                                         data["consistency_mask"], (data["guess_states"], data["guess_thrusts"]),
                                         data["disturbance"], data["separation"])
    if not yields:
        assert not sol.success and not sol.fallback and sol.status == "Maximum_Iterations_Exceeded"
        return
    assert sol.success and sol.fallback  # counted by the node as solver_fallbacks
    assert sol.status == "Maximum_Iterations_Exceeded -> without (10): Solve_Succeeded"
    assert sol.consistency_slack == 0.0 and np.all(np.isfinite(sol.states))


def test_a_conflict_is_the_closest_predicted_approach_below_the_distance() -> None:
    cfg = DefenceConfig(distance_m=0.4, lookahead_steps=10)
    own = _line(np.zeros(3), np.array([1.0, 0, 0]), 12)
    head_on = _plan(3, 0, _line(np.array([2.4, 0, 0]), np.array([-1.0, 0, 0]), 30), np.array([-1.0, 0, 0]))
    clear = _plan(4, 0, _line(np.array([0, 2.0, 0]), np.array([1.0, 0, 0]), 30))
    c = sep.predicted_conflict(cfg, 0, own, [clear, head_on])
    assert c is not None and c.sender == 3 and c.step == 6 and c.distance_m == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(c.position, [2.4, 0, 0])  # where it is now: the braking law flies away from it
    np.testing.assert_allclose(c.velocity, [-1.0, 0, 0])
    assert sep.predicted_conflict(cfg, 0, own, [clear]) is None
    assert sep.predicted_conflict(dataclasses.replace(cfg, lookahead_steps=3), 0, own, [head_on]) is None


def test_braking_opposes_the_velocity_and_points_away() -> None:
    cfg = DefenceConfig(brake_gain=2.0, away_accel_mps2=1.0, max_accel_mps2=100.0)
    state = np.zeros(12)
    state[1] = 1.0  # 1 m/s along x, towards the other agent at x = 0.3
    c = sep.Conflict(3, 5, 0.3, np.array([0.3, 0.0, 0.0]))
    np.testing.assert_allclose(sep.braking_acceleration(cfg, state, c), [-3.0, 0.0, 0.0])
    capped = sep.braking_acceleration(dataclasses.replace(cfg, max_accel_mps2=1.5), state, c)
    assert np.linalg.norm(capped) == pytest.approx(1.5)


# --- the preset, the safety graph and the closed loop ---------------------------------------------------------

from common.config import ConfigError  # noqa: E402
from orchestrator.scenarios import load_scenario, resolve  # noqa: E402


def test_edmpc_safe_switches_on_every_part_and_the_other_presets_none() -> None:
    r = resolve(load_scenario("paper", controller="edmpc-safe"))
    leader = r.agents[0]
    assert leader.safety_in == (2, 3, 4, 5)  # the leader hears its followers
    a4 = r.agents[3]  # 2 -> 4 is a formation edge, 4 -> 2 a safety link
    assert a4.safety_in == (1, 3, 5) and a4.safety_out == (1, 2, 3, 5)
    assert leader.ocp.separation is not None and leader.ocp.separation.distance_m == 0.4
    assert leader.defence is not None and leader.defence.conflict_trigger and leader.defence.braking
    assert leader.neighbour_consistency_m == 3.58
    assert leader.sensing is None and leader.ocp.separation.vertical_tilt == 0.0  # those are edmpc-sensed's
    sensed = resolve(load_scenario("paper", controller="edmpc-sensed")).agents[0]
    assert sensed.sensing is not None and sensed.ocp.separation is not None
    assert sensed.ocp.separation.vertical_tilt == 1.0 and sensed.safety_in == leader.safety_in
    assert sensed.ocp.separation.own_deviation and not leader.ocp.separation.own_deviation
    assert dataclasses.replace(sensed, sensing=None, ocp=leader.ocp, controller="edmpc-safe") == leader  # the rest
    links = {(link.src, link.dst) for link in r.network.links}
    assert len(links) == 20 and set(r.info.links) == links  # listed and recorded like the formation links
    for name in ("edmpc", "dmpc", "decoupled", "edmpc-measured"):
        other = resolve(load_scenario("paper", controller=name))
        assert len(other.network.links) == 4 and other.info.links == other.scenario.topology.edges
        assert all(a.safety_in == () and a.ocp.separation is None and a.defence is None and a.sensing is None
                   for a in other.agents)


def test_each_part_is_its_own_switch_and_a_scenario_can_name_the_safety_links() -> None:
    sets = ("controllers.edmpc-safe.braking=false", "controllers.edmpc-safe.separation=false",
            'safety.graph="edges"', "safety.edges=[[4, 5], [5, 4]]",
            'network.links=[{src = 4, dst = 5, profile = "constant:tau=2"}]')
    r = resolve(load_scenario("paper", sets, controller="edmpc-safe"))
    a4 = r.agents[3]
    assert a4.safety_in == (5,) and a4.ocp.separation is None
    assert a4.defence is not None and a4.defence.conflict_trigger and not a4.defence.braking
    profiles = {(link.src, link.dst): link.profile for link in r.network.links}
    assert profiles[(4, 5)] == "constant:tau=2" and profiles[(5, 4)] == "uniform:min=1,max=4"


@pytest.mark.parametrize("assignment, field", [
    ("safety.edges=[[4, 9]]", "safety.edges.0"),
    ("safety.edges=[[4, 4]]", "safety.edges.0"),
    ("safety.separation.steps=25", "safety.separation.steps"),
    ("safety.separation.max_margin_m=0.01", "safety.separation.max_margin_m"),
    ("safety.defence.lookahead_steps=0", "safety.defence.lookahead_steps"),
    ("safety.separation.vertical_tilt=-1.0", "safety.separation.vertical_tilt"),
    ("safety.sensing.radius_m=0", "safety.sensing.radius_m"),
    ("controllers.edmpc-safe.vertical_tilt=-1.0", "controllers.edmpc-safe.vertical_tilt"),
    ("safety.sensing.extrapolate_steps=-1", "safety.sensing.extrapolate_steps"),
    ("safety.separation.own_deviation_steps=-1", "safety.separation.own_deviation_steps"),
    ("safety.range_m=-1.0", "safety.range_m"),
    ("controllers.edmpc-safe.own_deviation=2", "controllers.edmpc-safe.own_deviation"),
])
def test_bad_safety_values_name_the_field(assignment: str, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve(load_scenario("paper", (assignment,), controller="edmpc-safe"))
    assert exc.value.field == field, str(exc.value)


@pytest.mark.closed_loop
def test_the_fly_in_keeps_clear_with_edmpc_safe_and_not_without() -> None:
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics

    def run(controller: str) -> dict:
        sc = load_scenario("paper", ("separation_from_s=0",), controller=controller, duration_s=8.0)
        return compute_metrics(run_in_memory(resolve(sc)))

    without, safe = run("edmpc-measured"), run("edmpc-safe")
    assert without["near_misses"] > 0  # the fly-in of Table 2's starts comes within 0.4 m
    assert safe["near_misses"] == 0 and safe["min_separation_m"] >= 0.4
    c = safe["safety"]["constraint"]
    assert c["solves"] > 0 and c["active_rows"] > 0


@pytest.mark.closed_loop
def test_sensing_and_the_vertical_escape_keep_the_gust_further_apart_than_either_alone() -> None:
    """edmpc-sensed on paper-gust to 33 s (the gust on the leader at 30-31 s; docs/safety.md has the whole runs):
    without sensing follower 3 learns of the gust one delay late; sensing alone escapes sideways, behind the
    attitude's turn; with both, the closest approach is past 0.3 m and the formation within 0.8 m. With the
    leader's rows also linearised where the gust has pushed it (``own_deviation``, the preset's default), the
    leader dives clear at once: no near miss, and the followers, one delay behind its dive, pay in distance."""
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics

    def run(*sets: str) -> dict:
        sc = load_scenario("paper-gust", sets, controller="edmpc-sensed", duration_s=33.0)
        return compute_metrics(run_in_memory(resolve(sc)))

    at_plan = "controllers.edmpc-sensed.own_deviation=false"
    deviated = run()
    both = run(at_plan)
    unsensed = run(at_plan, "controllers.edmpc-sensed.sensing=false")
    untilted = run(at_plan, "controllers.edmpc-sensed.vertical_tilt=0")
    figures = [(m["min_separation_m"], m["near_misses"], m["formation"]["distance_error_max_m"])
               for m in (deviated, both, unsensed, untilted)]
    assert deviated["near_misses"] == 0 and deviated["min_separation_m"] >= 0.4, figures
    assert deviated["formation"]["distance_error_max_m"] < 1.5, figures  # its price (1.20 m at 60 s, docs/safety.md)
    assert both["min_separation_m"] > 0.3 and both["near_misses"] > 0, figures
    assert both["formation"]["distance_error_max_m"] <= 0.8, figures
    assert unsensed["min_separation_m"] < 0.25 and untilted["formation"]["distance_error_max_m"] > 1.0, figures


@pytest.mark.closed_loop
def test_the_safety_command_writes_the_table_from_the_runs_metrics(tmp_path) -> None:
    import argparse
    import json

    from orchestrator.experiments import safety

    parser = argparse.ArgumentParser()
    safety.add_arguments(parser)
    ns = parser.parse_args(["--scenarios", "crossing", "--controllers", "edmpc-measured,edmpc-safe", "--set",
                            "duration_s=6.0", "--stress", "--stress-controllers", "edmpc-safe", "--max-delay", "8",
                            "--loss", "0.3", "--seeds", "1", "--out", str(tmp_path)])
    assert safety.run(ns) == 0
    body = json.loads((tmp_path / "safety.json").read_text())
    rows = {r["controller"]: r for r in body["table"]}
    assert rows["edmpc-measured"]["near_misses"] > 0 and rows["edmpc-safe"]["near_misses"] == 0
    assert rows["edmpc-safe"]["link_messages"] > 2 * rows["edmpc-measured"]["link_messages"]  # the safety links
    assert [(g["tau_bar"], g["loss"], g["seed"]) for g in body["stress"]] == [(8, 0.3, 0)]
    text = (tmp_path / "safety.md").read_text()
    assert "| crossing | edmpc-safe |" in text and "Stress, edmpc-safe:" in text
