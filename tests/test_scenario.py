"""Scenario files: loading, inheritance, overrides, validation errors that name the field, resolution."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import ConfigError
from orchestrator.scenarios import load_scenario, parse_override, resolve, router_of

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("name", ["paper", "paper-literal", "paper-gust", "star"])
def test_shipped_scenarios_load_and_resolve(name: str) -> None:
    sc = load_scenario(name)
    r = resolve(sc)
    assert [a.id for a in r.agents] == [1, 2, 3, 4, 5]
    assert r.agents[0].is_leader and not any(a.is_leader for a in r.agents[1:])
    assert r.plant.steps == 300 and r.network.links


def test_paper_defaults_follow_the_spec() -> None:
    sc = load_scenario("paper")
    r = resolve(sc)
    assert sc.topology.edges == ((1, 2), (1, 3), (2, 4), (3, 5))
    a4 = r.agents[3]
    assert [n.id for n in a4.in_neighbours] == [2] and a4.out_neighbours == ()
    assert a4.trigger.max_interval_steps == 7 and a4.reference.frame == "broadcast"
    assert a4.ocp.consistency_window == "overlap" and a4.broadcast.padding == "hold"
    assert a4.broadcast.pad_steps == 7 + 4  # covers t_(k+1) + τ̄ (5)
    assert a4.ocp.q_diag[-1] == 1.0 and len(a4.ocp.q_diag) == 12
    lit = resolve(load_scenario("paper-literal")).agents[3]
    assert lit.trigger.max_interval_steps == 25 and lit.reference.frame == "neighbour"
    assert lit.ocp.consistency_window == "full"
    gust = load_scenario("paper-gust").disturbance.gusts[0]
    assert (gust.vehicle, gust.t0_s, gust.duration_s, gust.accel_mps2) == (1, 30.0, 1.0, (3.0, 0.0, 0.0))


def test_controllers_are_presets_of_one_agent() -> None:
    dmpc = resolve(load_scenario("paper", controller="dmpc")).agents[1]
    assert dmpc.trigger.kind == "periodic" and not dmpc.consistency
    dec = resolve(load_scenario("paper", controller="decoupled")).agents[1]
    assert dec.reference.source == "path" and not dec.broadcast.enabled


def test_overrides_with_toml_literals_and_list_indices() -> None:
    sc = load_scenario("paper-gust", ("disturbance.gusts.0.accel_mps2=[0, 2, 0]", "ocp.horizon_steps=20",
                                      "trigger.max_interval_steps=5", 'network.profile="constant:tau=2"'))
    assert sc.disturbance.gusts[0].accel_mps2 == (0.0, 2.0, 0.0)
    assert sc.ocp.horizon_steps == 20 and sc.network.profile == "constant:tau=2"
    assert parse_override("network.profile=none") == (["network", "profile"], "none")


def test_delay_profile_option_replaces_the_scenario_profile() -> None:
    r = resolve(load_scenario("paper", delay_profile="uniform:min=1,max=8"))
    assert {link.profile for link in r.network.links} == {"uniform:min=1,max=8"}
    assert r.agents[0].broadcast.pad_steps == 7 + 8


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        (("ocp.horizon_steps=1",), "ocp.horizon_steps"),
        (("ocp.q_diag=[1, 2]",), "ocp.q_diag"),
        (("trigger.zeta=1.5",), "trigger.zeta"),
        (("disturbance.bound=-1",), "disturbance.bound"),
        (("duration_s=\"long\"",), "duration_s"),
        (("ocp.horizon_stesp=3",), "ocp.horizon_stesp"),
        (("topology.edges=[[1, 9]]",), "topology.edges.0"),
        (("disturbance.gusts.3.t0_s=1",), "disturbance.gusts.3"),
        (("network.profile=\"warp:speed=9\"",), "network.profile"),
        (("reference.frame=\"compass\"",), "reference.frame"),
        (("trigger.max_interval_steps=30",), "trigger.max_interval_steps"),
        (("controller=\"mpc\"",), "controller"),
        (("deployment.routers=0",), "deployment.routers"),
        (("deployment.placement=[[1, 2, 3], [4, 5]]",), "deployment.placement"),  # 2 lists for 1 router
        (("deployment.routers=2", "deployment.placement=[[1, 2, 3], [4, 9]]"), "deployment.placement"),
        (("deployment.routers=2", "deployment.placement=[[1, 2, 3], [3, 4, 5]]"), "deployment.placement"),
        (("deployment.routers=2", "deployment.placement=[[1, 2, 3], [4]]"), "deployment.placement"),
        (("deployment.routers=2", "deployment.placement=[1, 2]"), "deployment.placement.0"),
    ],
)
def test_bad_values_name_the_field(overrides: tuple[str, ...], field: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve(load_scenario("paper", overrides))
    assert str(err.value).startswith(field), str(err.value)


def test_an_index_into_an_empty_list_says_the_list_is_empty_and_where_one_is() -> None:
    """The default scenario has no gust: the documented example names paper-gust, and the message says why."""
    with pytest.raises(ConfigError) as err:
        load_scenario("paper", ("disturbance.gusts.0.accel_mps2=[3,0,0]",))
    assert str(err.value).startswith("disturbance.gusts.0.accel_mps2")
    assert "the list disturbance.gusts is empty" in str(err.value) and "paper-gust" in str(err.value)
    with pytest.raises(ConfigError) as err:
        load_scenario("paper-gust", ("disturbance.gusts.3.t0_s=1",))
    assert "not an index of the list disturbance.gusts (0..0)" in str(err.value)
    assert load_scenario("paper-gust", ("disturbance.gusts.0.accel_mps2=[3,0,0]",)).disturbance.gusts[0].accel_mps2 \
        == (3.0, 0.0, 0.0)


def test_agents_sit_behind_their_router() -> None:
    """Router 0 by default; a balanced contiguous split with ``deployment.routers``; the placement as written."""
    assert set(router_of(load_scenario("paper")).values()) == {0}
    assert router_of(load_scenario("paper", ("deployment.routers=2",))) == {1: 0, 2: 0, 3: 0, 4: 1, 5: 1}
    assert router_of(load_scenario("paper", ("deployment.routers=3",))) == {1: 0, 2: 0, 3: 1, 4: 1, 5: 2}
    placed = load_scenario("paper", ("deployment.routers=2", "deployment.placement=[[5, 1], [2, 3, 4]]"))
    assert router_of(placed) == {5: 0, 1: 0, 2: 1, 3: 1, 4: 1}
    assert router_of(load_scenario("paper", ("deployment.routers=7",))) == {i: i - 1 for i in range(1, 6)}


def test_scenario_file_path_and_extends(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('extends = "star"\nname = "mine"\nseed = 7\n')
    sc = load_scenario(str(path))
    assert sc.name == "mine" and sc.seed == 7 and sc.topology.edges[-1] == (1, 5)
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(str(bad))
    with pytest.raises(ConfigError, match="no scenario 'nope'"):
        load_scenario("nope")


def test_a_bad_airframe_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "frame.toml"
    path.write_text("arm_m = = 0.2")  # its TOMLDecodeError escaped the loader once
    with pytest.raises(ConfigError, match="^airframe: .* is not valid TOML"):
        resolve(load_scenario("paper", (f'airframe="{path}"',)))


def test_the_measured_preset_resolves_its_own_settings_and_leaves_edmpc_the_papers() -> None:
    edmpc = resolve(load_scenario("paper", controller="edmpc")).agents[1]
    assert edmpc.trigger.measured is None and edmpc.ocp.disturbance_steps == 0
    assert edmpc.broadcast.padding == "hold" and edmpc.broadcast.pad_steps == 7 + 4
    measured = resolve(load_scenario("paper", controller="edmpc-measured")).agents[1]
    assert measured.trigger.kind == "event" and measured.consistency
    assert measured.trigger.measured is not None and measured.trigger.measured.neighbour_gain is not None
    assert measured.broadcast.padding == "path"
    assert measured.broadcast.pad_steps == (1 + 3) * 7 + 4  # bridges three lost broadcasts
    assert measured.ocp.disturbance_steps == 5
    rungs = load_scenario("paper-ablation").controllers
    assert {"edmpc", "path-padding", "measured-level", "neighbour-trigger", "bridged-losses",
            "edmpc-measured"} <= set(rungs)


@pytest.mark.parametrize("assignment, field", [
    ("controllers.edmpc-measured.measured_level.gain=0", "controllers.edmpc-measured.measured_level.gain"),
    ("controllers.edmpc-measured.bridged_losses=-1", "controllers.edmpc-measured.bridged_losses"),
    ("controllers.edmpc-measured.disturbance_steps=30", "ocp.disturbance_steps"),
])
def test_bad_preset_values_fail_naming_the_field(assignment: str, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve(load_scenario("paper", (assignment,), controller="edmpc-measured"))
    assert exc.value.field == field


def test_the_disturbance_model_needs_the_measured_level() -> None:
    with pytest.raises(ConfigError) as exc:
        resolve(load_scenario("paper", ("ocp.disturbance_steps=5",), controller="edmpc"))
    assert exc.value.field == "ocp.disturbance_steps"
