"""The wire schema: every message of the testbed, its msgpack encoding, and its validation (docs/processes.md).

Each message is one msgpack map with the schema version ``v``, the message type ``t``, the sender ``id``, a
per-sender ``seq`` and the step ``k``; arrays travel as raw little-endian float64 (or int64) bytes with their
shape. :func:`decode` validates everything a receiver relies on (types, shapes, finiteness, sizes, the sender id
against the key) and raises :class:`WireError`, which receivers count as ``rejected`` and drop.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, get_type_hints

import msgpack
import numpy as np

VERSION = 6  # 2: the control message carries the plan's prediction; 3: telemetry carries the agent's mode;
# 4: one message a step each way: the clock carries every state, the control the step's telemetry, and the
# network learns the plans broadcast from the controls; 5: the clock carries the measured states beside the true ones;
# 6: the control carries the separation constraint's account and the predicted conflict (issue 20)
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: a plan of 5 vehicles is about 7 kB
MAX_ARRAY_ELEMENTS = 1 << 16
MAX_STRING = 4096
MAX_LIST = 4096
_DTYPES = {name: np.dtype(name) for name in ("<f8", "<i8")}


class WireError(ValueError):
    """A message that must be dropped and counted as rejected."""


def _array(shape: tuple[int | None, ...], dtype: str = "<f8", empty: bool = False) -> Any:
    """Field metadata: an array of this shape (``None`` = any length) and dtype; ``empty``: defaults to no rows
    (to zeros where the shape is fixed)."""
    meta = {"shape": shape, "dtype": dtype}
    if empty:
        rows = tuple(0 if s is None else s for s in shape)
        return field(default_factory=lambda: np.zeros(rows, dtype=dtype), metadata=meta)
    return field(metadata=meta)


@dataclass(frozen=True, kw_only=True)
class Message:
    """Common header of every message.

    Attributes:
        id: sender id (vehicle id for agents and per-vehicle plant messages; 0 for the plant clock and network).
        seq: per-sender sequence number, increasing.
        k: the step the message belongs to.
    """

    TYPE: ClassVar[str] = ""
    id: int
    seq: int
    k: int


@dataclass(frozen=True, kw_only=True)
class PlanMessage(Message):
    """A broadcast ξ_i^b(s|t_k) of (5): the optimal predicted states from step k on, then the padding.

    Attributes:
        states: (n, 12) predicted states for steps k, k+1, ..., k+n−1.
        frames: (n, 3, 3) formation frame R(s) = [T N B] at each of those steps (columns in world ENU).
        genuine: how many leading samples are the genuine prediction (N + 1); the rest is padding.
    """

    TYPE: ClassVar[str] = "plan"
    states: np.ndarray = _array((None, 12))
    frames: np.ndarray = _array((None, 3, 3))
    genuine: int = 0

    def __post_init__(self) -> None:
        n = self.states.shape[0]
        if self.frames.shape[0] != n:
            raise WireError(f"plan: frames has {self.frames.shape[0]} samples, states {n}")
        if not 1 <= self.genuine <= n:
            raise WireError(f"plan: genuine = {self.genuine} outside [1, {n}]")


@dataclass(frozen=True, kw_only=True)
class ClockMessage(Message):
    """The plant's one message of step k, its clock: every vehicle's measured state ξ_i(k) (lockstep,
    docs/processes.md). One message a step, not one per vehicle: on a busy machine a put costs far more than its bytes.

    Attributes:
        vehicles: (n,) the vehicle ids, in the plant's order.
        states: (n, 12) their true states ξ_i(k), row by row (what the metrics score).
        measured: (n, 12) what each vehicle's agent measures where that is not the truth (PX4's estimate in the
            ``hil`` plant), or no rows: the agents measure ``states``.
        t_s: simulated time of step k (s).
    """

    TYPE: ClassVar[str] = "clock"
    vehicles: np.ndarray = _array((None,), "<i8")
    states: np.ndarray = _array((None, 12))
    measured: np.ndarray = _array((None, 12), empty=True)
    t_s: float = 0.0

    def __post_init__(self) -> None:
        if self.states.shape[0] != self.vehicles.shape[0]:
            raise WireError(f"clock: {self.states.shape[0]} states for {self.vehicles.shape[0]} vehicles")
        if self.measured.shape[0] not in (0, self.vehicles.shape[0]):
            raise WireError(f"clock: {self.measured.shape[0]} measured states for {self.vehicles.shape[0]} vehicles")

    def as_measured(self) -> np.ndarray:
        """(n, 12) every vehicle's state as its agent measures it: ``measured`` where the plant sent it, else
        ``states``."""
        return self.measured if self.measured.shape[0] else self.states

    def state_of(self, vehicle: int) -> np.ndarray | None:
        """ξ_i(k) of ``vehicle`` as its agent measures it, or None if the message has no row for it."""
        rows = np.flatnonzero(self.vehicles == vehicle)
        if not rows.size:
            return None
        return self.as_measured()[rows[0]]


@dataclass(frozen=True, kw_only=True)
class ControlMessage(Message):
    """Agent ``id``'s motor thrusts for step k, held over [k, k+1), the plan they come from, and the agent's
    account of the step (the recorder builds the time series from it; one message a step, not a control and a
    telemetry message).

    Attributes:
        thrust: F1..F4 (N), the thrusts applied.
        plan_seq: seq of the plan broadcast at this step, or −1 (lockstep: the network waits for that plan).
        prediction: (n, 12) the stored plan's predicted states ξ*(k), ξ*(k+1), … of the steps still ahead of
            it (none before the first solve): what a plant that takes setpoints rather than thrusts (PX4) flies.
        triggered: whether K_i was solved at this step.
        reason: trigger reason (``initial``, ``first_plan``, ``deviation``, ``max_interval``, ``periodic``) or "".
        reference: ξ_i,r(k), the reference at this step (12).
        solve_ms: wall time of the solve (0 if none).
        iterations: solver iterations (0 if none).
        solver_failed: the solve failed and the shifted previous plan (11) ran instead.
        consistency_slack: the consistency constraint (10) needed its slack.
        terminal_violation: Ω_ε or the decaying bound was violated (soft).
        plan_age_max: largest age (steps) of the in-neighbour plans used at this solve, −1 if none.
        plan_age_mean: mean age of those plans, −1 if none.
        padding_fraction: share of the horizon's reference samples taken from a plan's padding.
        broadcast_bytes: encoded size of the plan broadcast at this step (0 if none).
        rejected: messages rejected so far. discarded: valid but not newer plans discarded so far.
        deviation: ‖ξ̄ − ξ*‖ of (7) at this step (0 when no stored plan).
        mode: what the reference rests on (``path``, ``waiting``, ``tracking``, ``silent``, ``holding``:
            :func:`agents.reference.neighbour_mode`; ``braking``: the last line of defence), "" if not told.
        separation_rows: separation rows in use at this solve (0 without). separation_active: of them, binding.
        separation_slack_m: the largest separation slack used (m). margin_capped: a separation margin was capped.
        conflict_m: the closest predicted approach of a conflict with a held plan (m), −1 if none.
    """

    TYPE: ClassVar[str] = "control"
    thrust: np.ndarray = _array((4,))
    plan_seq: int = -1
    prediction: np.ndarray = _array((None, 12), empty=True)
    triggered: bool = False
    reason: str = ""
    reference: np.ndarray = _array((12,), empty=True)
    solve_ms: float = 0.0
    iterations: int = 0
    solver_failed: bool = False
    consistency_slack: bool = False
    terminal_violation: bool = False
    plan_age_max: int = -1
    plan_age_mean: float = -1.0
    padding_fraction: float = 0.0
    broadcast_bytes: int = 0
    rejected: int = 0
    discarded: int = 0
    deviation: float = 0.0
    mode: str = ""
    separation_rows: int = 0
    separation_active: int = 0
    separation_slack_m: float = 0.0
    margin_capped: bool = False
    conflict_m: float = -1.0


@dataclass(frozen=True, kw_only=True)
class DeliveriesMessage(Message):
    """End of the network's deliveries for step k.

    Attributes:
        delivered: (m, 3) int triples (sender, receiver, plan seq) delivered for step k.
    """

    TYPE: ClassVar[str] = "deliveries"
    delivered: np.ndarray = _array((None, 3), "<i8")


@dataclass(frozen=True, kw_only=True)
class LinkRecordMessage(Message):
    """One link message's fate, from the network emulator (a row of ``messages.csv``).

    Attributes:
        src: sender id. dst: receiver id. plan_seq: the plan's seq.
        sent_step: step at which the plan was broadcast.
        delivered_step: step at which it was delivered, or −1 if dropped.
        delay_ms: wall-clock delay added in realtime mode (0 in lockstep).
    """

    TYPE: ClassVar[str] = "link"
    src: int = 0
    dst: int = 0
    plan_seq: int = 0
    sent_step: int = 0
    delivered_step: int = -1
    delay_ms: float = 0.0


@dataclass(frozen=True, kw_only=True)
class StatusMessage(Message):
    """A process's life-cycle report.

    Attributes:
        role: ``network``, ``plant`` or ``agent``.
        state: ``ready``, ``running`` (a heartbeat, every few seconds), ``done`` or ``error``.
        detail: human-readable detail.
        counters: named counts the process kept (rejected, discarded, deadline_misses, ...).
    """

    TYPE: ClassVar[str] = "status"
    role: str = ""
    state: str = ""
    detail: str = ""
    counters: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class StopMessage(Message):
    """The orchestrator asks every process of the run to stop."""

    TYPE: ClassVar[str] = "stop"
    reason: str = ""


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        PlanMessage,
        ClockMessage,
        ControlMessage,
        DeliveriesMessage,
        LinkRecordMessage,
        StatusMessage,
        StopMessage,
    )
}
_HINTS = {name: get_type_hints(cls) for name, cls in MESSAGE_TYPES.items()}
# per message type, its fields once: (name, array metadata or None, type hint); decode runs on every message
_FIELDS = {name: tuple((f.name, f.metadata if "shape" in f.metadata else None, _HINTS[name][f.name])
                       for f in dataclasses.fields(cls)) for name, cls in MESSAGE_TYPES.items()}
_FIELD_NAMES = {name: {f[0] for f in fields} for name, fields in _FIELDS.items()}


def _encode_array(value: Any, meta: Any) -> dict[str, Any]:
    arr = np.ascontiguousarray(value, dtype=_DTYPES[meta["dtype"]])
    return {"shape": list(arr.shape), "data": arr.tobytes()}


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg``."""
    body: dict[str, Any] = {"v": VERSION, "t": msg.TYPE}
    for name, meta, _ in _FIELDS[msg.TYPE]:
        body[name] = getattr(msg, name) if meta is None else _encode_array(getattr(msg, name), meta)
    return msgpack.packb(body, use_bin_type=True)


