"""The recording of a run: what the plant, the agents and the network report, as arrays; writers and a loader.

A run folder holds three files written by :func:`save_run` and read back by :func:`load_run`:

- ``timeseries.csv``: one row per step k = 0..n and vehicle: ``step, t_s, vehicle``, the 12 states
  (``x, vx, y, vy, z, vz, phi, dphi, theta, dtheta, psi, dpsi``), ``F1..F4``, ``ref_*`` (12),
  ``triggered`` (0/1), ``reason``, ``mode`` (what the agent's reference rests on: ``tracking``, ``silent``,
  ``holding``, ...; empty in folders older than the column). The last row of each vehicle (step n) carries
  the final state only; every cell of a sample that never arrived is empty.
- ``messages.csv``: one row per link message: ``src, dst, seq, sent_step, delivered_step`` (empty if dropped),
  ``dropped`` (0/1), ``delay_steps`` (empty if dropped), ``delay_ms``.
- ``recording.json``: the :class:`RunInfo`, ``steps_recorded``, ``timing``, the final counters of every
  :class:`StatusMessage`, and per agent the telemetry fields that are not in the CSV (lists over
  k = 0..n−1, null where missing).
- ``plans.npz``: every broadcast plan's predicted positions (:class:`PlanRecord`): arrays ``sender``, ``seq``,
  ``k``, ``genuine`` (one entry per plan), ``start`` (where each plan's rows begin) and ``positions`` (rows of
  x, y, z). Older run folders have none; they load with no plans.

Floats are written in Python's shortest round-trip form, so a loaded recording yields the same metrics.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import LeaderPath
from common.config import check
from network.wire import ClockMessage, ControlMessage, LinkRecordMessage, Message, PlanMessage, StatusMessage
from plant.model import NU, NX

logger = logging.getLogger(__name__)

STATE_NAMES = ("x", "vx", "y", "vy", "z", "vz", "phi", "dphi", "theta", "dtheta", "psi", "dpsi")
THRUST_NAMES = ("F1", "F2", "F3", "F4")
REFERENCE_NAMES = tuple(f"ref_{name}" for name in STATE_NAMES)
TIMESERIES_COLUMNS = ("step", "t_s", "vehicle", *STATE_NAMES, *THRUST_NAMES, *REFERENCE_NAMES,
                      "triggered", "reason", "mode")
MESSAGE_COLUMNS = ("src", "dst", "seq", "sent_step", "delivered_step", "dropped", "delay_steps", "delay_ms")
FLAG_FIELDS = ("solver_failed", "consistency_slack", "terminal_violation", "margin_capped")
INT_FIELDS = ("iterations", "plan_age_max", "broadcast_bytes", "rejected", "discarded", "separation_rows",
              "separation_active")
FLOAT_FIELDS = ("solve_ms", "plan_age_mean", "padding_fraction", "deviation", "separation_slack_m", "conflict_m")
EXTRA_FIELDS = FLAG_FIELDS + INT_FIELDS + FLOAT_FIELDS
FORMAT = "edmpc-recording/1"


@dataclass(frozen=True)
class RunInfo:
    """What the recorder and the metrics need to know about a run.

    Attributes:
        controller: ``edmpc``, ``dmpc`` or ``decoupled``.
        dt_s: sampling period Δt (s).
        steps: K, the number of control steps (states are recorded at k = 0..K).
        vehicle_ids: vehicle ids in recording order (1 = leader).
        leader_id: the leader's id.
        offsets_m: e_i, Table 2 offsets relative to the leader in the formation frame (m); the leader's is 0.
        leader_path: the leader's predefined reference path.
        frame_min_speed_mps: below this horizontal speed the path frame is held (m/s).
        links: directed inter-agent links (src, dst).
        keeping_from_s: start of the formation-keeping phase (s).
        separation_from_s: start of the window of the separation metrics (s).
        collision_distance_m: a closer pair of vehicles is a near miss (m).
        divergence_m: keeping-phase |distance error| beyond this marks the run diverged (m).
        neighbour_timeout_s: a link whose age of information exceeds this is reported silent (s).
        recovery_band_m: after a restart the formation has recovered once every follower's |distance error|
            stays within this for ``RECOVERY_HOLD_S`` (m).
        thrust_max_n: upper motor thrust bound (N).
        thrust_min_n: lower motor thrust bound (N).
        clock: ``lockstep`` or ``realtime``; in realtime a step counts as recorded once its states are in (an
            agent behind the clock skips steps, and their telemetry never comes).
    """

    controller: str
    dt_s: float
    steps: int
    vehicle_ids: tuple[int, ...]
    leader_id: int
    offsets_m: dict[int, tuple[float, float, float]]
    leader_path: LeaderPath
    frame_min_speed_mps: float
    links: tuple[tuple[int, int], ...]
    keeping_from_s: float = 20.0
    separation_from_s: float = 5.0
    collision_distance_m: float = 0.4
    divergence_m: float = 5.0
    neighbour_timeout_s: float = 2.0
    recovery_band_m: float = 0.3
    thrust_max_n: float = 15.0
    thrust_min_n: float = 0.0
    clock: str = "lockstep"

    def __post_init__(self) -> None:
        ids = set(self.vehicle_ids)
        check(self.dt_s > 0, "dt_s", f"must be positive, got {self.dt_s}")
        check(self.steps >= 0, "steps", f"must be >= 0, got {self.steps}")
        check(len(ids) == len(self.vehicle_ids), "vehicle_ids", f"repeated ids in {self.vehicle_ids}")
        check(self.leader_id in ids, "leader_id", f"{self.leader_id} is not in {self.vehicle_ids}")
        check(ids <= set(self.offsets_m), "offsets_m", f"needs an offset for each of {self.vehicle_ids}")
        check(all(s in ids and d in ids for s, d in self.links), "links", f"unknown vehicle in {self.links}")

    @property
    def followers(self) -> tuple[int, ...]:
        """Vehicle ids other than the leader's, in recording order."""
        return tuple(v for v in self.vehicle_ids if v != self.leader_id)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready mapping (offset keys as strings)."""
        data = dataclasses.asdict(self)
        data["offsets_m"] = {str(k): list(v) for k, v in self.offsets_m.items()}
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunInfo:
        """The inverse of :meth:`to_dict`."""
        fields = dict(data)
        fields["vehicle_ids"] = tuple(int(v) for v in data["vehicle_ids"])
        fields["offsets_m"] = {int(k): tuple(float(x) for x in v) for k, v in data["offsets_m"].items()}
        fields["leader_path"] = LeaderPath(**data["leader_path"])
        fields["links"] = tuple((int(s), int(d)) for s, d in data["links"])
        return cls(**fields)


@dataclass(frozen=True)
class PlanRecord:
    """One broadcast plan ξ_i^b(·|t_k) of (5) as recorded: whose, which, when, where it predicts the vehicle.

    Attributes:
        sender: the broadcasting vehicle's id.
        seq: the plan's seq.
        k: the step it was broadcast at (its first sample is step k).
        genuine: how many leading samples are the prediction (N + 1); the rest is padding.
        positions: (n, 3) predicted positions x, y, z for steps k, k+1, ... (m, world ENU).
    """

    sender: int
    seq: int
    k: int
    genuine: int
    positions: np.ndarray


class Recording:
    """Every recorded sample of a run as arrays; messages may arrive in any order, a duplicate replaces.

    Attributes:
        info: the run's description.
        states: (K+1, V, 12) plant states (the truth), NaN where missing.
        measured: (K+1, V, 12) what the agents measured where the plant said it differs from the truth (PX4's
            estimate in the ``hil`` plant), NaN elsewhere.
        thrust: (K, V, 4) applied thrusts, NaN where missing.
        reference: (K, V, 12) references ξ_i,r(k), NaN where missing.
        triggered: (K, V) whether the agent solved at step k.
        reasons: (K, V) trigger reasons ("" when none).
        modes: (K, V) the agents' modes (:func:`agents.reference.neighbour_mode`; "" when not told).
        telemetry: the other telemetry fields (:data:`EXTRA_FIELDS`), each (K, V) float, NaN where missing
            (flags as 0/1; ``rejected``/``discarded`` are cumulative counts).
        state_seen: (K+1, V) which states arrived. telemetry_seen: (K, V) which telemetry arrived.
        links: link records keyed by (src, dst, plan seq).
        plans: the broadcast plans keyed by (sender, seq).
        status: final status messages keyed by (role, id).
        timing: wall-clock figures filled by the runner (wall_s, startup_s, transport_ms_per_step).
        restarts: the processes the orchestrator started again (``orchestrator.processes.supervision.Restart`` dicts).
    """

    def __init__(self, info: RunInfo) -> None:
        self.info = info
        k, v = info.steps, len(info.vehicle_ids)
        self._index = {vid: i for i, vid in enumerate(info.vehicle_ids)}
        self.states = np.full((k + 1, v, NX), np.nan)
        self.measured = np.full((k + 1, v, NX), np.nan)
        self.thrust = np.full((k, v, NU), np.nan)
        self.reference = np.full((k, v, NX), np.nan)
        self.triggered = np.zeros((k, v), dtype=bool)
        self.reasons = np.full((k, v), "", dtype=object)
        self.modes = np.full((k, v), "", dtype=object)
        self.telemetry = {name: np.full((k, v), np.nan) for name in EXTRA_FIELDS}
        self.state_seen = np.zeros((k + 1, v), dtype=bool)
        self.telemetry_seen = np.zeros((k, v), dtype=bool)
        self.links: dict[tuple[int, int, int], LinkRecordMessage] = {}
        self.plans: dict[tuple[int, int], PlanRecord] = {}
        self.status: dict[tuple[str, int], StatusMessage] = {}
        self.timing: dict[str, Any] = {}
        self.restarts: list[dict[str, Any]] = []

    def index(self, vehicle_id: int) -> int:
        """The column of ``vehicle_id`` in the arrays."""
        return self._index[vehicle_id]

    def add(self, msg: Message) -> bool:
        """Record one message; return whether it was kept (not for unknown vehicles or steps out of range)."""
        if isinstance(msg, LinkRecordMessage):
            self.links[(msg.src, msg.dst, msg.plan_seq)] = msg
            return True
        if isinstance(msg, StatusMessage):
            self.status[(msg.role, msg.id)] = msg
            return True
        v = self._index.get(msg.id)
        if v is not None and isinstance(msg, PlanMessage) and 0 <= msg.k <= self.info.steps:
            self.plans[(msg.id, msg.seq)] = PlanRecord(msg.id, msg.seq, msg.k, msg.genuine,
                                                       np.ascontiguousarray(msg.states[:, [0, 2, 4]]))
            return True
        if isinstance(msg, ClockMessage) and 0 <= msg.k <= self.info.steps:
            kept = [self.add_state(int(vid), msg.k, state) for vid, state in zip(msg.vehicles, msg.states,
                                                                                 strict=True)]
            for vid, state in zip(msg.vehicles, msg.measured, strict=False):  # no rows: the agents measure the truth
                if int(vid) in self._index:
                    self.measured[msg.k, self._index[int(vid)]] = state
            return any(kept)
        if v is not None and isinstance(msg, ControlMessage) and 0 <= msg.k < self.info.steps:
            self._add_telemetry(msg, v)
            return True
        logger.debug("not recorded: %s from %d at step %d", type(msg).__name__, msg.id, msg.k)
        return False

    def add_state(self, vehicle_id: int, k: int, state: np.ndarray) -> bool:
        """Record ξ(k) of one vehicle; return whether it was kept (a known vehicle, a step in range)."""
        v = self._index.get(vehicle_id)
        if v is None or not 0 <= k <= self.info.steps:
            return False
        self.states[k, v] = state
        self.state_seen[k, v] = True
        return True

    def _add_telemetry(self, msg: ControlMessage, v: int) -> None:
        k = msg.k
        self.thrust[k, v] = msg.thrust
        self.reference[k, v] = msg.reference
        self.triggered[k, v] = msg.triggered
        self.reasons[k, v] = msg.reason
        self.modes[k, v] = msg.mode
        for name in EXTRA_FIELDS:
            self.telemetry[name][k, v] = float(getattr(msg, name))
        self.telemetry_seen[k, v] = True

    @property
    def steps_recorded(self) -> int:
        """The highest complete step n: all states of n and (lockstep) all telemetry of n − 1 arrived (0 if none)."""
        if self.info.clock == "realtime":
            tel = np.ones(self.info.steps + 1, dtype=bool)
        else:
            tel = np.concatenate([[True], self.telemetry_seen.all(axis=1)])
        ok = np.flatnonzero(self.state_seen.all(axis=1) & tel)
        return int(ok[-1]) if ok.size else 0

    def link_records(self) -> list[LinkRecordMessage]:
        """The link records ordered by sent step, src, dst, seq."""
        return sorted(self.links.values(), key=lambda r: (r.sent_step, r.src, r.dst, r.plan_seq))

    def counter(self, role: str, process_id: int, name: str) -> int:
        """A final status counter of a process, 0 when it never reported it."""
        msg = self.status.get((role, process_id))
        return int(msg.counters.get(name, 0)) if msg else 0


def _cell(value: float) -> str:
    return repr(float(value)) if np.isfinite(value) else ""


def _timeseries_row(rec: Recording, k: int, v: int, n: int) -> list[Any]:
    row: list[Any] = [k, repr(k * rec.info.dt_s), rec.info.vehicle_ids[v]]
    row += [_cell(x) for x in rec.states[k, v]] if rec.state_seen[k, v] else [""] * NX
    if k < n and rec.telemetry_seen[k, v]:
        row += [_cell(x) for x in rec.thrust[k, v]] + [_cell(x) for x in rec.reference[k, v]]
        return row + [int(rec.triggered[k, v]), rec.reasons[k, v], rec.modes[k, v]]
    return row + [""] * (NU + NX + 3)


def write_timeseries_csv(rec: Recording, path: Path) -> Path:
    """Write ``timeseries.csv`` for steps 0..steps_recorded (see the module docstring)."""
    n = rec.steps_recorded
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(TIMESERIES_COLUMNS)
        for k in range(n + 1):
            writer.writerows(_timeseries_row(rec, k, v, n) for v in range(len(rec.info.vehicle_ids)))
    return Path(path)


def write_messages_csv(rec: Recording, path: Path) -> Path:
    """Write ``messages.csv``: one row per link message (see the module docstring)."""
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(MESSAGE_COLUMNS)
        for r in rec.link_records():
            ok = r.delivered_step >= 0
            delivered = (r.delivered_step, 0, r.delivered_step - r.sent_step) if ok else ("", 1, "")
            writer.writerow([r.src, r.dst, r.plan_seq, r.sent_step, *delivered, repr(r.delay_ms)])
    return Path(path)


def _json_list(values: np.ndarray) -> list[float | None]:
    return [float(x) if np.isfinite(x) else None for x in values]


def write_recording_json(rec: Recording, path: Path) -> Path:
    """Write ``recording.json``: RunInfo, timing, status counters and the telemetry not in the CSV."""
    n = rec.steps_recorded
    status = [dataclasses.asdict(m) for m in rec.status.values()]
    telemetry = {
        str(vid): {name: _json_list(rec.telemetry[name][:n, v]) for name in EXTRA_FIELDS}
        for v, vid in enumerate(rec.info.vehicle_ids)
    }
    body = {"format": FORMAT, "info": rec.info.to_dict(), "steps_recorded": n, "timing": rec.timing,
            "status": status, "telemetry": telemetry, "restarts": rec.restarts}
    Path(path).write_text(json.dumps(body, indent=1, default=float))
    return Path(path)


def save_run(rec: Recording, run_dir: Path) -> list[Path]:
    """Write ``timeseries.csv``, ``messages.csv`` and ``recording.json`` into ``run_dir``."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return [
        write_timeseries_csv(rec, run_dir / "timeseries.csv"),
        write_messages_csv(rec, run_dir / "messages.csv"),
        write_recording_json(rec, run_dir / "recording.json"),
        write_plans_npz(rec, run_dir / "plans.npz"),
    ]


