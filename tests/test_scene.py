"""run.mcap read back with the mcap reader: channels, schemas, counts, times and poses against the recording."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from orchestrator.processes.harness import run_in_memory
from orchestrator.results.record import Recording, load_run, save_run
from orchestrator.results.scene import write_mcap
from orchestrator.scenarios import load_scenario, resolve

pytestmark = pytest.mark.closed_loop


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Recording]:
    """A 12 s paper run under τ ∈ [1, 4] with loss (so some link messages drop), saved with its run.mcap."""
    sc = load_scenario("paper", duration_s=12.0, delay_profile="uniform:min=1,max=4+loss:p=0.2")
    rec = run_in_memory(resolve(sc))
    folder = tmp_path_factory.mktemp("scene")
    save_run(rec, folder)
    manifest = {"run_id": "scene-test", "controller": sc.controller, "status": "completed", "seed": sc.seed}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    write_mcap(folder, rec, manifest)
    return folder, rec


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Any:
        return json.loads if message_encoding == "json" else None


def read(path: Path) -> tuple[dict[str, Any], list[tuple[str, str, int, Any]], dict[str, dict[str, str]]]:
    """(summary's channels by topic → schema name, [(topic, schema name, log time, decoded)], metadata)."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        channels = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        messages = []
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            messages.append((channel.topic, schema.name, message.log_time, decoded))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return channels, messages, metadata


def test_the_channels_and_their_schemas(run_folder: tuple[Path, Recording]) -> None:
    folder, rec = run_folder
    channels, _, metadata = read(folder / "run.mcap")
    ids = rec.info.vehicle_ids
    assert channels == {
        "/tf": "foxglove.FrameTransforms", "/vehicles": "foxglove.SceneUpdate", "/reference": "foxglove.SceneUpdate",
        "/plans": "foxglove.SceneUpdate", "/links": "edmpc.LinkMessage", "/triggers": "edmpc.Trigger",
        "/formation": "edmpc.FormationErrors", "/conflicts": "foxglove.SceneUpdate",
        **{f"/vehicle/{v}/pose": "foxglove.PoseInFrame" for v in ids},
        **{f"/vehicle/{v}/state": "edmpc.VehicleState" for v in ids},
    }
    assert json.loads(metadata["manifest"]["json"])["run_id"] == "scene-test"
    assert metadata["run"]["controller"] == rec.info.controller


def test_counts_equal_the_recording_and_times_are_simulated_and_monotone(run_folder) -> None:
    folder, rec = run_folder
    _, messages, _ = read(folder / "run.mcap")
    n, dt_ns = rec.steps_recorded, round(rec.info.dt_s * 1e9)
    counts = Counter(topic for topic, *_ in messages)
    for v, vid in enumerate(rec.info.vehicle_ids):
        seen = int(rec.state_seen[: n + 1, v].sum())
        assert counts[f"/vehicle/{vid}/pose"] == counts[f"/vehicle/{vid}/state"] == seen
    assert counts["/tf"] == counts["/formation"] == n + 1
    assert counts["/triggers"] == int(rec.triggered[:n].sum())
    assert counts["/links"] == len(rec.links) and any(not m.delivered_step >= 0 for m in rec.links.values())
    assert counts["/vehicles"] == 1
    times = [t for _, _, t, _ in messages]
    assert times == sorted(times), "messages are not in log-time order"
    assert times[0] == 0 and times[-1] == n * dt_ns
    assert all(t % dt_ns == 0 for t in times), "a message off the step grid: not simulated time"
    # each trigger is logged at its step, with the reason the recording has
    for topic, _, t, message in messages:
        if topic == "/triggers":
            m = message
            assert rec.reasons[t // dt_ns, rec.index(m["vehicle"])] == m["reason"] and m["step"] == t // dt_ns


def test_poses_equal_the_timeseries_csv(run_folder) -> None:
    folder, rec = run_folder
    _, messages, _ = read(folder / "run.mcap")
    dt_ns = round(rec.info.dt_s * 1e9)
    expected: dict[tuple[int, int], tuple[float, float, float]] = {}
    with (folder / "timeseries.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            if row["x"]:
                expected[(int(row["step"]), int(row["vehicle"]))] = (float(row["x"]), float(row["y"]), float(row["z"]))
    seen = {}
    for topic, _, t, message in messages:
        if topic.endswith("/pose"):
            vid = int(topic.split("/")[2])
            p = message.pose.position
            assert message.frame_id == "world"
            seen[(t // dt_ns, vid)] = (p.x, p.y, p.z)
    assert seen == expected


def test_the_plans_move_and_age(run_folder) -> None:
    """/plans shows each vehicle's latest plan from the current step on; its age grows until the next one."""
    folder, rec = run_folder
    _, messages, _ = read(folder / "run.mcap")
    dt_ns = round(rec.info.dt_s * 1e9)
    ages: dict[str, list[tuple[int, int, int]]] = defaultdict(list)
    for topic, _, t, message in messages:
        if topic == "/plans":
            for entity in message.entities:
                meta = {kv.key: int(kv.value) for kv in entity.metadata}
                ages[entity.id].append((t // dt_ns, meta["broadcast_step"], meta["age_steps"]))
                first = entity.lines[0].points[0] if entity.lines else None
                plan = rec.plans[(int(entity.id.split("/")[1]), meta["seq"])]
                sample = min(meta["age_steps"], len(plan.positions) - 1)
                assert first is not None and np.allclose([first.x, first.y, first.z], plan.positions[sample])
    assert set(ages) == {f"plan/{sender}" for sender, _ in rec.plans} and len(ages) >= 3
    for series in ages.values():
        assert all(k - sent == age >= 0 for k, sent, age in series)
        assert max(age for *_, age in series) > 0


def test_report_writes_run_mcap_for_an_older_run_folder(run_folder, tmp_path: Path) -> None:
    """A run folder from before plans.npz and run.mcap: `report` writes run.mcap, with no plans to show."""
    folder, rec = run_folder
    old = tmp_path / "old"
    old.mkdir()
    for name in ("timeseries.csv", "messages.csv", "recording.json", "manifest.json"):
        (old / name).write_bytes((folder / name).read_bytes())
    assert load_run(old).plans == {}
    out = subprocess.run([sys.executable, "-m", "orchestrator", "report", str(old)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    _, messages, _ = read(old / "run.mcap")
    counts = Counter(topic for topic, *_ in messages)
    assert counts["/plans"] == 0 and counts["/tf"] == rec.steps_recorded + 1


def test_the_layout_file_is_the_scene_s_and_names_only_its_channels(run_folder) -> None:
    """orchestrator/results/foxglove-layout.json is what foxglove_layout makes for the paper scenario (regenerate it
    with ``python -m orchestrator.results.scene``), and every topic it shows is a channel of run.mcap."""
    from orchestrator.results.scene import foxglove_layout

    folder, _ = run_folder
    layout = Path(__file__).parents[1] / "orchestrator" / "results" / "foxglove-layout.json"
    committed = json.loads(layout.read_text())
    assert committed == json.loads(foxglove_layout(resolve(load_scenario("paper")).info))
    channels, _, _ = read(folder / "run.mcap")

    def topics(node: Any) -> set[str]:  # every "/topic..." string and "/topic" key, up to its message path
        if isinstance(node, dict):
            return set().union(*(topics(v) for v in node.values()), {k for k in node if k.startswith("/")})
        if isinstance(node, list):
            return set().union(*(topics(v) for v in node)) if node else set()
        return {node.split(".", 1)[0]} if isinstance(node, str) and node.startswith("/") else set()

    shown = topics(committed)
    assert shown == {"/plans", "/vehicles", "/reference", "/conflicts", "/formation", "/links"}
    assert shown <= set(channels)


def test_near_misses_are_marked_on_conflicts_exactly_where_the_pair_is_closer_than_the_collision_distance(
        run_folder) -> None:
    """/conflicts (issue 20): a red line per pair closer than collision_distance_m, at those steps only."""
    folder, rec = run_folder
    _, messages, _ = read(folder / "run.mcap")
    dt_ns = round(rec.info.dt_s * 1e9)
    marked = {(t // dt_ns, e.id) for topic, _, t, m in messages if topic == "/conflicts" for e in m.entities
              if e.id.startswith("pair/")}
    ids, pos, d = rec.info.vehicle_ids, rec.states[:, :, [0, 2, 4]], rec.info.collision_distance_m
    close = {(k, f"pair/{ids[a]}-{ids[b]}") for k in range(rec.steps_recorded + 1)
             for a in range(len(ids)) for b in range(a + 1, len(ids)) if np.linalg.norm(pos[k, a] - pos[k, b]) < d}
    assert close and marked == close  # the fly-in of paper's edmpc comes within 0.4 m
