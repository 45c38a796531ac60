"""Bad input, systematically: property-based tests of the wire decoder and the scenario loader.

Arbitrary bytes, arbitrary msgpack and mutated valid messages give :func:`wire.decode` and
:func:`wire.decode_config` a message or a :class:`WireError`, never another exception; a valid message survives
encode → decode unchanged (arrays to the byte). Arbitrary TOML text, and the paper scenario mutated at random
(written as a TOML file or given as ``--set`` overrides), give the loader (and :func:`resolve`, which ``up`` runs
next) a scenario or a :class:`ConfigError`.
"""

from __future__ import annotations

import copy
import dataclasses
import tempfile
from pathlib import Path
from typing import Any, get_type_hints

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.config import ConfigError
from network import wire
from orchestrator.scenarios import load_mapping, load_scenario, resolve

pytestmark = pytest.mark.unit

FAST = settings(deadline=None, max_examples=200, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])  # a scenario each

TYPES = list(wire.MESSAGE_TYPES.values())
WIRE_INT = st.integers(-(1 << 62) + 1, (1 << 62) - 1)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
# what msgpack can carry: the shapes any sender can put on a key
MSGPACK = st.recursive(
    st.none() | st.booleans() | st.integers(-(1 << 63), (1 << 64) - 1) | st.floats() | st.text(max_size=16)
    | st.binary(max_size=64),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def _scalar(tp: Any, name: str) -> st.SearchStrategy[Any]:
    if name in ("seq", "k"):
        return st.integers(0, (1 << 62) - 1)
    return {bool: st.booleans(), int: WIRE_INT, float: FINITE, str: st.text(max_size=wire.MAX_STRING)}.get(
        tp, st.dictionaries(st.text(max_size=32), st.integers(-(1 << 63), (1 << 63) - 1), max_size=8))


@st.composite
def messages(draw: st.DrawFn, cls: type[wire.Message] | None = None) -> wire.Message:
    """A valid message of ``cls`` (any type if None): every field within what :func:`wire.decode` accepts."""
    cls = cls or draw(st.sampled_from(TYPES))
    rows = draw(st.integers(1 if cls is wire.PlanMessage else 0, 8))
    hints = get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if "shape" in f.metadata:
            dtype = np.dtype(f.metadata["dtype"])
            shape = tuple(rows if s is None else s for s in f.metadata["shape"])
            elements = FINITE if dtype.kind == "f" else st.integers(-(1 << 63), (1 << 63) - 1)
            kwargs[f.name] = draw(arrays(dtype, shape, elements=elements))
        else:
            kwargs[f.name] = draw(_scalar(hints[f.name], f.name))
    if cls is wire.PlanMessage:
        kwargs["genuine"] = draw(st.integers(1, rows))
    return cls(**kwargs)


def _same(a: wire.Message, b: wire.Message) -> bool:
    """Equal field by field, arrays in dtype, shape and bytes (so −0.0 is not 0.0)."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not (x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()):
                return False
        elif type(x) is not type(y) or x != y:
            return False
    return type(a) is type(b)


def _decode_or_wire_error(payload: bytes, expect: type[wire.Message] | None, sender: int | None = None) -> None:
    try:
        msg = wire.decode(payload, expect, sender)
    except wire.WireError:
        return
    assert expect is None or type(msg) is expect


@FAST
@given(payload=st.binary(max_size=512), expect=st.sampled_from([None, *TYPES]),
       sender=st.none() | st.integers(0, 5))
def test_arbitrary_bytes_are_a_wire_error(payload: bytes, expect: type[wire.Message] | None,
                                          sender: int | None) -> None:
    _decode_or_wire_error(payload, expect, sender)
    try:
        wire.decode_config(payload)
    except wire.WireError:
        pass


@FAST
@given(body=MSGPACK | st.dictionaries(st.sampled_from(["v", "t", "id", "seq", "k", "config"]), MSGPACK),
       expect=st.sampled_from([None, *TYPES]))
@example(body={"v": wire.VERSION, "t": ["plan"]}, expect=None)  # found: an unhashable type name was a TypeError
@example(body={"v": wire.VERSION, "t": {"a": 1}}, expect=None)
def test_arbitrary_msgpack_is_a_wire_error(body: Any, expect: type[wire.Message] | None) -> None:
    payload = msgpack.packb(body, use_bin_type=True)
    _decode_or_wire_error(payload, expect)
    try:
        wire.decode_config(payload)
    except wire.WireError:
        pass


@st.composite
def mutated(draw: st.DrawFn) -> tuple[type[wire.Message], bytes]:
    """A valid message's map with one field replaced, removed or added, or an array's shape or data replaced."""
    msg = draw(messages())
    body = msgpack.unpackb(wire.encode(msg), raw=False)
    key = draw(st.sampled_from(sorted(body)) | st.text(max_size=8))
    action = draw(st.sampled_from(["replace", "remove", "array"]))
    if action == "remove":
        body.pop(key, None)
    elif action == "array" and isinstance(body.get(key), dict):
        body[key][draw(st.sampled_from(["shape", "data", "extra"]))] = draw(
            MSGPACK | st.lists(st.integers(-(1 << 63), (1 << 64) - 1), max_size=4))
    else:
        body[key] = draw(MSGPACK)
    return type(msg), msgpack.packb(body, use_bin_type=True)


@FAST
@given(case=mutated())
def test_a_mutated_message_is_a_wire_error_or_a_message(case: tuple[type[wire.Message], bytes]) -> None:
    cls, payload = case
    _decode_or_wire_error(payload, cls)
    _decode_or_wire_error(payload, None)


@FAST
@given(msg=messages())
def test_a_valid_message_survives_a_round_trip(msg: wire.Message) -> None:
    assert _same(wire.decode(wire.encode(msg), type(msg), sender=msg.id), msg)


@FAST
@given(config=st.dictionaries(st.text(max_size=8), st.recursive(  # no NaN: NaN ≠ NaN
    st.none() | st.booleans() | st.integers(-(1 << 63), (1 << 64) - 1) | st.floats(allow_nan=False) | st.text()
    | st.binary(max_size=64), lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(), inner),
    max_leaves=12), max_size=6))
def test_a_config_slice_survives_a_round_trip(config: dict[str, Any]) -> None:
    assert wire.decode_config(wire.encode_config(config)) == config


# -- the scenario loader ---------------------------------------------------------------------------------------

def _toml_key(key: str) -> str:
    return _toml_string(key)


def _toml_string(text: str) -> str:
    """A TOML basic string: printable characters as they are, the rest escaped."""
    out = []
    for ch in text:
        if ch in '"\\' or not ch.isprintable():
            out.append(f"\\u{ord(ch):04x}" if ord(ch) <= 0xFFFF else f"\\U{ord(ch):08x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(value: Any) -> str:
    """A TOML literal of a plain value (tables inline)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)  # Python's float repr (1e-05, inf, nan) is TOML's
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + "}"


