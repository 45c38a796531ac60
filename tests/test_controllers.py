"""The controller interface: the consensus baseline on it, controllers named by import path, and what the node
does with a controller that raises, returns NaN or the wrong shape, or cannot be imported."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from common.config import ConfigError
from controllers import Context, Controller, ControllerError, Output
from controllers.attitude import thrusts_for_acceleration
from controllers.loader import load_kind
from orchestrator.processes.harness import run_in_memory
from orchestrator.results.metrics import compute_metrics
from orchestrator.scenarios import load_scenario, resolve

pytestmark = pytest.mark.unit

HERE = "tests.test_controllers"


class Hover(Controller):
    """Hovers in place: a controller that does nothing wrong."""

    def step(self, k: int, state: np.ndarray) -> Output:
        return Output(thrust=thrusts_for_acceleration(state, -state[[1, 3, 5]], self.ctx.airframe))


class Raises(Hover):
    def step(self, k: int, state: np.ndarray) -> Output:
        if k == 3 and self.ctx.id == 2:
            raise RuntimeError("boom")
        return super().step(k, state)


class NanThrust(Hover):
    def step(self, k: int, state: np.ndarray) -> Output:
        out = super().step(k, state)
        return Output(thrust=np.full(4, np.nan)) if k == 2 else out


class WrongShape(Hover):
    def step(self, k: int, state: np.ndarray) -> Output:
        return Output(thrust=np.zeros(3))


class NotAController:
    pass


SENSED: list[tuple[int, int, tuple[int, ...], float]] = []  # (agent, k, sensed ids, the closest's distance)


class Senses(Hover):
    """Records what ``sense`` hands it before each step."""

    def sense(self, k: int, states) -> None:  # noqa: ANN001
        super().sense(k, states)
        self.sensed_at = k

    def step(self, k: int, state: np.ndarray) -> Output:
        assert self.sensed_at == k  # sense(k) came first
        near = min((float(np.linalg.norm(x[[0, 2, 4]] - state[[0, 2, 4]])) for x in self.sensed.values()),
                   default=-1.0)
        SENSED.append((self.ctx.id, k, tuple(sorted(self.sensed)), near))
        return super().step(k, state)


def _run(kind: str, *sets: str, duration_s: float = 2.0) -> dict[str, Any]:
    sc = load_scenario("paper", (f"controllers.mine.kind={kind!r}".replace("'", '"'), *sets), controller="mine",
                       duration_s=duration_s)
    return compute_metrics(run_in_memory(resolve(sc)))


def test_a_controller_named_by_import_path_runs_in_the_harness() -> None:
    m = _run(f"{HERE}:Hover")
    assert m["steps"] == 10 and m["nan_count"] == 0 and m["totals"]["broadcasts"] == 0


@pytest.mark.parametrize(("kind", "message"), [
    ("Raises", "controller 'mine' of agent 2 raised in step at step 3: RuntimeError: boom"),
    ("NanThrust", "controller 'mine' of agent 1 at step 2: thrust is not finite"),
    ("WrongShape", "controller 'mine' of agent 1 at step 0: thrust has shape (3,), expected (4)"),
])
def test_a_broken_controller_is_named_with_its_step(kind: str, message: str) -> None:
    with pytest.raises(ControllerError) as info:
        _run(f"{HERE}:{kind}")
    assert message in str(info.value)


@pytest.mark.parametrize(("kind", "message"), [
    ("nosuchpkg.ctrl:Mine", "cannot import 'nosuchpkg.ctrl:Mine': ModuleNotFoundError: No module named 'nosuchpkg'"),
    (f"{HERE}:Missing", "AttributeError"),
    (f"{HERE}:NotAController", "not a subclass of controllers.Controller"),
    ("no-such-entry-point", "no entry point of group 'edmpc_sil.controllers'"),
    (":x", "is not 'package.module:Class'"),
])
def test_an_unimportable_kind_is_a_config_error_naming_the_field(kind: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        _run(kind)
    assert info.value.field == "controllers.mine.kind" and message in str(info.value)


def test_consensus_params_are_checked_when_the_scenario_loads() -> None:
    with pytest.raises(ConfigError) as info:
        load_scenario("paper", ("controllers.consensus.params.kp=-1",), controller="consensus")
    assert info.value.field == "controllers.consensus.params.kp"
    with pytest.raises(ConfigError) as info:
        load_scenario("paper", ("controllers.consensus.params.attitude.max_tilt_rad=2",), controller="consensus")
    assert info.value.field == "controllers.consensus.params.attitude.max_tilt_rad"


def test_builtin_kinds_load() -> None:
    assert load_kind("consensus").__name__ == "Consensus" and load_kind("edmpc").__name__ == "Agent"


def test_the_context_carries_the_neighbours_offsets_and_params() -> None:
    from controllers.loader import context_of

    cfg = resolve(load_scenario("paper", controller="consensus")).agents[1]  # vehicle 2: 1 -> 2 -> 4
    ctx = context_of(cfg)
    assert isinstance(ctx, Context) and ctx.id == 2 and ctx.name == "consensus"
    assert [(n.id, n.offset_m) for n in ctx.in_neighbours] == [(1, (0.0, 0.0, 0.0))]
    assert [(n.id, n.offset_m) for n in ctx.out_neighbours] == [(4, (0.0, -0.5, 0.0))]
    assert ctx.params["kp"] == 1.0 and ctx.dt_s == 0.2
    assert not ctx.flown_by_autopilot  # the sim plant applies the thrusts


def test_the_context_tells_a_controller_that_px4_flies_its_prediction() -> None:
    from controllers.loader import context_of

    sc = dataclasses.replace(load_scenario("paper", controller="consensus"), plant="px4")
    assert all(context_of(cfg).flown_by_autopilot for cfg in resolve(sc).agents)


@pytest.mark.closed_loop
def test_a_controller_with_sensing_is_handed_the_vehicles_within_its_radius_before_each_step() -> None:
    """Table 2's starts: the leader at the origin, each follower 5 m from it and 7.07 m or more from the others.
    A 6 m radius senses every follower from the leader and the leader from each follower, at the plant's
    measured distance; a 1 m radius senses no one, and ``sense(k)`` still comes before ``step(k)``."""
    SENSED.clear()
    _run(f"{HERE}:Senses", "controllers.mine.sensing=true", "safety.sensing.radius_m=6.0")
    first = {agent: (ids, near) for agent, k, ids, near in SENSED if k == 0}
    assert first[1][0] == (2, 3, 4, 5) and all(first[i][0] == (1,) for i in (2, 3, 4, 5))
    assert all(near == pytest.approx(5.0) for _, near in first.values())
    assert {k for _, k, _, _ in SENSED} == set(range(10))
    SENSED.clear()
    _run(f"{HERE}:Senses", "controllers.mine.sensing=true", "safety.sensing.radius_m=1.0")
    assert SENSED and all(ids == () for _, _, ids, _ in SENSED)


def test_a_controller_without_sensing_is_never_sensed_for() -> None:
    from controllers.loader import context_of

    cfg = resolve(load_scenario("paper", controller="consensus")).agents[0]
    assert context_of(cfg).sensing_radius_m == 0.0  # the node never calls sense
    cfg = resolve(load_scenario("paper", controller="edmpc-safe")).agents[0]
    assert context_of(cfg).sensing_radius_m == 0.0
    cfg = resolve(load_scenario("paper", controller="edmpc-sensed")).agents[0]
    assert context_of(cfg).sensing_radius_m == 2.0


@pytest.mark.closed_loop
def test_consensus_composes_the_formation_broadcasting_every_step_with_no_solve() -> None:
    m = compute_metrics(run_in_memory(resolve(load_scenario("paper", controller="consensus"))))
    f = m["formation"]
    assert not m["diverged"] and m["nan_count"] == 0 and m["thrust_bound_violations"] == 0
    assert -0.5 < f["distance_error_min_m"] and f["distance_error_max_m"] < 0.5, f
    assert m["totals"]["solves"] == 0
    # agents 1, 2, 3 have out-neighbours and broadcast at each of the 300 steps
    assert m["totals"]["broadcasts"] == 3 * 300
    assert m["per_agent"]["4"]["broadcasts"] == 0


def test_a_controller_declared_as_an_entry_point_loads_by_its_name(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    """An installed package's ``[project.entry-points."edmpc_sil.controllers"]``, as importlib.metadata finds it."""
    (tmp_path / "eppkg").mkdir()
    (tmp_path / "eppkg" / "__init__.py").write_text(
        "from controllers import Controller\n\n\nclass Mine(Controller):\n    def step(self, k, state):\n"
        "        raise NotImplementedError\n")
    info = tmp_path / "eppkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: eppkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[edmpc_sil.controllers]\nmine-ep = eppkg:Mine\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert load_kind("mine-ep").__name__ == "Mine"
    sc = load_scenario("paper", ('controllers.mine.kind="mine-ep"',), controller="mine")
    assert resolve(sc).agents[0].kind == "mine-ep"