def _decode_array(raw: Any, meta: Any, name: str) -> np.ndarray:
    if not isinstance(raw, dict) or set(raw) != {"shape", "data"}:
        raise WireError(f"{name}: not an array")
    shape, data = raw["shape"], raw["data"]
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise WireError(f"{name}: bad shape {shape!r}")
    want = meta["shape"]
    if len(shape) != len(want) or any(w is not None and w != s for w, s in zip(want, shape, strict=True)):
        raise WireError(f"{name}: shape {shape} does not match {want}")
    count = math.prod(shape)
    if count > MAX_ARRAY_ELEMENTS:
        raise WireError(f"{name}: {count} elements exceed {MAX_ARRAY_ELEMENTS}")
    dtype = _DTYPES[meta["dtype"]]
    if not isinstance(data, bytes) or len(data) != count * dtype.itemsize:
        raise WireError(f"{name}: {len(data) if isinstance(data, bytes) else '?'} bytes for shape {shape}")
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    if dtype.kind == "f" and not np.isfinite(arr).all():
        raise WireError(f"{name}: non-finite values")
    return arr


def _decode_scalar(value: Any, tp: Any, name: str) -> Any:
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool) and abs(value) < 1 << 62
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        value = float(value) if ok else value
    elif tp is str:
        ok = isinstance(value, str) and len(value) <= MAX_STRING
    else:  # dict[str, int] counters
        ok = (
            isinstance(value, dict)
            and len(value) <= MAX_LIST
            and all(isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) for k, v in value.items())
        )
    if not ok:
        raise WireError(f"{name}: bad value {value!r:.80}")
    return value


