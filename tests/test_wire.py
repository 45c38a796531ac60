"""The wire schema: table-driven round trips of every message type, and every kind of bad traffic."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from network import wire

pytestmark = pytest.mark.unit

MESSAGES = [
    wire.PlanMessage(id=2, seq=7, k=40, states=np.arange(37 * 12, dtype=float).reshape(37, 12),
                     frames=np.repeat(np.eye(3)[None], 37, axis=0), genuine=26),
    wire.ClockMessage(id=0, seq=9, k=9, vehicles=np.array([1, 2, 3]), states=np.linspace(-1, 1, 36).reshape(3, 12),
                      t_s=1.8),
    wire.ClockMessage(id=0, seq=0, k=0, vehicles=np.array([1]), states=np.zeros((1, 12)), t_s=0.0),
    wire.ControlMessage(id=1, seq=3, k=3, thrust=np.array([4.9, 5.0, 4.8, 5.1]), plan_seq=-1, reference=np.zeros(12)),
    wire.DeliveriesMessage(id=0, seq=4, k=4, delivered=np.array([[1, 2, 1], [1, 3, 1]])),
    wire.LinkRecordMessage(id=0, seq=1, k=2, src=1, dst=2, plan_seq=1, sent_step=2, delivered_step=-1),
    wire.ControlMessage(id=4, seq=11, k=11, thrust=np.full(4, 4.905), plan_seq=6, prediction=np.ones((20, 12)),
                        triggered=True, reason="deviation", reference=np.ones(12), solve_ms=3.2, iterations=6,
                        plan_age_max=4, plan_age_mean=3.5, padding_fraction=0.25, broadcast_bytes=6299, rejected=1,
                        discarded=2, deviation=0.9, mode="tracking"),
    wire.StatusMessage(id=0, seq=0, k=300, role="plant", state="done", counters={"deadline_misses/1": 2}),
    wire.StopMessage(id=0, seq=0, k=0, reason="completed"),
]


def _equal(a: wire.Message, b: wire.Message) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not (np.array_equal(x, y) and x.shape == y.shape):
                return False
        elif x != y:
            return False
    return type(a) is type(b)


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: wire.Message) -> None:
    payload = wire.encode(msg)
    assert _equal(wire.decode(payload), msg)
    assert _equal(wire.decode(payload, type(msg), sender=msg.id), msg)


def _body(msg: wire.Message) -> dict:
    return msgpack.unpackb(wire.encode(msg), raw=False)


def _pack(body: dict) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


PLAN = MESSAGES[0]


def _mutated(**changes: object) -> bytes:
    body = _body(PLAN)
    body.update(changes)
    return _pack(body)


NAN_STATES = np.array(PLAN.states)
NAN_STATES[3, 4] = np.nan
BAD = {
    "junk bytes": b"\x00\xffnot msgpack at all",
    "empty": b"",
    "not a map": msgpack.packb([1, 2, 3]),
    "wrong version": _mutated(v=99),
    "unknown type": _mutated(t="teleport"),
    "missing field": _pack({k: v for k, v in _body(PLAN).items() if k != "genuine"}),
    "extra field": _mutated(extra=1),
    "string seq": _mutated(seq="7"),
    "negative step": _mutated(k=-1),
    "bool as int": _mutated(genuine=True),
    "wrong shape": _mutated(states={"shape": [37, 11], "data": bytes(37 * 11 * 8)}),
    "short data": _mutated(states={"shape": [37, 12], "data": bytes(10)}),
    "not an array": _mutated(states=[1.0, 2.0]),
    "non-finite": _mutated(states={"shape": [37, 12], "data": NAN_STATES.astype("<f8").tobytes()}),
    "frames mismatch": _mutated(frames={"shape": [2, 3, 3], "data": bytes(2 * 9 * 8)}),
    "genuine too large": _mutated(genuine=99),
    "oversized": b"\x00" * (wire.MAX_MESSAGE_BYTES + 1),
    "too many elements": _mutated(states={"shape": [100000, 12], "data": b""}),
}


@pytest.mark.parametrize("payload", list(BAD.values()), ids=list(BAD))
def test_bad_traffic_is_a_wire_error(payload: bytes) -> None:
    with pytest.raises(wire.WireError):
        wire.decode(payload, wire.PlanMessage)


def test_spoofed_sender_and_wrong_type_are_rejected() -> None:
    payload = wire.encode(PLAN)
    with pytest.raises(wire.WireError, match="does not match"):
        wire.decode(payload, wire.PlanMessage, sender=1)
    with pytest.raises(wire.WireError, match="expected"):
        wire.decode(payload, wire.ClockMessage)


def test_clock_states_match_its_vehicles() -> None:
    clock = MESSAGES[1]
    assert np.array_equal(clock.state_of(2), clock.states[1]) and clock.state_of(9) is None
    body = _body(clock)
    body["vehicles"] = {"shape": [2], "data": np.array([1, 2], dtype="<i8").tobytes()}
    with pytest.raises(wire.WireError, match="3 states for 2 vehicles"):
        wire.decode(_pack(body), wire.ClockMessage)


def test_config_round_trip_and_rejection() -> None:
    cfg = {"clock": "lockstep", "agent": {"id": 3, "offset_m": [0.0, 0.5, 0.0]}}
    assert wire.decode_config(wire.encode_config(cfg)) == cfg
    with pytest.raises(wire.WireError):
        wire.decode_config(wire.encode(PLAN))