def write_plans_npz(rec: Recording, path: Path) -> Path:
    """``plans.npz``: the broadcast plans, ordered by step, sender, seq (see the module docstring)."""
    plans = sorted(rec.plans.values(), key=lambda p: (p.k, p.sender, p.seq))
    sizes = np.array([len(p.positions) for p in plans], dtype="<i8")
    np.savez_compressed(
        path,
        sender=np.array([p.sender for p in plans], dtype="<i8"), seq=np.array([p.seq for p in plans], dtype="<i8"),
        k=np.array([p.k for p in plans], dtype="<i8"), genuine=np.array([p.genuine for p in plans], dtype="<i8"),
        start=np.concatenate([[0], np.cumsum(sizes)]).astype("<i8"),
        positions=np.concatenate([p.positions for p in plans]) if plans else np.zeros((0, 3)),
    )
    return path


def read_plans_npz(path: Path) -> list[PlanRecord]:
    """The plans of a ``plans.npz`` (none if the file is absent: a run folder older than the file)."""
    if not path.exists():
        return []
    with np.load(path) as z:
        start, positions = z["start"], z["positions"]  # each z[...] reads (and inflates) the array again
        return [PlanRecord(int(s), int(q), int(k), int(g), positions[start[i]:start[i + 1]])
                for i, (s, q, k, g) in enumerate(zip(z["sender"], z["seq"], z["k"], z["genuine"], strict=True))]


