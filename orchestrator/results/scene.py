"""A run as Foxglove sees it: the channels, and what one step of a recording logs on them.

The same :class:`Scene` feeds ``run.mcap`` (:func:`write_mcap`, after the run or from an older run folder) and
the live WebSocket view (``up --live``): a Foxglove context binds the channels to whichever sink it has.
Message times are simulated time (step k at k Δt), so a lockstep run replays at its true speed.

Channels (world frame ``world``, ENU, z up, as the model's; vehicle i's body frame ``vehicle_i``):

- ``/tf`` (``FrameTransforms``): every vehicle's pose, each step.
- ``/vehicle/<i>/pose`` (``PoseInFrame``): vehicle i's pose, each step.
- ``/vehicle/<i>/state`` (JSON): velocity, attitude, rates, thrusts, the reference, whether it solved, the
  trigger's deviation, the agent's mode (tracking, silent, holding, ...), each step (for plots).
- ``/vehicles`` (``SceneUpdate``): a marker per vehicle, locked to its body frame (once).
- ``/reference`` (``SceneUpdate``): the leader's reference ξ_r, as a point and its last 10 s as a line.
- ``/plans`` (``SceneUpdate``): each vehicle's latest broadcast plan ξ_i^b of (5) from the current step on, the
  genuine prediction solid and the padding faint, fading with the plan's age; so one sees the plans move and age.
- ``/links`` (JSON): each link message at its delivery step (a dropped one at its send step): src, dst, seq,
  sent and delivered step, delay.
- ``/triggers`` (JSON): each solve with its trigger reason (7)-(8).
- ``/formation`` (JSON): each follower's distance and shape error, and the largest |distance error|.
- ``/conflicts`` (``SceneUpdate``, issue 20): a red line between every pair closer than the collision distance
  (a near miss), and a red sphere around every vehicle whose agent predicts a conflict with a held plan or flies
  the braking manoeuvre; each lives one step.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    Duration,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from common.config import ConfigError
from network.wire import LinkRecordMessage
from orchestrator.results.metrics import FormationErrors, formation_errors
from orchestrator.results.record import PlanRecord, Recording, RunInfo
from plant.model import POS, attitude_quaternion

WORLD = "world"
REFERENCE_TRAIL_S = 10.0  # how much of the leader's reference the /reference line shows
PLAN_FADE_STEPS = 10  # a plan this many steps old is drawn at the faintest
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))

_NUMBER = {"type": ["number", "null"]}
_XYZ = {"type": "object", "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER}}
STATE_SCHEMA = {"type": "object", "properties": {
    "t_s": _NUMBER, "velocity_mps": _XYZ, "attitude_rad": {"type": "object", "properties": {
        "roll": _NUMBER, "pitch": _NUMBER, "yaw": _NUMBER}}, "rates_radps": _XYZ,
    "thrust_n": {"type": "array", "items": _NUMBER}, "reference_m": _XYZ, "solved": {"type": "boolean"},
    "deviation": _NUMBER, "mode": {"type": "string"}}}
LINK_SCHEMA = {"type": "object", "properties": {
    "src": {"type": "integer"}, "dst": {"type": "integer"}, "seq": {"type": "integer"},
    "sent_step": {"type": "integer"}, "delivered_step": {"type": ["integer", "null"]}, "dropped": {"type": "boolean"},
    "delay_steps": {"type": ["integer", "null"]}, "delay_ms": _NUMBER}}
TRIGGER_SCHEMA = {"type": "object", "properties": {
    "vehicle": {"type": "integer"}, "step": {"type": "integer"}, "reason": {"type": "string"}}}
FORMATION_SCHEMA = {"type": "object", "properties": {
    "t_s": _NUMBER, "max_abs_distance_error_m": _NUMBER, "followers": {"type": "array", "items": {
        "type": "object", "properties": {"id": {"type": "integer"}, "distance_error_m": _NUMBER,
                                         "shape_error_m": _NUMBER}}}}}


def _json_channel(topic: str, name: str, schema: dict[str, Any], context: foxglove.Context) -> foxglove.Channel:
    """A JSON channel with a named schema (an unnamed one gets a random name, which tools cannot recognise)."""
    return foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                          data=json.dumps(schema).encode()),
                            message_encoding="json", context=context)


def _num(value: float) -> float | None:
    """JSON has no NaN: a missing sample is null."""
    return None if not math.isfinite(value) else float(value)


def _stamp(t_s: float) -> Timestamp:
    ns = round(t_s * 1e9)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _color(vehicle_index: int, alpha: float = 1.0) -> Color:
    r, g, b = PALETTE[vehicle_index % len(PALETTE)]
    return Color(r=r, g=g, b=b, a=alpha)


def _points(xyz: np.ndarray) -> list[Point3]:
    return [Point3(x=x, y=y, z=z) for x, y, z in xyz.tolist()]  # tolist: Python floats, 3x faster than rows


def vehicle_frame(vehicle_id: int) -> str:
    """The body frame of a vehicle in /tf."""
    return f"vehicle_{vehicle_id}"


class Scene:
    """The channels of one run in a Foxglove context, and the logging of its steps in order."""

    def __init__(self, info: RunInfo, context: foxglove.Context) -> None:
        self.info = info
        self._tf = FrameTransformsChannel("/tf", context=context)
        self._pose = {v: PoseInFrameChannel(f"/vehicle/{v}/pose", context=context) for v in info.vehicle_ids}
        self._state = {v: _json_channel(f"/vehicle/{v}/state", "edmpc.VehicleState", STATE_SCHEMA, context)
                       for v in info.vehicle_ids}
        self._vehicles = SceneUpdateChannel("/vehicles", context=context)
        self._reference = SceneUpdateChannel("/reference", context=context)
        self._plans = SceneUpdateChannel("/plans", context=context)
        self._links = _json_channel("/links", "edmpc.LinkMessage", LINK_SCHEMA, context)
        self._triggers = _json_channel("/triggers", "edmpc.Trigger", TRIGGER_SCHEMA, context)
        self._formation = _json_channel("/formation", "edmpc.FormationErrors", FORMATION_SCHEMA, context)
        self._conflicts = SceneUpdateChannel("/conflicts", context=context)
        self._latest: dict[int, PlanRecord] = {}
        self._markers_sent = False

    def log_step(self, rec: Recording, k: int, errors: FormationErrors, row: int,
                 plans: Iterable[PlanRecord] = (), links: Iterable[LinkRecordMessage] = ()) -> None:
        """Log step k of ``rec``: ``errors`` holds its formation errors in row ``row``; ``plans`` are the plans
        broadcast at k and ``links`` the link messages that ended at k (delivered or dropped)."""
        info = self.info
        t = k * info.dt_s
        ns, stamp = round(t * 1e9), _stamp(t)
        if not self._markers_sent:
            self._log_markers(ns, stamp)
        transforms = []
        for v, vid in enumerate(info.vehicle_ids):
            if not rec.state_seen[k, v]:
                continue
            xi = rec.states[k, v]
            qx, qy, qz, qw = attitude_quaternion(xi[6], xi[8], xi[10])
            position, rotation = (float(xi[0]), float(xi[2]), float(xi[4])), Quaternion(x=qx, y=qy, z=qz, w=qw)
            transforms.append(FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=vehicle_frame(vid),
                                             translation=Vector3(x=position[0], y=position[1], z=position[2]),
                                             rotation=rotation))
            pose = Pose(position=Vector3(x=position[0], y=position[1], z=position[2]), orientation=rotation)
            self._pose[vid].log(PoseInFrame(timestamp=stamp, frame_id=WORLD, pose=pose), log_time=ns)
            self._state[vid].log(self._state_message(rec, k, v, t), log_time=ns)
        if transforms:
            self._tf.log(FrameTransforms(transforms=transforms), log_time=ns)
        for plan in plans:
            self._latest[plan.sender] = plan
        self._log_plans(k, ns, stamp)
        self._log_reference(rec, k, ns, stamp)
        self._log_conflicts(rec, k, ns, stamp)
        if k < info.steps:
            for v, vid in enumerate(info.vehicle_ids):
                if rec.triggered[k, v]:
                    self._triggers.log({"vehicle": vid, "step": k, "reason": str(rec.reasons[k, v])}, log_time=ns)
        for link in links:
            dropped = link.delivered_step < 0
            self._links.log({"src": link.src, "dst": link.dst, "seq": link.plan_seq, "sent_step": link.sent_step,
                             "delivered_step": None if dropped else link.delivered_step, "dropped": dropped,
                             "delay_steps": None if dropped else link.delivered_step - link.sent_step,
                             "delay_ms": _num(link.delay_ms)}, log_time=ns)
        followers = [{"id": f, "distance_error_m": _num(errors.distance_error_m[row, c]),
                      "shape_error_m": _num(errors.shape_error_m[row, c])} for c, f in enumerate(errors.followers)]
        worst = np.abs(errors.distance_error_m[row])
        self._formation.log({"t_s": t, "followers": followers,
                             "max_abs_distance_error_m": _num(float(np.max(worst))) if worst.size else None},
                            log_time=ns)

    def _state_message(self, rec: Recording, k: int, v: int, t: float) -> dict[str, Any]:
        xi = rec.states[k, v]
        acted = k < self.info.steps
        ref = rec.reference[k, v] if acted else np.full(12, np.nan)
        return {
            "t_s": t,
            "velocity_mps": {"x": _num(xi[1]), "y": _num(xi[3]), "z": _num(xi[5])},
            "attitude_rad": {"roll": _num(xi[6]), "pitch": _num(xi[8]), "yaw": _num(xi[10])},
            "rates_radps": {"x": _num(xi[7]), "y": _num(xi[9]), "z": _num(xi[11])},
            "thrust_n": [_num(f) for f in rec.thrust[k, v]] if acted else [],
            "reference_m": {"x": _num(ref[0]), "y": _num(ref[2]), "z": _num(ref[4])},
            "solved": bool(acted and rec.triggered[k, v]),
            "deviation": _num(rec.telemetry["deviation"][k, v]) if acted else None,
            "mode": str(rec.modes[k, v]) if acted else "",
        }

    def _log_markers(self, ns: int, stamp: Timestamp) -> None:
        entities = [SceneEntity(timestamp=stamp, frame_id=vehicle_frame(vid), id=f"vehicle/{vid}", frame_locked=True,
                                cubes=[CubePrimitive(size=Vector3(x=0.4, y=0.4, z=0.1), color=_color(v))])
                    for v, vid in enumerate(self.info.vehicle_ids)]
        self._vehicles.log(SceneUpdate(entities=entities), log_time=ns)
        self._markers_sent = True

    def _log_plans(self, k: int, ns: int, stamp: Timestamp) -> None:
        entities = []
        for v, vid in enumerate(self.info.vehicle_ids):
            plan = self._latest.get(vid)
            if plan is None:
                continue
            age = k - plan.k
            first = min(age, len(plan.positions) - 1)  # the samples still ahead of the plan's own clock
            alpha = max(0.25, 1.0 - age / PLAN_FADE_STEPS)
            lines = []
            genuine = plan.positions[first:plan.genuine]
            padding = plan.positions[max(first, plan.genuine - 1):]
            if len(genuine) > 1:
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.06,
                                           points=_points(genuine), color=_color(v, alpha)))
            if len(padding) > 1:
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03,
                                           points=_points(padding), color=_color(v, 0.3 * alpha)))
            metadata = [KeyValuePair(key="seq", value=str(plan.seq)), KeyValuePair(key="age_steps", value=str(age)),
                        KeyValuePair(key="broadcast_step", value=str(plan.k))]
            entities.append(SceneEntity(timestamp=stamp, frame_id=WORLD, id=f"plan/{vid}", lines=lines,
                                        metadata=metadata))
        if entities:
            self._plans.log(SceneUpdate(entities=entities), log_time=ns)

    def _log_conflicts(self, rec: Recording, k: int, ns: int, stamp: Timestamp) -> None:
        info = self.info
        d = info.collision_distance_m
        life = Duration(sec=int(info.dt_s), nsec=round((info.dt_s % 1) * 1e9))
        seen = [v for v in range(len(info.vehicle_ids)) if rec.state_seen[k, v]]
        pos = rec.states[k][:, list(POS)]
        entities = []
        for n, a in enumerate(seen):
            for b in seen[n + 1:]:
                gap = float(np.linalg.norm(pos[a] - pos[b]))
                if gap < d:
                    ida, idb = info.vehicle_ids[a], info.vehicle_ids[b]
                    entities.append(SceneEntity(
                        timestamp=stamp, frame_id=WORLD, id=f"pair/{ida}-{idb}", lifetime=life,
                        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.06,
                                             points=_points(pos[[a, b]]), color=Color(r=0.9, g=0.1, b=0.1, a=1.0))],
                        metadata=[KeyValuePair(key="distance_m", value=f"{gap:.3f}")]))
        if k < info.steps:
            for v in seen:
                conflict = rec.telemetry["conflict_m"][k, v]
                if (np.isfinite(conflict) and conflict >= 0) or rec.modes[k, v] == "braking":
                    here = Pose(position=Vector3(x=float(pos[v, 0]), y=float(pos[v, 1]), z=float(pos[v, 2])),
                                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
                    entities.append(SceneEntity(
                        timestamp=stamp, frame_id=WORLD, id=f"conflict/{info.vehicle_ids[v]}", lifetime=life,
                        spheres=[SpherePrimitive(pose=here, size=Vector3(x=2 * d, y=2 * d, z=2 * d),
                                                 color=Color(r=0.9, g=0.1, b=0.1, a=0.35))],
                        metadata=[KeyValuePair(key="mode", value=str(rec.modes[k, v])),
                                  KeyValuePair(key="predicted_m", value=f"{conflict:.3f}")]))
        if entities:
            self._conflicts.log(SceneUpdate(entities=entities), log_time=ns)

    def _log_reference(self, rec: Recording, k: int, ns: int, stamp: Timestamp) -> None:
        info = self.info
        leader = rec.index(info.leader_id)
        first = max(0, k - round(REFERENCE_TRAIL_S / info.dt_s))
        trail = rec.reference[first:min(k + 1, info.steps), leader][:, list(POS)]
        trail = trail[np.isfinite(trail).all(axis=1)]
        if not len(trail):
            return
        here = Pose(position=Vector3(x=float(trail[-1, 0]), y=float(trail[-1, 1]), z=float(trail[-1, 2])),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        entity = SceneEntity(timestamp=stamp, frame_id=WORLD, id="reference/leader",
                             spheres=[SpherePrimitive(pose=here, size=Vector3(x=0.25, y=0.25, z=0.25),
                                                      color=Color(r=0.0, g=0.0, b=0.0, a=0.8))],
                             lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03,
                                                  points=_points(trail), color=Color(r=0.0, g=0.0, b=0.0, a=0.5))]
                             if len(trail) > 1 else [])
        self._reference.log(SceneUpdate(entities=[entity]), log_time=ns)


def link_end_step(link: LinkRecordMessage) -> int:
    """The step a link message is logged at: its delivery, or its send step if it was dropped."""
    return link.delivered_step if link.delivered_step >= 0 else link.sent_step


def log_recording(scene: Scene, rec: Recording) -> int:
    """Log every recorded step of ``rec`` in order; returns the number of steps."""
    n = rec.steps_recorded
    errors = formation_errors(rec)
    plans: dict[int, list[PlanRecord]] = defaultdict(list)
    for plan in sorted(rec.plans.values(), key=lambda p: (p.k, p.sender, p.seq)):
        plans[plan.k].append(plan)
    links: dict[int, list[LinkRecordMessage]] = defaultdict(list)
    for link in rec.link_records():
        links[min(link_end_step(link), n)].append(link)
    for k in range(n + 1):
        scene.log_step(rec, k, errors, k, plans.get(k, ()), links.get(k, ()))
    return n + 1


def write_mcap(run_dir: Path, rec: Recording, manifest: dict[str, Any]) -> Path:
    """``run.mcap``: the whole recording on the scene's channels, the manifest as metadata."""
    path = Path(run_dir) / "run.mcap"
    context = foxglove.Context()
    with foxglove.open_mcap(path, allow_overwrite=True, context=context) as writer:
        writer.write_metadata("manifest", {"json": json.dumps(manifest, sort_keys=True)})
        writer.write_metadata("run", {key: str(manifest.get(key)) for key in
                                      ("run_id", "controller", "plant", "clock", "seed", "status")})
        log_recording(Scene(rec.info, context), rec)
    return path


