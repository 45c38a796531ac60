"""``up --live``: a WebSocket client (Foxglove's protocol) subscribes while the run goes and receives poses."""

from __future__ import annotations

import base64
import csv
import json
import struct
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from tests.conftest import wait_for

pytestmark = pytest.mark.integration

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # server binary opcode: subscription id (u32), log time (u64), payload


def protobuf_class(channel: dict[str, Any]) -> Any:
    """The message class of an advertised protobuf channel, from its FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def test_a_websocket_client_receives_the_poses_while_the_run_goes(cli, tmp_path: Path) -> None:
    run_dir = tmp_path / "live"
    # paced at 2x: the 10 s run takes 5 s of wall time, in which the client connects and listens
    up = cli("up", "--live", "--live-port", "0", "--live-rtf", "2", "--duration", "10", "--quiet", out=run_dir)
    url = wait_for(lambda: (up.manifest() or {}).get("live", {}).get("url"), 60, "the live view's url in the manifest")
    poses: list[tuple[int, tuple[float, float, float]]] = []
    states: list[dict[str, Any]] = []
    with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30, max_size=None) as ws:
        channels: dict[str, dict[str, Any]] = {}
        while not {"/vehicle/1/pose", "/vehicle/1/state"} <= set(channels):
            msg = json.loads(ws.recv(timeout=30))
            if msg.get("op") == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        pose_cls = protobuf_class(channels["/vehicle/1/pose"])
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": channels["/vehicle/1/pose"]["id"]},
            {"id": 2, "channelId": channels["/vehicle/1/state"]["id"]}]}))
        while len(poses) < 5 or len(states) < 5:
            frame = ws.recv(timeout=30)
            if isinstance(frame, str) or frame[0] != MESSAGE_DATA:
                continue
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            payload = frame[13:]
            if sub == 1:
                p = pose_cls.FromString(payload).pose.position
                poses.append((log_time, (p.x, p.y, p.z)))
            elif sub == 2:
                states.append(json.loads(payload))
    assert up.wait(300) == 0, up.output()[-3000:]
    times = [t for t, _ in poses]
    assert times == sorted(times) and len(set(times)) == len(times)
    # what the client saw is what the run recorded, at the simulated time of its step
    recorded = {}
    with (run_dir / "timeseries.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            if row["vehicle"] == "1" and row["x"]:
                recorded[round(float(row["t_s"]) * 1e9)] = (float(row["x"]), float(row["y"]), float(row["z"]))
    for t, xyz in poses:
        assert recorded[t] == pytest.approx(xyz, abs=1e-12)
    assert all({"velocity_mps", "thrust_n", "solved"} <= set(s) for s in states)


def test_a_paced_live_run_gives_the_unpaced_result(cli, tmp_path: Path) -> None:
    """The pace only holds the lockstep clock back: the metrics are those of a run without it."""
    paced = cli("up", "--live", "--live-port", "0", "--live-rtf", "4", "--duration", "8", "--quiet",
                out=tmp_path / "paced")
    plain = cli("up", "--duration", "8", "--quiet", out=tmp_path / "plain")
    assert paced.wait(300) == 0 and plain.wait(300) == 0
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("paced", "plain"))
    # It was held back: the plant integrates the last of the 80 steps no earlier than 80 Δt / 4 = 2 s after the
    # start, which falls between the orchestrator's t_up and t_end, so startup_s + wall_s bounds it exactly.
    # wall_s alone starts at the orchestrator's first sight of step 0, which its polling can delay (1.88 s once).
    timing = a.pop("timing")
    assert timing["startup_s"] + timing["wall_s"] >= 8 / 4
    assert timing["wall_s"] >= 8 / 4 - 0.5  # an unpaced 8 s run takes about 0.3 s
    b.pop("timing")
    assert a == b
