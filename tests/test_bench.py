"""``bench``: the JSON it produces (no timing assertions), its parts, and the scenario generator it uses."""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from agents.hpipm import select
from agents.reference import leader_path_state, path_frames
from common.config import ConfigError
from orchestrator.experiments import bench
from orchestrator.scenarios import load_scenario, resolve
from orchestrator.scenarios.generate import FormationSpec, formation_mapping, main, offsets, to_toml, tree_edges
from plant.model import POS

STATS = ("name", "first_ms", "median_ms", "p95_ms", "max_ms", "iterations_median", "failures")


@pytest.mark.integration
def test_quick_bench_json_has_every_key(cli: Callable[..., object]) -> None:
    run = cli("bench", "--quick", "--json")
    code = run.wait(600)  # type: ignore[attr-defined]
    out = run.output()  # type: ignore[attr-defined]
    assert code == 0, out
    result = json.loads(next(line for line in reversed(out.splitlines()) if line.startswith("{")))
    for key in ("solver", "reference", "rti", "sqpmethod"):
        assert set(STATS) <= set(result[key]), key
        assert result[key]["failures"] == 0
    assert result["reference"]["name"] == "ipopt"
    assert result["speedup"] > 0
    # the scenarios' sqp-native, and casadi's sqpmethod with the same SQP beside it
    haswell = select("auto")[0].name == "haswell"
    assert result["solver"]["name"] == "sqp-native" + ("+haswell" if haswell else "")
    assert result["sqpmethod"]["name"] == "sqp-hpipm+jit"
    assert result["speedup_sqpmethod"] > 0
    assert result["solver"]["iterations_median"] == result["sqpmethod"]["iterations_median"]
    # with the Haswell build installed, the same SQP on the wheel's hpipm beside it
    assert ("wheel" in result) == haswell
    if haswell:
        assert result["wheel"]["name"] == "sqp-native" and result["speedup_wheel"] > 0
        assert result["solver"]["iterations_median"] == result["wheel"]["iterations_median"]
    assert {"wall_s", "rtf_edmpc", "rtf_dmpc", "transport_ms_per_step"} <= set(result["run"])
    assert [row["n"] for row in result["scaling"]] == [5, 10]
    for row in result["scaling"]:
        assert row["status"] == "completed"
        assert row["wall_per_sim_s"] > 0 and row["peak_rss_mb_per_agent"] > 0
    assert result["scaling_exponent"] is not None and result["memory_mb_total"] > 0
    assert all(row["profile"] == "none" and row["memory_mb_total"] > 0 for row in result["scaling"])
    assert result["overhead_ms_per_step"] == result["run"]["overhead_ms_per_step"] > 0
    for part in ("msgpack", "zenoh"):
        assert {"median_ms", "p99_ms"} <= set(result["transport"][part])
    assert result["startup_s"] > 0
    routers = result["routers"]
    assert routers["status"] == ["completed"] and routers["metrics_equal"] is True
    assert routers["wall_ratio"] > 0 and routers["placement"] == [[1, 2, 3], [4, 5]]
    assert {t["name"] for t in result["targets"]} >= {"solver median", "RTI median", "peak RSS per agent",
                                                      "two-router wall ratio"}
    # a progress line as each section starts and ends, and each section's wall time in the result
    trace = {h["hop"]: h for h in result["trace"]["hops"]}
    assert result["trace"]["status"] == "completed" and trace["step: states k -> states k+1 (wall)"]["count"] == 50
    ran = ["solver", "run", "trace", "controller", "scaling", "routers", "transport"]  # --quick skips accuracy, secure
    assert set(result["section_s"]) == set(ran) and result["skipped"] == ["accuracy", "secure"]
    for name in ran:
        assert re.search(rf"bench \[\d/{len(ran)}\] {name}: .* \.\.\.", out), name
        assert re.search(rf"bench \[\d/{len(ran)}\] {name}: done in \d+ s", out), name