def foxglove_layout(info: RunInfo) -> str:
    """A Foxglove layout for the scene (JSON): the 3D view with the vehicles, their plans and the leader's
    reference; the followers' distance and shape errors (Fig. 6); the link messages with their delays."""
    from foxglove import layouts as fl

    scene_topics = {topic: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
                    for topic in ("/vehicles", "/plans", "/reference", "/conflicts")}
    three_d = fl.ThreeDeePanel(title="Formation", config=fl.ThreeDeeConfig(
        follow_tf=WORLD, fixed_frame=WORLD, topics=scene_topics,  # type: ignore[arg-type]
        camera_state=fl.ThreeDeeCameraState(distance=45.0, perspective=True, phi=55.0, target=(0.0, 0.0, 5.0))))

    def errors(field: str, title: str) -> fl.PlotPanel:
        series = [fl.PlotSeries(value=f"/formation.followers[:]{{id=={f}}}.{field}", label=f"vehicle {f}",
                                enabled=True, timestamp_method="receiveTime") for f in info.followers]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True, is_synced=True,
                                                              y_axis_label="m"))

    distance, shape = errors("distance_error_m", "Distance error"), errors("shape_error_m", "Shape error")
    links = fl.TablePanel(title="Link messages (delays)", config=fl.TableConfig(topic_path="/links"))
    plots = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=distance), fl.SplitItem(content=shape),
                                                         fl.SplitItem(content=links)])
    content = fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=3, content=three_d),
                                                        fl.SplitItem(proportion=2, content=plots)])
    return fl.Layout(content=content).to_json()