def decode(payload: bytes, expect: type[Message] | None = None, sender: int | None = None) -> Message:
    """Decode and validate one message.

    Args:
        payload: the received bytes.
        expect: the message type the key carries; anything else is rejected.
        sender: the sender id the key names; a message claiming another id is rejected (spoofing).

    Raises:
        WireError: the message must be dropped and counted as rejected.
    """
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError(f"{len(payload)} bytes exceed {MAX_MESSAGE_BYTES}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES)
    except Exception as exc:  # msgpack raises several unrelated types on junk
        raise WireError(f"not msgpack: {exc!s:.80}") from None
    if not isinstance(body, dict):
        raise WireError("not a map")
    if body.get("v") != VERSION:
        raise WireError(f"schema version {body.get('v')!r} is not {VERSION}")
    kind = body.get("t")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None  # a list or a map is no key: a TypeError
    if cls is None:
        raise WireError(f"unknown message type {body.get('t')!r:.40}")
    if expect is not None and cls is not expect:
        raise WireError(f"a {cls.TYPE} message where {expect.TYPE} was expected")
    names = _FIELD_NAMES[cls.TYPE]
    if len(body) != len(names) + 2 or not names <= body.keys():
        raise WireError(f"{cls.TYPE}: fields {sorted(set(body) - {'v', 't'})} are not {sorted(names)}")
    kwargs = {}
    for name, meta, hint in _FIELDS[cls.TYPE]:
        if meta is not None:
            kwargs[name] = _decode_array(body[name], meta, name)
        else:
            kwargs[name] = _decode_scalar(body[name], hint, name)
    if kwargs["seq"] < 0 or kwargs["k"] < 0:
        raise WireError("negative seq or step")
    if sender is not None and kwargs["id"] != sender:
        raise WireError(f"sender id {kwargs['id']} does not match the key's {sender}")
    return cls(**kwargs)


def encode_config(config: dict[str, Any]) -> bytes:
    """A process's configuration slice (a plain mapping) as msgpack."""
    return msgpack.packb({"v": VERSION, "t": "config", "config": config}, use_bin_type=True)


def decode_config(payload: bytes) -> dict[str, Any]:
    """The plain mapping of a configuration slice; raises :class:`WireError` if it is not one."""
    try:
        body = msgpack.unpackb(payload, raw=False)
    except Exception as exc:
        raise WireError(f"not msgpack: {exc!s:.80}") from None
    if not isinstance(body, dict) or body.get("v") != VERSION or body.get("t") != "config":
        raise WireError("not a configuration message")
    if not isinstance(body.get("config"), dict):
        raise WireError("configuration is not a map")
    return body["config"]
