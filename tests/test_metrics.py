"""Recording, metrics, CSV round trip, plots and reports on small synthetic runs built by hand."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from agents.config import LeaderPath
from agents.reference import leader_path_state, path_frames
from common.config import ConfigError
from network.wire import ControlMessage, LinkRecordMessage, StatusMessage
from orchestrator.results.metrics import compute_metrics
from orchestrator.results.plots import COMPARISON_FIGURES, FIGURES, overlay_plots, plot_all
from orchestrator.results.record import TIMESERIES_COLUMNS, Recording, RunInfo, load_run, save_run
from orchestrator.results.report import write_comparison, write_report
from plant.model import POS

pytestmark = pytest.mark.unit

DT = 0.2
PATH = LeaderPath()
OFFSETS = {1: (0.0, 0.0, 0.0), 2: (0.5, 0.0, 0.0), 3: (-0.5, 0.0, 0.0), 4: (0.0, -0.5, 0.0),
           5: (0.0, 0.5, 0.0)}  # Table 2
LINKS = ((1, 2), (1, 3), (2, 4), (3, 5))
HOVER = 2.0 * 9.81 / 4


def make_info(steps: int = 150, ids: tuple[int, ...] = (1, 2, 3, 4, 5), **fields: object) -> RunInfo:
    links = tuple(link for link in LINKS if set(link) <= set(ids))
    return RunInfo(controller="edmpc", dt_s=DT, steps=steps, vehicle_ids=ids, leader_id=1,
                   offsets_m={i: OFFSETS[i] for i in ids}, leader_path=PATH, frame_min_speed_mps=0.1,
                   links=links, **fields)


def formation_states(steps: int, ids: tuple[int, ...] = (1, 2, 3, 4, 5)) -> np.ndarray:
    """(K+1, V, 12): the leader on its path, every follower exactly at leader + R_path e_i."""
    k = np.arange(steps + 1)
    leader = leader_path_state(k * DT, PATH)
    frames = path_frames(k, DT, PATH, 0.1)
    states = np.repeat(leader[:, None, :], len(ids), axis=1)
    for v, vid in enumerate(ids):
        states[:, v, list(POS)] += frames @ np.array(OFFSETS[vid])
    return states


def plain(value: object) -> object:
    """A NumPy scalar as the Python value a message field holds."""
    return value.item() if isinstance(value, np.generic) else value


def build(info: RunInfo, states: np.ndarray, **telemetry: np.ndarray) -> Recording:
    """A recording with every state, and telemetry whose fields default to a quiet hover."""
    rec = Recording(info)
    for k in range(info.steps + 1):
        for v, vid in enumerate(info.vehicle_ids):
            rec.add_state(vid, k, states[k, v])
            if k == info.steps:
                continue
            fields = {name: plain(values[k, v]) for name, values in telemetry.items()}
            fields.setdefault("thrust", np.full(4, HOVER))
            rec.add(ControlMessage(id=vid, seq=k, k=k, reference=states[k, v], **fields))
    return rec


def relative(states: np.ndarray, v: int) -> np.ndarray:
    return states[:, v, list(POS)] - states[:, 0, list(POS)]


def test_exact_formation_has_zero_errors() -> None:
    m = compute_metrics(build(make_info(), formation_states(150)))
    f = m["formation"]
    for key in ("distance_error_min_m", "distance_error_max_m", "distance_error_rms_m", "shape_error_max_m"):
        assert abs(f[key]) < 1e-9 and abs(f["whole_run"][key]) < 1e-9
    assert set(f["per_follower"]) == {"2", "3", "4", "5"}
    assert m["steps"] == 150 and m["duration_s"] == pytest.approx(30.0)
    assert m["min_separation_m"] == pytest.approx(0.5) and m["near_misses"] == 0
    assert not m["diverged"] and m["nan_count"] == 0 and m["thrust_bound_violations"] == 0
    json.dumps(m, allow_nan=False)


def test_displacement_along_offset_is_a_positive_distance_error() -> None:
    states = formation_states(150)
    rel = relative(states, 1)
    states[:, 1, list(POS)] = states[:, 0, list(POS)] + rel * (0.8 / 0.5)
    f = compute_metrics(build(make_info(), states))["formation"]
    two = f["per_follower"]["2"]
    assert two["distance_error_min_m"] == pytest.approx(0.3)
    assert two["distance_error_max_m"] == pytest.approx(0.3)
    assert two["shape_error_max_m"] == pytest.approx(0.3)
    assert abs(f["per_follower"]["3"]["distance_error_max_m"]) < 1e-9
    assert f["distance_error_max_m"] == pytest.approx(0.3) and abs(f["distance_error_min_m"]) < 1e-9


def test_rotation_about_the_leader_is_seen_by_the_shape_error_only() -> None:
    states = formation_states(150)
    a = 0.3
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    for v in range(1, 5):
        states[:, v, list(POS)] = states[:, 0, list(POS)] + relative(states, v) @ rz.T
    f = compute_metrics(build(make_info(), states))["formation"]
    assert abs(f["distance_error_max_m"]) < 1e-9 and abs(f["distance_error_min_m"]) < 1e-9
    assert f["shape_error_max_m"] == pytest.approx(2 * 0.5 * math.sin(a / 2))


def test_divergence_beyond_the_bound() -> None:
    states = formation_states(150)
    states[120:, 2, 0] += 6.0
    assert compute_metrics(build(make_info(), states))["diverged"]


def test_near_misses_count_episodes_inside_the_separation_window() -> None:
    info = make_info(steps=60, ids=(1, 2))
    states = np.zeros((61, 2, 12))
    distance = np.ones(61)
    distance[10] = 0.1  # before separation_from_s = 5 s (step 25): ignored
    distance[30:33] = 0.3
    distance[50:52] = 0.35
    states[:, 1, 0] = distance
    m = compute_metrics(build(info, states))
    assert m["near_misses"] == 2
    assert m["min_separation_m"] == pytest.approx(0.3)


def test_safety_per_pair_closest_approach_time_within_twice_and_constraint_activity() -> None:
    info = make_info(steps=60, ids=(1, 2, 3), separation_from_s=0.0)
    states = np.zeros((61, 3, 12))
    d12 = np.ones(61)
    d12[30:33] = 0.3  # one near miss of 1-2, at 6.0 s closest
    d12[30] = 0.25
    d12[40:45] = 0.7  # within 2 x 0.4 m, not a near miss
    states[:, 1, 0] = d12
    states[:, 2, 2] = 5.0  # 3 far from both
    rows = np.zeros((60, 3), dtype=int)
    rows[10, 1] = rows[20, 1] = 40
    active = np.zeros((60, 3), dtype=int)
    active[20, 1] = 3
    slack = np.zeros((60, 3))
    slack[20, 1] = 0.05
    conflict = np.full((60, 3), -1.0)
    conflict[31:33, 1] = 0.3
    triggered = rows > 0
    mode = np.full((60, 3), "tracking", dtype=object)
    mode[32, 1] = "braking"
    m = compute_metrics(build(info, states, separation_rows=rows, separation_active=active,
                              separation_slack_m=slack, conflict_m=conflict, triggered=triggered, mode=mode))
    s = m["safety"]
    assert s["per_pair"]["1-2"] == {"closest_m": pytest.approx(0.25), "closest_at_s": pytest.approx(6.0),
                                    "near_misses": 1, "within_2x_s": pytest.approx(8 * DT)}
    assert s["per_pair"]["1-3"]["near_misses"] == 0 and s["per_pair"]["1-3"]["within_2x_s"] == 0.0
    assert s["within_2x_s"] == pytest.approx(8 * DT)
    assert s["constraint"] == {"solves": 2, "rows": 80, "active_rows": 3, "slack_solves": 1,
                               "slack_max_m": pytest.approx(0.05), "margin_capped_solves": 0}
    assert s["conflict_steps"] == 2 and s["braking_steps"] == 1


def test_age_of_information_delays_and_silent_links() -> None:
    info = make_info(steps=12, ids=(1, 2, 3), neighbour_timeout_s=1.2)
    records = [
        LinkRecordMessage(id=1, seq=0, k=0, src=1, dst=2, plan_seq=0, sent_step=0, delivered_step=2),
        LinkRecordMessage(id=1, seq=1, k=5, src=1, dst=2, plan_seq=1, sent_step=5, delivered_step=9),
        LinkRecordMessage(id=1, seq=2, k=7, src=1, dst=2, plan_seq=2, sent_step=7, delivered_step=-1),
        LinkRecordMessage(id=1, seq=0, k=0, src=1, dst=3, plan_seq=0, sent_step=0, delivered_step=-1),
    ]
    rec = build(info, formation_states(12, (1, 2, 3)))
    random.Random(1).shuffle(records)
    for r in records:
        rec.add(r)
    net = compute_metrics(rec)["network"]
    assert (net["sent"], net["delivered"], net["dropped"]) == (4, 2, 2)
    assert net["delay_steps"] == {"min": 2, "mean": 3.0, "max": 4}
    # ages at k = 2..8: 2..8 (plan sent at 0), at k = 9..11: 4..6 (plan sent at 5)
    assert net["age_of_information_steps"]["1->2"] == {"mean": 5.0, "max": 8}
    assert net["age_of_information_steps"]["1->3"] == {"mean": None, "max": None}
    assert net["silent_links"] == {"1->2": pytest.approx(1.6), "1->3": pytest.approx(2.4)}


def solve_pattern(steps: int, ids: tuple[int, ...]) -> dict[str, np.ndarray]:
    """Agent 2 solves at 0, 3, 10, 17; agent 1 at 0 only."""
    tel = {name: np.zeros((steps, len(ids))) for name in
           ("triggered", "plan_age_max", "plan_age_mean", "padding_fraction", "broadcast_bytes", "solve_ms")}
    tel["triggered"] = tel["triggered"].astype(bool)
    tel["reason"] = np.full((steps, len(ids)), "", dtype=object)
    tel["plan_age_max"][:] = tel["plan_age_mean"][:] = -1
    tel["triggered"][0, 0], tel["reason"][0, 0], tel["broadcast_bytes"][0, 0] = True, "initial", 100
    rows = {0: ("initial", -1, -1, 0.0), 3: ("deviation", 2, 1.5, 0.2), 10: ("max_interval", 3, 2.0, 0.6),
            17: ("max_interval", 1, 1.0, 0.8)}
    for k, (reason, age_max, age_mean, pad) in rows.items():
        tel["triggered"][k, 1], tel["reason"][k, 1] = True, reason
        tel["plan_age_max"][k, 1], tel["plan_age_mean"][k, 1] = age_max, age_mean
        tel["padding_fraction"][k, 1], tel["broadcast_bytes"][k, 1], tel["solve_ms"][k, 1] = pad, 100, 5.0 + k
    return tel


def test_per_agent_triggers_ages_and_padding() -> None:
    ids = (1, 2)
    rec = build(make_info(steps=20, ids=ids), formation_states(20, ids), **solve_pattern(20, ids))
    m = compute_metrics(rec)
    a = m["per_agent"]["2"]
    assert a["solves"] == 4 and a["broadcasts"] == 4 and a["bytes_sent"] == 400
    reasons = {"initial": 1, "first_plan": 0, "deviation": 1, "neighbour": 0, "max_interval": 2, "periodic": 0,
               "conflict": 0}
    assert a["trigger_reasons"] == reasons
    assert a["inter_event_steps"] == {"min": 3, "median": 7.0, "max": 7}
    assert a["plan_age_steps"] == {"mean": pytest.approx(1.5), "max": 3}
    assert a["reference_padding_fraction"] == {"mean": pytest.approx(0.4), "max": pytest.approx(0.8)}
    assert a["stale_solves"] == 2
    assert m["per_agent"]["1"]["inter_event_steps"] == {"min": None, "median": None, "max": None}
    assert m["per_agent"]["1"]["plan_age_steps"] == {"mean": None, "max": None}
    assert m["totals"]["solves"] == 5 and m["totals"]["trigger_reasons"]["initial"] == 2
    assert m["timing"]["solve_ms"]["2"]["max"] == 22.0 and m["timing"]["wall_s"] is None


def test_status_counters_and_cumulative_telemetry() -> None:
    ids = (1, 2)
    tel = {"rejected": np.tile(np.arange(10)[:, None], (1, 2)), "discarded": np.ones((10, 2), dtype=int)}
    rec = build(make_info(steps=10, ids=ids), formation_states(10, ids), **tel)
    rec.add(StatusMessage(id=2, seq=0, k=10, role="agent", state="done", counters={"rejected": 20}))
    rec.add(StatusMessage(id=0, seq=0, k=10, role="network", state="done", counters={"rejected": 3}))
    rec.add(StatusMessage(id=0, seq=0, k=10, role="plant", state="done", counters={"deadline_misses/1": 2}))
    m = compute_metrics(rec)
    assert m["per_agent"]["1"]["rejected"] == 9 and m["per_agent"]["2"]["rejected"] == 20
    assert m["per_agent"]["1"]["deadline_misses"] == 2 and m["totals"]["deadline_misses"] == 2
    assert m["network"]["rejected"] == 32 and m["network"]["discarded"] == 2


def test_thrust_violations_and_missing_samples() -> None:
    ids = (1, 2)
    info = make_info(steps=10, ids=ids)
    thrust = np.full((10, 2, 4), HOVER)
    thrust[2, 0, 0], thrust[4, 1, 3], thrust[5, 1, 1] = 15.5, -0.1, 15.0 + 1e-7
    rec = Recording(info)
    states = formation_states(10, ids)
    for k in range(11):
        for v, vid in enumerate(ids):
            rec.add_state(vid, k, states[k, v])
            if k < 10 and (k, vid) != (3, 2):
                rec.add(ControlMessage(id=vid, seq=k, k=k, reference=states[k, v], thrust=thrust[k, v]))
    m = compute_metrics(rec)
    assert rec.steps_recorded == 10
    assert m["thrust_bound_violations"] == 2
    assert m["nan_count"] == 4 + 12


def test_empty_and_interrupted_recordings() -> None:
    m = compute_metrics(Recording(make_info(steps=20)))
    assert m["steps"] == 0 and m["formation"]["distance_error_max_m"] is None
    assert m["formation"]["whole_run"]["shape_error_rms_m"] is None
    assert m["network"]["delay_steps"] == {"min": None, "mean": None, "max": None}
    assert m["min_separation_m"] is None and m["diverged"] is False
    json.dumps(m, allow_nan=False)
    info = make_info(steps=20)
    full = build(info, formation_states(20))
    cut = Recording(info)
    for (k, v), seen in np.ndenumerate(full.state_seen):
        if seen and k <= 5:
            cut.add_state(info.vehicle_ids[v], k, full.states[k, v])
        if k < 5:
            cut.add(ControlMessage(id=info.vehicle_ids[v], seq=k, k=k, reference=full.states[k, v],
                                   thrust=np.full(4, HOVER)))
    m = compute_metrics(cut)
    assert cut.steps_recorded == 5 and m["steps"] == 5 and m["duration_s"] == pytest.approx(1.0)
    assert m["formation"]["distance_error_max_m"] is None and m["nan_count"] == 0


def test_duplicates_replace_and_unknown_messages_are_ignored() -> None:
    rec = Recording(make_info(steps=3, ids=(1, 2)))
    rec.add_state(1, 0, np.zeros(12))
    assert rec.add_state(1, 0, np.ones(12))
    assert not rec.add_state(9, 0, np.ones(12))
    assert not rec.add(ControlMessage(id=1, seq=0, k=3, reference=np.zeros(12), thrust=np.zeros(4)))
    assert rec.states[0, 0, 0] == 1.0


def test_run_info_validation_and_round_trip() -> None:
    info = make_info()
    assert RunInfo.from_dict(json.loads(json.dumps(info.to_dict()))) == info
    with pytest.raises(ConfigError):
        RunInfo(controller="edmpc", dt_s=DT, steps=3, vehicle_ids=(2, 3), leader_id=1, offsets_m=OFFSETS,
                leader_path=PATH, frame_min_speed_mps=0.1, links=())


def sample_run() -> Recording:
    ids = (1, 2)
    rec = build(make_info(steps=20, ids=ids), formation_states(20, ids), **solve_pattern(20, ids))
    rec.add(LinkRecordMessage(id=1, seq=0, k=0, src=1, dst=2, plan_seq=0, sent_step=0, delivered_step=3))
    rec.add(LinkRecordMessage(id=1, seq=1, k=4, src=1, dst=2, plan_seq=1, sent_step=4, delivered_step=-1))
    rec.add(StatusMessage(id=0, seq=0, k=20, role="network", state="done", counters={"rejected": 1}))
    rec.timing.update(wall_s=1.5, startup_s=0.25, transport_ms_per_step=0.125)
    return rec


def test_csv_round_trip_through_pandas_and_the_loader(tmp_path: Path) -> None:
    rec = sample_run()
    save_run(rec, tmp_path)
    ts = pd.read_csv(tmp_path / "timeseries.csv")
    assert tuple(ts.columns) == TIMESERIES_COLUMNS and len(ts) == 21 * 2
    last = ts[ts.step == 20]
    assert last.triggered.isna().all() and last.F1.isna().all() and last.x.notna().all()
    row = ts[(ts.step == 3) & (ts.vehicle == 2)].iloc[0]
    assert row.triggered == 1 and row.reason == "deviation" and row.x == rec.states[3, 1, 0]
    msgs = pd.read_csv(tmp_path / "messages.csv")
    assert list(msgs.dropped) == [0, 1] and msgs.delay_steps.iloc[0] == 3
    assert pd.isna(msgs.delivered_step.iloc[1]) and pd.isna(msgs.delay_steps.iloc[1])
    loaded = load_run(tmp_path)
    assert loaded.info == rec.info and loaded.steps_recorded == 20
    assert compute_metrics(loaded) == compute_metrics(rec)


def test_plots_and_reports(tmp_path: Path) -> None:
    rec = sample_run()
    paths = plot_all(rec, tmp_path)
    assert sorted(p.name for p in paths) == sorted(FIGURES)
    for p in paths:
        assert p.stat().st_size > 1000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = compute_metrics(rec)
    manifest = {"run_id": "test", "scenario": {"name": "paper"}, "seed": 0}
    report = write_report(tmp_path, rec, metrics, manifest)
    text = report.read_text()
    for name, (title, _) in FIGURES.items():
        assert f"]({name})" in text and title in text
    # the network's counts add up (the messages in flight at the end have a column), the agents' columns are said
    n = metrics["network"]
    assert n["sent"] == n["delivered"] + n["dropped"] + n["in_flight"]
    assert "| sent | delivered | dropped | in flight at the end |" in text
    for column in ("- inter-event:", "- plan age:", "- padding:", "- slack used:", "- terminal violations:"):
        assert column in text
    assert metrics["formation"]["keeping_from_s"] == rec.info.keeping_from_s
    dmpc = build(make_info(steps=20, ids=(1, 2)), formation_states(20, (1, 2)),
                 triggered=np.ones((20, 2), dtype=bool), broadcast_bytes=np.full((20, 2), 100))
    runs = {"edmpc": (rec, metrics), "dmpc": (dmpc, compute_metrics(dmpc))}
    from orchestrator.scenarios import load_scenario, scenario_mapping

    scenario = scenario_mapping(load_scenario("paper", seed=3))
    comparison = write_comparison(tmp_path / "cmp", runs, scenario).read_text()
    assert "12.5% of DMPC's (5 / 40)" in comparison
    # it says what was run, and its rows are words, not metrics.json's keys
    assert comparison.startswith("# Comparison\n\nscenario paper, seed 3, 4 s, delay profile uniform:min=1,max=4, "
                                 "plant sim, clock lockstep; controllers edmpc, dmpc. Errors are over the keeping "
                                 "phase, t ≥ 20 s")
    assert "| bytes broadcast (all agents) |" in comparison and "| near misses (pairs closer" in comparison
    assert "bytes_sent" not in comparison and "near_misses" not in comparison
    for name in COMPARISON_FIGURES:
        assert f"]({name})" in comparison and (tmp_path / "cmp" / name).stat().st_size > 1000
    assert len(overlay_plots({"a": rec}, tmp_path / "one")) == 3


@pytest.mark.parametrize(("clock", "misses", "hinted"), [("realtime", 76, True), ("realtime", 75, False),
                                                         ("lockstep", 500, False)])
def test_the_summary_names_the_way_out_when_a_realtime_run_misses_its_deadlines(clock: str, misses: int,
                                                                               hinted: bool) -> None:
    """Beyond 5 % of its deadlines missed, a realtime run did not keep real time: the summary says so, and how."""
    from orchestrator.processes.run import RunOutcome, summary
    from orchestrator.scenarios import load_scenario, resolve

    info = resolve(load_scenario("paper", clock=clock, duration_s=60.0)).info
    keep = {"distance_error_min_m": 0.0, "distance_error_max_m": 0.1, "distance_error_rms_m": 0.05,
            "shape_error_max_m": 0.1}
    metrics = {"steps": info.steps, "formation": keep, "min_separation_m": 1.0, "timing": {},
               "totals": {"solves": 1, "broadcasts": 1, "bytes_sent": 1, "solver_failures": 0,
                          "deadline_misses": misses}}
    text = summary(RunOutcome(0, Path("run"), "completed", metrics, Recording(info), None))
    assert info.steps * 5 == 1500 and ("deadlines missed" in text) is hinted, text
    assert ("--set realtime.factor=0.5" in text) is hinted


def test_the_summary_says_the_keeping_phase_and_accounts_for_the_wall_time() -> None:
    """The keeping phase with its start; start-up, stepping, stopping and writing the folder add up to up's run."""
    from orchestrator.processes.run import RunOutcome, summary
    from orchestrator.scenarios import load_scenario, resolve

    info = resolve(load_scenario("paper", duration_s=60.0)).info
    keep = {"distance_error_min_m": -0.1, "distance_error_max_m": 0.1, "distance_error_rms_m": 0.05,
            "shape_error_max_m": 0.1}
    metrics = {"steps": info.steps, "formation": keep, "min_separation_m": 1.0,
               "timing": {"startup_s": 1.1, "wall_s": 3.1},
               "totals": {"solves": 1, "broadcasts": 1, "bytes_sent": 1, "solver_failures": 0, "deadline_misses": 0}}
    text = summary(RunOutcome(0, Path("run"), "completed", metrics, Recording(info), None, run_s=4.6, written_s=3.8))
    assert "formation distance error (keeping phase, t >= 20 s): [-0.100, +0.100] m" in text
    assert ("wall clock: start-up 1.1 s, stepping 3.1 s, stopping 0.4 s, writing the run folder (figures, report, "
            "run.mcap) 3.8 s") in text