def _floats(row: dict[str, str], names: tuple[str, ...]) -> np.ndarray:
    return np.array([float(row[c]) if row[c] else np.nan for c in names])


def _telemetry_from_row(row: dict[str, str], k: int, vid: int, extras: dict[str, list]) -> ControlMessage:
    kinds = {**dict.fromkeys(FLAG_FIELDS, bool), **dict.fromkeys(INT_FIELDS, int)}
    values = {n: kinds.get(n, float)(extras[n][k]) for n in EXTRA_FIELDS  # older folders lack the newer fields
              if extras.get(n) is not None and extras[n][k] is not None}
    return ControlMessage(
        id=vid, seq=k, k=k, triggered=row["triggered"] == "1", reason=row["reason"], mode=row.get("mode") or "",
        reference=_floats(row, REFERENCE_NAMES), thrust=_floats(row, THRUST_NAMES), **values,
    )


def load_run(run_dir: Path) -> Recording:
    """Rebuild the :class:`Recording` (with its :class:`RunInfo`) of a folder written by :func:`save_run`."""
    run_dir = Path(run_dir)
    body = json.loads((run_dir / "recording.json").read_text())
    rec = Recording(RunInfo.from_dict(body["info"]))
    rec.timing = dict(body.get("timing", {}))
    rec.restarts = list(body.get("restarts", []))
    for s in body.get("status", []):
        rec.add(StatusMessage(**s))
    with (run_dir / "timeseries.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            k, vid = int(row["step"]), int(row["vehicle"])
            if any(row[c] for c in STATE_NAMES):
                rec.add_state(vid, k, _floats(row, STATE_NAMES))
            if row["triggered"]:
                rec.add(_telemetry_from_row(row, k, vid, body["telemetry"][str(vid)]))
    with (run_dir / "messages.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            rec.add(_link_from_row(row))
    rec.plans = {(p.sender, p.seq): p for p in read_plans_npz(run_dir / "plans.npz")}
    return rec


def _link_from_row(row: dict[str, str]) -> LinkRecordMessage:
    src, sent = int(row["src"]), int(row["sent_step"])
    return LinkRecordMessage(
        id=src, seq=0, k=sent, src=src, dst=int(row["dst"]), plan_seq=int(row["seq"]), sent_step=sent,
        delivered_step=int(row["delivered_step"]) if row["delivered_step"] else -1,
        delay_ms=float(row["delay_ms"]),
    )