def toml_document(mapping: dict[str, Any]) -> str:
    return "".join(f"{_toml_key(k)} = {toml_value(v)}\n" for k, v in mapping.items())


PAPER = load_mapping("paper")
NAMES = ["paper", "star", "nope", "gen:v:3", "gen:grid:4:spacing=2", "gen:v:²", "gen:x", "a.toml", "x\x00y",
         "../scenarios/paper", "uniform:min=1,max=4", "constant:tau=0", "loss:p=2", "none"]
TOML_SCALARS = (st.booleans() | st.integers() | st.integers(-(10 ** 400), 10 ** 400) | st.floats()
                | st.text(max_size=12) | st.sampled_from(NAMES))
TOML_VALUES = st.recursive(TOML_SCALARS, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=8)


def _paths(node: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every dotted path of the mapping, list elements by index (as ``--set`` addresses them)."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    out = []
    for key, child in items:
        path = (*prefix, str(key))
        out += [path, *_paths(child, path)]
    return out


PATHS = _paths(PAPER)


def _load_or_config_error(*args: Any, **kwargs: Any) -> None:
    try:
        resolve(load_scenario(*args, **kwargs))
    except ConfigError:
        pass


def _set(data: dict[str, Any], path: tuple[str, ...], value: Any, remove: bool) -> None:
    node: Any = data
    for part in path[:-1]:
        node = node[int(part)] if isinstance(node, list) else node[part]
    last = int(path[-1]) if isinstance(node, list) else path[-1]
    if remove and isinstance(node, dict):
        del node[last]
    else:
        node[last] = value


@st.composite
def mutated_paper(draw: st.DrawFn) -> dict[str, Any]:
    """The paper scenario with 1 to 3 values replaced (or removed, or a key added) at random."""
    data = copy.deepcopy(PAPER)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        if draw(st.booleans()):
            path = (*path[:-1], draw(st.text(max_size=8)))  # a key the scenario does not have
        try:
            _set(data, path, draw(TOML_VALUES), remove=draw(st.booleans()))
        except (KeyError, IndexError, TypeError, ValueError):
            pass  # an earlier mutation took the path away
    return data


@pytest.fixture(scope="module")
def folder() -> Any:
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


@SLOW
@given(text=st.text(max_size=300) | st.text(alphabet='[]{}="., =\n#a1eft-+:_\\', max_size=200))
# regressions: each was another exception than ConfigError
@example(text="v = " + "[" * 3000 + "]" * 3000)  # nesting past tomllib's recursion: a RecursionError
@example(text='extends = "gen:v:²"')  # a digit by str.isdigit that int() does not read: a ValueError
@example(text='duration_s = 1e300\ndt_s = 1e-300\nextends = "paper"')  # an infinite step count: an OverflowError
@example(text='duration_s = 1' + '0' * 400 + '\nextends = "paper"')  # an integer past any float: an OverflowError
@example(text='extends = "bad\\u0000name"')  # a NUL in a file name
@example(text='airframe = "x\\u0000.toml"\nextends = "paper"')
def test_arbitrary_toml_text_loads_or_is_a_config_error(folder: Path, text: str) -> None:
    path = folder / "arbitrary.toml"
    path.write_text(text)
    _load_or_config_error(str(path))


@SLOW
@given(data=mutated_paper())
def test_a_mutated_scenario_file_loads_or_is_a_config_error(folder: Path, data: dict[str, Any]) -> None:
    path = folder / "mutated.toml"
    path.write_text(toml_document(data))
    _load_or_config_error(str(path))


@SLOW
@given(overrides=st.lists(st.tuples(st.sampled_from(PATHS) | st.lists(st.text(max_size=6), min_size=1, max_size=3)
                                    .map(tuple), TOML_VALUES | st.text(max_size=20)), min_size=1, max_size=3))
@example(overrides=[(("vehicles", "3", "initial_position_m", "2"), 10 ** 400)])  # found: an OverflowError
@example(overrides=[(("vehicles", "²"), 1.0)])  # a list index int() does not read: a ValueError
@example(overrides=[(("duration_s",), 1e300), (("dt_s",), 1e-300)])
@example(overrides=[(("ocp", "horizon_steps"), "[" * 3000)])
def test_mutated_overrides_load_or_are_a_config_error(overrides: list[tuple[tuple[str, ...], Any]]) -> None:
    # a value is a TOML literal, or (a str drawn as such) raw text after the "="
    assignments = tuple(".".join(path) + "=" + (value if isinstance(value, str) else toml_value(value))
                        for path, value in overrides)
    _load_or_config_error("paper", assignments)