def _ns(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.unit
def test_quick_settings_and_explicit_options() -> None:
    cfg = bench.config_from_args(_ns("--quick", "--scaling", "5,8", "--skip", "transport"))
    assert cfg.quick and cfg.scaling == (5, 8) and cfg.run_duration_s == 10.0
    assert set(cfg.skip) == {"transport", "accuracy", "secure"} and cfg.routers_repeats == 1
    full = bench.config_from_args(_ns())
    assert full.scaling == () and full.skip == () and full.run_duration_s is None  # scaling only on request
    assert full.scaling_profiles == () and cfg.scaling_profiles == ("none",)
    both = bench.config_from_args(_ns("--scaling-profiles", "none; uniform:min=1,max=8"))
    assert both.scaling_profiles == ("none", "uniform:min=1,max=8")
    with pytest.raises(ConfigError, match="--scaling-profiles"):
        bench.config_from_args(_ns("--scaling-profiles", "teleport:p=1"))
    assert full.routers_repeats == 3 and bench.config_from_args(_ns("--skip", "routers")).skip == ("routers",)


@pytest.mark.unit
@pytest.mark.parametrize("argv", [("--skip", "bogus"), ("--scaling", "5,x"), ("--scaling", "0"),
                                  ("--routers-repeats", "0")])
def test_bad_options_name_the_option(argv: tuple[str, ...]) -> None:
    with pytest.raises(ConfigError):
        bench.config_from_args(_ns(*argv))


@pytest.mark.unit
def test_fit_exponent() -> None:
    n = [5, 10, 20, 40]
    assert bench.fit_exponent(n, [0.3 * x**1.2 for x in n]) == pytest.approx(1.2)
    assert bench.fit_exponent([5], [1.0]) is None
    assert bench.fit_exponent([5, 10], [1.0, None]) is None  # type: ignore[list-item]


@pytest.mark.unit
def test_targets_are_reported_met_or_missed() -> None:
    stats = dict.fromkeys(STATS, 1.0)
    result = {"solver": {**stats, "median_ms": 0.9, "p95_ms": 3.0}, "reference": stats, "speedup": 16.0,
              "rti": {**stats, "median_ms": 2.0}, "transport": {"zenoh": {"median_ms": 0.2}},
              "routers": {"wall_ratio": 1.2}}
    marks = {t["name"]: t["met"] for t in bench.targets(result)}
    assert marks == {"solver median": True, "solver p95 / median": False, "speedup over IPOPT": True,
                     "RTI median": True, "plan publish->receive median": True, "two-router wall ratio": False}
    row = {"profile": "none", "peak_rss_mb_per_agent": 80.0, "status": "completed", "distance_error_m": [-0.1, 0.2],
           "solves": 1000, "solver_fallbacks": 10}
    scaled = {"scaling": [{**row, "n": 40, "rtf": 2.5, "solver_fallbacks": 11},
                          {**row, "n": 100, "rtf": 0.4, "status": "failed", "distance_error_m": [-5.5, 0.8]},
                          {**row, "n": 100, "rtf": 0.2, "status": "diverged"}],
              "scaling_settings": {"profiles": ["none"]}, "scaling_exponent": 1.5, "memory_mb_total": 7000.0}
    marks = {t["name"]: t["met"] for t in bench.targets(scaled)}
    assert marks == {"RTF at N = 40 (none)": True, "RTF at N = 100 (none)": False,
                     "fallbacks at N = 40 (none)": False, "fallbacks at N = 100 (none)": True,
                     "distance error at N = 40 (none)": True,
                     "distance error at N = 100 (none)": False,
                     "wall-time exponent in N (none)": False,
                     "N = 100 runs finished": False, "peak RSS per agent": True,
                     "memory of the largest run (PSS)": True}
    scaled["scaling"][1]["status"] = "completed"  # a diverged run has finished its 60 s all the same
    assert {t["name"]: t["met"] for t in bench.targets(scaled)}["N = 100 runs finished"] is True


@pytest.mark.unit
def test_plan_message_has_the_broadcast_size_and_round_trips() -> None:
    from network import wire

    sc = load_scenario("paper")
    msg = bench.plan_message(sc)
    assert msg.states.shape == (sc.ocp.horizon_steps + 1 + resolve(sc).agents[0].broadcast.pad_steps, 12)
    back = wire.decode(wire.encode(msg), wire.PlanMessage, sender=1)
    assert back.genuine == msg.genuine and (back.states == msg.states).all()


@pytest.mark.unit
def test_rss_sampler_finds_the_agent_processes_of_its_run() -> None:
    code = "import sys, time; sys.stdout.write('up\\n'); sys.stdout.flush(); time.sleep(30)"
    mine, other = (subprocess.Popen([sys.executable, "-c", code, "-m", "agents", "--run", run],
                                    stdout=subprocess.PIPE) for run in ("r1", "r2"))
    try:
        assert mine.stdout.readline() == b"up\n" and other.stdout.readline() == b"up\n"  # type: ignore[union-attr]
        sampler = bench.RssSampler("r1")
        sampler.sample()
        assert set(sampler.peak_kb) == {mine.pid}
        summary = sampler.summary()
        assert summary["agents_sampled"] == 1 and summary["peak_rss_mb_per_agent"] > 1
    finally:
        for p in (mine, other):
            p.kill()
            p.wait()


# ------------------------------------------------------------------------------------- scenario generator


@pytest.mark.unit
@pytest.mark.parametrize("shape", ["v", "grid"])
@pytest.mark.parametrize("n", [1, 2, 5, 10, 40])
def test_generated_formation_is_a_shallow_tree_of_out_degree_at_most_three(shape: str, n: int) -> None:
    sc = load_scenario(f"gen:{shape}:{n}")
    ids = [v.id for v in sc.vehicles]
    assert ids == list(range(1, n + 1)) and sc.leader_id == 1
    assert sc.vehicles[0].offset_m == (0.0, 0.0, 0.0)
    edges = sc.topology.edges
    assert len(edges) == n - 1
    assert sorted(dst for _, dst in edges) == ids[1:]  # one parent each: a tree
    assert max((sum(1 for s, _ in edges if s == i) for i in ids), default=0) <= 3
    depth = {1: 0}
    for src, dst in edges:  # parents come first, so depth is defined along the list
        depth[dst] = depth[src] + 1
    assert max(depth.values()) <= max(1, math.ceil(math.log(max(n, 2), 2)) + 2)
    pos = [v.offset_m for v in sc.vehicles]
    assert min((math.dist(a, b) for i, a in enumerate(pos) for b in pos[i + 1:]), default=1.0) >= 1.0 - 1e-5
    assert all(v.initial_position_m[2] == 0.0 for v in sc.vehicles)
    resolve(sc)  # every slice validates


@pytest.mark.unit
def test_generated_scenario_inherits_the_paper_and_takes_options() -> None:
    paper = load_scenario("paper")
    sc = load_scenario("gen:grid:20:spacing=1.5,fanout=2", ("duration_s=10",))
    assert sc.name == "gen-grid-20" and sc.duration_s == 10.0 and sc.ocp == paper.ocp
    assert max(sum(1 for s, _ in sc.topology.edges if s == v.id) for v in sc.vehicles) <= 2
    assert max(abs(v.offset_m[0]) for v in sc.vehicles) == pytest.approx(1.5 * 3)  # 5 columns, 4 rows


@pytest.mark.unit
@pytest.mark.parametrize("name", ["gen:x:5", "gen:v:0", "gen:v", "gen:v:5:fanout=4", "gen:v:5:colour=red",
                                  "gen:v:five"])
def test_bad_generated_names_are_config_errors(name: str) -> None:
    with pytest.raises(ConfigError):
        load_scenario(name)


def _fastest_slot_mps(sc) -> float:
    """The fastest any slot p_L(t) + R_path(t) e flies over one period of the scenario's leader path (numeric)."""
    path = sc.leader_path
    t = np.linspace(0.0, 2.0 * math.pi / path.rate_radps, 20001)
    lead = leader_path_state(t, path)[:, list(POS)]
    frames = path_frames(np.arange(len(t)), t[1], path, 1e-6)
    slots = lead[:, None, :] + np.einsum("tij,vj->tvi", frames, np.array([v.offset_m for v in sc.vehicles]))
    return float(np.linalg.norm(np.diff(slots, axis=0), axis=2).max() / t[1])


@pytest.mark.unit
def test_the_leaders_path_is_widened_until_no_slot_flies_faster_than_slot_speed() -> None:
    paper = load_scenario("paper").leader_path
    assert load_scenario("gen:v:5").leader_path == paper  # 2 m from the leader at most: not widened
    wide = load_scenario("gen:v:100")
    old = load_scenario("gen:v:100:slot_speed=0")  # the base's path, as before slot_speed
    assert old.leader_path == paper
    k = wide.leader_path.amplitude_m / paper.amplitude_m
    assert k > 10 and wide.leader_path.rate_radps == pytest.approx(paper.rate_radps / k, rel=1e-6)
    assert _fastest_slot_mps(old) > 20.0  # the V's tips, 50 m out, on the paper's turns
    # v_L + |ω| R bounds the slot's speed (the two add at right angles behind the leader): within it, not far
    assert 1.6 < _fastest_slot_mps(wide) <= 2.0
    assert 2.4 < _fastest_slot_mps(load_scenario("gen:v:40:slot_speed=3")) <= 3.0
    for bad in ("gen:v:40:slot_speed=-1", "gen:v:40:slot_speed=0.9"):  # the leader alone flies at 1.0 m/s
        with pytest.raises(ConfigError, match="slot_speed_mps"):
            load_scenario(bad)


@pytest.mark.unit
def test_toml_text_round_trips_and_the_cli_writes_it(tmp_path: Path) -> None:
    spec = FormationSpec("v", 7)
    mapping = formation_mapping(spec)
    assert tomllib.loads(to_toml(mapping)) == mapping
    out = tmp_path / "v7.toml"
    assert main(["v", "7", "--out", str(out)]) == 0
    assert load_scenario(str(out)).topology.edges == load_scenario("gen:v:7").topology.edges
    assert main(["v", "0"]) == 2


@pytest.mark.unit
def test_tree_edges_prefer_short_links_over_depth() -> None:
    line = [(float(-i), 0.0, 0.0) for i in range(6)]
    assert tree_edges(line, 3, hop_cost_m=0.0) == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]  # a chain
    shallow = tree_edges(line, 3, hop_cost_m=100.0)
    assert [p for p, _ in shallow].count(0) == 3  # depth costs more than length: the root fills up first
    assert len(offsets(FormationSpec("grid", 9))) == 9
