"""Tests of network/bus.py: key matching, the key space, InMemoryBus, and ZenohBus through a real router."""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
import uuid
from collections.abc import Iterator

import pytest
import zenoh

from common.config import ConfigError
from network.bus import (
    InMemoryBus,
    KeySpace,
    ZenohBus,
    ZenohOptions,
    add_zenoh_args,
    free_tcp_port,
    key_matches,
    open_session,
    start_router,
    transport_latency,
    zenoh_config,
    zenoh_options_from_args,
)
from network.wire import WireError

TIMEOUT_S = 5.0

MATCHES = [
    ("a/b", "a/b", True),
    ("a/b", "a/c", False),
    ("a/*", "a/b", True),
    ("a/*", "a", False),
    ("a/*", "a/b/c", False),
    ("a/**", "a", True),
    ("a/**", "a/b/c", True),
    ("**", "a/b", True),
    ("*", "a/b", False),
    ("a/*/c", "a/b/c", True),
    ("a/**/c", "a/c", True),
    ("a/**/c", "a/b/d/c", True),
    ("a/**/c", "a/b/d", False),
    ("edmpc/r/rx/2/*", "edmpc/r/rx/2/1", True),
    ("edmpc/r/rx/*/1", "edmpc/r/rx/2/1", True),
    ("edmpc/r/rx/2/*", "edmpc/r/rx/3/1", False),
    ("edmpc/r/alive/*/*", "edmpc/r/alive/agent/3", True),
]


@pytest.mark.unit
@pytest.mark.parametrize(("key_expr", "key", "expected"), MATCHES)
def test_key_matches_agrees_with_zenoh(key_expr: str, key: str, expected: bool) -> None:
    assert key_matches(key_expr, key) is expected
    assert zenoh.KeyExpr(key_expr).intersects(key) is expected


@pytest.mark.unit
def test_keyspace_keys_wildcards_and_ids() -> None:
    ks = KeySpace("run1")
    assert ks.ctrl(3) == "edmpc/run1/ctrl/3" and ks.clock() == "edmpc/run1/clock"
    assert ks.rx(2, 1) == "edmpc/run1/rx/2/1"
    assert ks.rx(2, "*") == "edmpc/run1/rx/2/*"
    assert ks.tx("*") == "edmpc/run1/tx/*"
    assert ks.alive("*", "*") == "edmpc/run1/alive/*/*"
    assert ks.config("agent", 4) == "edmpc/run1/config/agent/4"
    assert ks.stop() == "edmpc/run1/stop"
    assert ks.id_from_key(ks.rx(2, 1), -1) == 1
    assert ks.id_from_key(ks.rx(2, 1), -2) == 2
    assert ks.id_from_key(ks.ctrl(5), 1) == 5
    for bad in ("edmpc/other/ctrl/5", "edmpc/run1/ctrl/x", "edmpc/run1/ctrl/05", "edmpc/run1/clock"):
        with pytest.raises(WireError):
            ks.id_from_key(bad, 1)
    for bad_id in (-1, "a/b", "$x", True):
        with pytest.raises(ValueError):
            ks.ctrl(bad_id)  # type: ignore[arg-type]


@pytest.mark.unit
@pytest.mark.parametrize("run_id", ["", "a/b", "a*", "x$", "q?", "h#"])
def test_keyspace_rejects_bad_run_id(run_id: str) -> None:
    with pytest.raises(ConfigError) as info:
        KeySpace(run_id)
    assert info.value.field == "run_id"


@pytest.mark.unit
def test_in_memory_bus_order_and_reentrant_publish() -> None:
    ks = KeySpace("mem")
    bus = InMemoryBus()
    seen: list[tuple[str, bytes]] = []
    bus.subscribe(ks.tx("*"), lambda key, data: bus.publish(ks.rx(2, ks.id_from_key(key, -1)), data))
    bus.subscribe(ks.rx(2, "*"), lambda key, data: seen.append((key, data)))
    bus.subscribe("edmpc/mem/**", lambda key, data: seen.append(("all:" + key, data)))
    bus.subscribe(ks.rx(2, "*"), lambda key, data: bus.pump())  # a nested pump delivers nothing itself
    bus.publish(ks.tx(1), b"p1")
    bus.publish(ks.tx(3), b"p3")
    assert seen == []  # nothing before pump
    assert bus.pump() == 4
    assert seen == [
        ("all:edmpc/mem/tx/1", b"p1"),
        ("all:edmpc/mem/tx/3", b"p3"),
        ("edmpc/mem/rx/2/1", b"p1"),
        ("all:edmpc/mem/rx/2/1", b"p1"),
        ("edmpc/mem/rx/2/3", b"p3"),
        ("all:edmpc/mem/rx/2/3", b"p3"),
    ]
    assert bus.counts == {ks.tx(1): 1, ks.tx(3): 1, ks.rx(2, 1): 1, ks.rx(2, 3): 1}
    assert bus.last[ks.rx(2, 3)] == b"p3"
    assert bus.pump() == 0
    with pytest.raises(ValueError):
        bus.publish(ks.tx("*"), b"x")