# ------------------------------------------------------------------------------------ figures, as matplotlib sees them
def fly_in_run(keeping_error_m: float, steps: int = 150) -> Recording:
    """Five vehicles, the followers flying in from 7 m off and then off their place by ``keeping_error_m``
    (radially) in the keeping phase; the leader solves at 0 (initial) and every 7 steps, the followers first
    at step 2 (first_plan), then on deviation."""
    ids = (1, 2, 3, 4, 5)
    states = formation_states(steps, ids)
    t = np.arange(steps + 1) * DT
    for v in range(1, len(ids)):
        rel = relative(states, v)
        unit = rel / np.linalg.norm(rel, axis=1, keepdims=True)
        out = 7.0 * np.exp(-t / 2.0) + keeping_error_m * (t >= 10.0) * np.sin(t + v)
        states[:, v, list(POS)] += unit * out[:, None]
    tel = {"triggered": np.zeros((steps, 5), dtype=bool), "reason": np.full((steps, 5), "", dtype=object),
           "solve_ms": np.full((steps, 5), 8.0)}
    for k in range(0, steps, 7):
        tel["triggered"][k, 0], tel["reason"][k, 0] = True, "initial" if k == 0 else "max_interval"
    tel["triggered"][2, 1:], tel["reason"][2, 1:] = True, "first_plan"
    for k in range(9, steps, 5):
        tel["triggered"][k, 1:], tel["reason"][k, 1:] = True, "deviation"
    return build(make_info(steps=steps, ids=ids), states, **tel)


