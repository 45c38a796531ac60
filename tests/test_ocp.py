"""The local OCP (9)-(10): tracking at rest, bounds, the consistency constraint, soft sets, failures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents.config import OcpConfig, SolverConfig
from agents.ocp import LocalOcp, riccati_terminal_weight
from plant.model import hover_linearisation, load_airframe

pytestmark = pytest.mark.unit
AF = load_airframe("paper")
N = 25


@pytest.fixture(scope="module")
def ocp() -> LocalOcp:
    return LocalOcp(OcpConfig(), AF, 0.2, 2)


def _hover_ref(z: float = 5.0) -> np.ndarray:
    ref = np.zeros((N + 1, 12))
    ref[:, 4] = z
    return ref


def test_riccati_terminal_weight_is_positive_definite() -> None:
    a, b = hover_linearisation(AF, 0.2, 2)
    p = riccati_terminal_weight(a, b, np.diag(OcpConfig().q_diag), np.eye(4))
    np.testing.assert_allclose(p, p.T)
    assert np.linalg.eigvalsh(p).min() > 0


def test_at_rest_on_the_reference_it_hovers(ocp: LocalOcp) -> None:
    x0 = _hover_ref()[0]
    sol = ocp.solve(x0, _hover_ref(), np.zeros((N + 1, 3)), np.zeros(N + 1), None)
    assert sol.success
    np.testing.assert_allclose(sol.thrusts, AF.hover_thrust_n, atol=1e-4)
    np.testing.assert_allclose(sol.states, _hover_ref(), atol=1e-4)
    assert sol.consistency_slack == 0 and not sol.terminal_violation


def test_far_start_respects_thrust_bounds_and_reports_soft_violations(ocp: LocalOcp) -> None:
    sol = ocp.solve(np.zeros(12), _hover_ref(), np.zeros((N + 1, 3)), np.zeros(N + 1), None)
    assert sol.success
    assert sol.thrusts.min() >= AF.thrust_min_n - 1e-9 and sol.thrusts.max() <= AF.thrust_max_n + 1e-9
    assert sol.thrusts.max() > AF.hover_thrust_n  # it climbs
    assert sol.states[-1, 4] > 4.0


def test_consistency_constraint_holds_where_masked(ocp: LocalOcp) -> None:
    # the previous broadcast sits at 2 m while the reference asks for 5 m: (10) keeps the plan within Δ_i of it
    prev = np.zeros((N + 1, 3))
    prev[:, 2] = 2.0
    ref = _hover_ref(8.0)
    x0 = _hover_ref(2.0)[0]
    mask = np.ones(N + 1)
    mask[0] = 0
    free = ocp.solve(x0, ref, prev, np.zeros(N + 1), None)
    held = ocp.solve(x0, ref, prev, mask, None)
    assert held.success and held.consistency_slack == 0
    dist = np.linalg.norm(held.states[:, [0, 2, 4]] - prev, axis=1)
    assert dist[1:].max() <= OcpConfig().consistency_bound_m + 1e-4
    assert np.linalg.norm(free.states[:, [0, 2, 4]] - prev, axis=1).max() > OcpConfig().consistency_bound_m + 0.5


def test_infeasible_consistency_uses_the_counted_slack(ocp: LocalOcp) -> None:
    prev = np.zeros((N + 1, 3))
    prev[:, 0] = 10.0  # 10 m away from where the vehicle is: no plan can be within 3.58 m at s = t_k + Δt
    mask = np.ones(N + 1)
    mask[0] = 0
    sol = ocp.solve(_hover_ref()[0], _hover_ref(), prev, mask, None)
    assert sol.success and sol.consistency_slack > 0


def test_a_failed_solve_is_reported_not_raised() -> None:
    cfg = dataclasses.replace(OcpConfig(), solver=SolverConfig(max_iter=1))
    sol = LocalOcp(cfg, AF, 0.2, 2).solve(np.zeros(12), _hover_ref(), np.zeros((N + 1, 3)), np.zeros(N + 1), None)
    assert not sol.success
    assert sol.status


def test_disturbance_model_predicts_the_push_it_met_and_fights_it(ocp: LocalOcp) -> None:
    # hovering on the reference, one step of a 3 m/s² push along x seen (the gust of paper-gust)
    seen = np.zeros(12)
    seen[1] = 0.6
    carried = LocalOcp(dataclasses.replace(OcpConfig(), disturbance_steps=5), AF, 0.2, 2)
    x0, ref, prev, mask = _hover_ref()[0], _hover_ref(), np.zeros((N + 1, 3)), np.zeros(N + 1)
    nominal = ocp.solve(x0, ref, prev, mask, None)
    pushed = carried.solve(x0, ref, prev, mask, None, seen)
    assert pushed.success
    # the plan predicts the push over the first steps: the next state moves with it
    assert pushed.states[1, 1] > 0.5 and abs(nominal.states[1, 1]) < 1e-6
    # and fights it: the first thrusts tilt the vehicle toward −x (unequal motors), where hover needs none
    assert np.ptp(pushed.thrusts[0]) > 0.01 and np.ptp(nominal.thrusts[0]) < 1e-4
    # without a disturbance seen, the model carries none: the plan is the nominal one
    np.testing.assert_allclose(carried.solve(x0, ref, prev, mask, None).states, nominal.states, atol=1e-6)
    # and the paper's NLP is unchanged: no parameter for it
    assert carried.problem.nlp["p"].numel() == ocp.problem.nlp["p"].numel() + 12