@pytest.mark.unit
def test_zenoh_options_from_args_and_config() -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    ns = parser.parse_args(
        [
            "--connect",
            "tcp/127.0.0.1:7447",
            "-e",
            "tcp/10.0.0.2:7447",
            "--cfg",
            "transport/unicast/max_links:2",
        ]
    )
    opts = zenoh_options_from_args(ns)
    assert opts == ZenohOptions(
        mode="client",
        connect=("tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"),
        cfg=("transport/unicast/max_links:2",),
    )
    conf = zenoh_config(opts)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == list(opts.connect)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2
    # a --cfg value may hold ':' (endpoints); only the first one splits
    conf = zenoh_config(ZenohOptions(cfg=('connect/endpoints:["tcp/127.0.0.1:9"]',)))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    with pytest.raises(ConfigError):
        ZenohOptions(mode="server")  # type: ignore[arg-type]
    assert json.loads(zenoh_config(ZenohOptions(join_timeout_s=2.5)).get_json("connect/timeout_ms")) == 2500
    with pytest.raises(ConfigError) as info:
        ZenohOptions(join_timeout_s=-1.0)
    assert info.value.field == "--join-timeout"


@pytest.mark.unit
@pytest.mark.parametrize(
    "item", ["no-colon", "mode:notjson", "no/such/key:1", 'transport/unicast/max_links:"x"', ":1"]
)
def test_zenoh_config_bad_cfg_raises_config_error(item: str) -> None:
    with pytest.raises(ConfigError) as info:
        zenoh_config(ZenohOptions(cfg=(item,)))
    assert info.value.field == "--cfg"


@pytest.fixture
def endpoint() -> Iterator[str]:
    """A router of this test's own on a free loopback port."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with start_router(ep):
        yield ep


@pytest.fixture
def ks() -> KeySpace:
    """A key space of this test's own."""
    return KeySpace(f"test-{uuid.uuid4().hex[:8]}")


def _bus(endpoint: str, inbox: bool = True) -> ZenohBus:
    return ZenohBus(open_session(ZenohOptions(connect=(endpoint,))), inbox=inbox, owns_session=True)


@pytest.mark.integration
def test_pub_sub_roundtrip_after_liveliness(endpoint: str, ks: KeySpace) -> None:
    with _bus(endpoint) as sender, _bus(endpoint) as receiver:
        got: list[tuple[str, bytes]] = []
        threads: set[int] = set()

        def on_ctrl(key: str, data: bytes) -> None:
            got.append((key, data))
            threads.add(threading.get_ident())

        receiver.subscribe(ks.ctrl("*"), on_ctrl)
        receiver.declare_token(ks.alive("agent", 2))  # declared after the subscriber: seeing it means ready
        alive: set[str] = set()
        sender.watch_liveliness(ks.alive("*", "*"), lambda key, up: (alive.add if up else alive.discard)(key))
        assert sender.pump_until(lambda: ks.alive("agent", 2) in alive, TIMEOUT_S)
        payloads = [bytes([i]) * 1000 for i in range(50)]
        for i, data in enumerate(payloads):
            sender.publish(ks.ctrl(i % 3), data)
        assert receiver.pump_until(lambda: len(got) == len(payloads), TIMEOUT_S), len(got)
        assert got == [(ks.ctrl(i % 3), data) for i, data in enumerate(payloads)]  # none lost, in order
        assert threads == {threading.get_ident()}  # inbox: callbacks ran on the pumping thread