class LiveView:
    """``up --live``: the scene served over Foxglove's WebSocket protocol while the run goes.

    :meth:`update` logs every step the recording has completed since the last call, with the plans broadcast at
    those steps and the link messages recorded since (a link record can arrive after its step was shown: it is
    shown at the step being logged then).
    """

    def __init__(self, info: RunInfo, host: str = "127.0.0.1", port: int = 8765, name: str = "edmpc-sil") -> None:
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._context,
                                                capabilities=[foxglove.Capability.Time])
        except Exception as exc:  # the SDK raises its own error type for a port in use
            raise ConfigError("--live-port", f"cannot serve the live view on {host}:{port}: {exc}") from None
        self.host = host
        self.scene = Scene(info, self._context)
        self._next = 0
        self._plans_shown: set[tuple[int, int]] = set()
        self._links_shown: set[tuple[int, int, int]] = set()

    @property
    def url(self) -> str:
        """Where a Foxglove client connects."""
        return f"ws://{self.host}:{self.server.port}"

    def update(self, rec: Recording) -> int:
        """Log the steps completed since the last call; returns how many."""
        if not rec.state_seen[0].all():
            return 0
        n = rec.steps_recorded
        if n < self._next:
            return 0
        errors = formation_errors(rec)
        new_plans: dict[int, list[PlanRecord]] = defaultdict(list)
        for key, plan in sorted(rec.plans.items(), key=lambda item: (item[1].k, item[0])):
            if key not in self._plans_shown and plan.k <= n:
                new_plans[max(plan.k, self._next)].append(plan)
                self._plans_shown.add(key)
        new_links: dict[int, list[LinkRecordMessage]] = defaultdict(list)
        for key, link in list(rec.links.items()):
            if key not in self._links_shown and link_end_step(link) <= n:
                new_links[max(link_end_step(link), self._next)].append(link)
                self._links_shown.add(key)
        for k in range(self._next, n + 1):
            self.scene.log_step(rec, k, errors, k, new_plans.get(k, ()), new_links.get(k, ()))
            self.server.broadcast_time(round(k * rec.info.dt_s * 1e9))
        shown, self._next = n + 1 - self._next, n + 1
        return shown

    def close(self) -> None:
        """Stop the server."""
        self.server.stop()


__all__ = ["LiveView", "foxglove_layout", "Scene", "link_end_step", "log_recording", "vehicle_frame", "write_mcap"]


# python -m orchestrator.results.scene > orchestrator/results/foxglove-layout.json (the paper's vehicles)
if __name__ == "__main__":
    from orchestrator.scenarios import load_scenario, resolve

    print(json.dumps(json.loads(foxglove_layout(resolve(load_scenario("paper")).info)), indent=2))