def _legend_beside(fig, ax) -> tuple[list[str], bool]:
    """The legend's entries, and whether it lies right of the axes (covering none of the data)."""
    fig.canvas.draw()
    legend = ax.get_legend()
    return [t.get_text() for t in legend.get_texts()], legend.get_window_extent().x0 >= ax.get_window_extent().x1


def test_the_comparison_figure_has_a_keeping_phase_panel_scaled_to_it() -> None:
    from orchestrator.results.plots import plot_compare_distance, plot_compare_shape

    runs = {"calm": fly_in_run(0.05), "loose": fly_in_run(0.4)}
    fig = plot_compare_distance(runs)
    whole, keep = fig.axes[:2]
    assert whole.get_ylim()[1] > 5.0  # the fly-in
    assert keep.get_xlim() == pytest.approx((20.0, 30.0))  # the keeping phase alone
    lo, hi = keep.get_ylim()
    assert -1.0 < lo < -0.4 and 0.4 < hi < 1.0  # scaled to it: the 0.4 m errors and the paper's range, not 7 m
    assert _legend_beside(fig, keep) == (["calm", "loose", "paper's range"], True)
    assert "keeping phase from 20 s" in _legend_beside(fig, whole)[0]
    shape = plot_compare_shape(runs)
    assert shape.axes[1].get_ylim()[1] < 1.0 and shape.axes[1].get_legend().get_title().get_text() == "controller"


def test_the_trigger_figure_keys_every_reason_and_the_agents_beside_the_rows() -> None:
    from orchestrator.results.plots import plot_top_view, plot_triggers

    rec = fly_in_run(0.05)
    fig = plot_triggers(rec)
    solves, times = fig.axes[:2]
    assert _legend_beside(fig, solves) == (["initial", "first_plan", "deviation", "max_interval"], True)
    assert solves.get_legend().get_title().get_text() == "trigger reason"
    assert solves.get_ylim() == (-0.5, 4.5)  # every agent's row, 5 the top one
    assert _legend_beside(fig, times) == (["1", "2", "3", "4", "5"], True)
    assert times.get_legend().get_title().get_text() == "agent"
    top = plot_top_view(rec)
    entries, beside = _legend_beside(top, top.axes[0])
    assert beside and entries[-1] == "leader reference"  # off the vehicles' starts