@pytest.mark.integration
def test_liveliness_appear_and_disappear(endpoint: str, ks: KeySpace) -> None:
    with _bus(endpoint) as watcher, _bus(endpoint) as other, _bus(endpoint) as prober:
        early = other.declare_token(ks.alive("plant", 0))  # present before the watch: reported by history
        events: list[tuple[str, bool]] = []
        watcher.watch_liveliness(ks.alive("*", "*"), lambda key, up: events.append((key, up)))
        assert watcher.pump_until(lambda: (ks.alive("plant", 0), True) in events, TIMEOUT_S), events
        late = other.declare_token(ks.alive("agent", 1))
        assert watcher.pump_until(lambda: (ks.alive("agent", 1), True) in events, TIMEOUT_S), events
        expected = [ks.alive("agent", 1), ks.alive("plant", 0)]
        assert watcher.alive_keys(ks.alive("*", "*"), TIMEOUT_S) == expected
        assert prober.alive_keys(ks.alive("*", "*"), TIMEOUT_S) == expected  # a session with no watch
        late.undeclare()
        assert watcher.pump_until(lambda: (ks.alive("agent", 1), False) in events, TIMEOUT_S), events
        assert watcher.alive_keys(ks.alive("*", "*"), TIMEOUT_S) == [ks.alive("plant", 0)]
        other.close()  # closing the bus (and its session) withdraws its tokens
        assert watcher.pump_until(lambda: (ks.alive("plant", 0), False) in events, TIMEOUT_S), events
        assert early is not None


@pytest.mark.integration
def test_queryable_query_roundtrip(endpoint: str, ks: KeySpace) -> None:
    with _bus(endpoint, inbox=False) as server, _bus(endpoint, inbox=False) as client:
        server.serve(ks.config("agent", 3), lambda: b"slice-of-agent-3")
        server.serve(ks.config("agent", 4), lambda: 1 / 0)  # type: ignore[arg-type, return-value]
        assert client.query(ks.config("agent", 3), TIMEOUT_S) == b"slice-of-agent-3"
        assert client.query(ks.config("agent", 4), TIMEOUT_S) is None  # an error reply
        start = time.monotonic()
        assert client.query(ks.config("agent", 9), 0.3) is None  # nobody serves it
        assert time.monotonic() - start < TIMEOUT_S


@pytest.mark.integration
def test_direct_callbacks_run_on_zenoh_threads(endpoint: str, ks: KeySpace) -> None:
    with _bus(endpoint, inbox=False) as sender, _bus(endpoint, inbox=False) as receiver:
        arrived = threading.Event()
        threads: set[int] = set()
        receiver.subscribe(ks.clock(), lambda key, data: (threads.add(threading.get_ident()), arrived.set()))
        with pytest.raises(RuntimeError):
            receiver.pump()
        deadline = time.monotonic() + TIMEOUT_S
        while not arrived.is_set() and time.monotonic() < deadline:  # bounded poll until the route exists
            sender.publish(ks.clock(), b"tick")
            arrived.wait(0.05)
        assert arrived.is_set()
        assert threading.get_ident() not in threads


@pytest.mark.integration
def test_start_router_on_a_taken_port_fails(endpoint: str) -> None:
    with pytest.raises(zenoh.ZError), start_router(endpoint):
        pass


@pytest.mark.integration
def test_a_client_started_before_its_router_joins_it_within_its_join_timeout() -> None:
    """Zenoh's default gives a client one try; with ``join_timeout_s`` it keeps trying until the router listens
    (a second host's agents may start before its router). A bare socket on the port sees the first try and
    hangs up on it; only then does the router start there."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    errors: list[zenoh.ZError] = []
    sessions: list[zenoh.Session] = []

    def join(timeout_s: float | None) -> None:
        try:
            sessions.append(open_session(ZenohOptions(connect=(ep,), join_timeout_s=timeout_s)))
        except zenoh.ZError as exc:
            errors.append(exc)

    for timeout_s in (None, 20.0):
        with socket.create_server(("127.0.0.1", port)) as listener:
            listener.settimeout(TIMEOUT_S)
            thread = threading.Thread(target=join, args=(timeout_s,), daemon=True)
            thread.start()
            listener.accept()[0].close()  # the client's first try, refused
        if timeout_s is None:
            thread.join(TIMEOUT_S)
            assert len(errors) == 1 and not sessions
            continue
        with start_router(ep) as router:
            thread.join(20.0)
            assert len(errors) == 1 and len(sessions) == 1
            with ZenohBus(sessions[0], owns_session=True) as bus:
                assert [str(z) for z in bus.session.info.routers_zid()] == [str(router.zid())]


@pytest.mark.integration
def test_transport_latency_measures_round_trips() -> None:
    times = transport_latency(5, b"x" * 1000, ZenohOptions())
    assert len(times) == 5 and all(0 < t < 5000 for t in times)
