"""The transport: the one place that builds Zenoh configs and sessions, the key space, and the Bus interface.

Every process builds its session here (``--mode/--connect/--listen/--config/--cfg``, like zenoh-python's
``examples/common/common.py``) and talks through a :class:`Bus`: :class:`ZenohBus` over a real session, or
:class:`InMemoryBus`, synchronous and deterministic, for unit tests and the in-memory closed loop.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import json
import logging
import os
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, Literal, Protocol, get_args

import zenoh

from common.config import ConfigError
from network.trace import TraceRecorder
from network.wire import WireError

log = logging.getLogger(__name__)

QUERY_ATTEMPT_S = 5.0  # a query's one attempt: past it, asked again (ZenohBus.query)

Mode = Literal["peer", "client", "router"]
MODES: tuple[str, ...] = get_args(Mode)
Callback = Callable[[str, bytes], None]
Id = int | str  # a vehicle id (or a role name), or a wildcard "*" / "**"
_FORBIDDEN = set("/*$?#")
CA_FILE = "ca.pem"  # in a --tls-dir: the run's CA certificate


def identity(role: str, id_: int) -> str:
    """A process's identity, ``<role>-<id>`` (``agent-3``): its certificate's common name in secure mode."""
    return f"{role}-{id_}"


def tls_file_names(identity: str) -> tuple[str, str]:
    """The certificate's and the private key's file names of ``identity`` (``agent-3``) in a ``--tls-dir``."""
    return f"{identity}.pem", f"{identity}.key"


@dataclasses.dataclass(frozen=True)
class TlsFiles:
    """Mutual TLS of one process (secure mode): paths of the run's CA certificate and of the process's own
    certificate and private key. Only the paths go into the Zenoh config; Zenoh reads the files.

    Attributes:
        ca: the CA certificate that the other end's certificate must be signed by.
        certificate: this process's certificate (its common name is the identity the router's ACL knows).
        private_key: its private key (a file of mode 0600).
    """

    ca: str
    certificate: str
    private_key: str


def tls_files(directory: str | Path, identity: str) -> TlsFiles:
    """The TLS files of ``identity`` in ``directory`` (a run's ``secrets/``, or a copy of what is yours).

    Raises:
        ConfigError: for ``--tls-dir``: a file is missing, or the key can be read by others than its owner.
    """
    folder = Path(directory).expanduser().resolve()
    cert_name, key_name = tls_file_names(identity)
    files = TlsFiles(str(folder / CA_FILE), str(folder / cert_name), str(folder / key_name))
    for path in (files.ca, files.certificate, files.private_key):
        if not os.access(path, os.R_OK):
            raise ConfigError("--tls-dir", f"{path} is missing or unreadable (the files of {identity} are expected)")
    if (mode := os.stat(files.private_key).st_mode & 0o777) & 0o077:
        raise ConfigError("--tls-dir", f"{files.private_key} has mode {mode:04o}: a private key must be 0600")
    return files


@dataclasses.dataclass(frozen=True)
class ZenohOptions:
    """How a process joins Zenoh.

    Attributes:
        mode: session mode; ``None`` keeps the config file's (else Zenoh's default, peer). Our processes are
            clients of a router by default: all traffic goes through it and no process opens a listener.
        connect: endpoints to connect to, e.g. ``tcp/127.0.0.1:7447``; empty keeps the file's.
        listen: endpoints to listen on; empty keeps the file's (a router's default is ``tcp/[::]:7447``).
        config_file: path of a Zenoh JSON5 config file, applied first.
        cfg: ``KEY:VALUE`` overrides applied last: KEY a config path, VALUE JSON5
            (``transport/unicast/max_links:2``).
        no_multicast_scouting: turn multicast scouting off, so runs on one LAN never find each other.
        tls: secure mode: mutual TLS with these files, on ``tls/`` endpoints only (every endpoint must be one).
        join_timeout_s: how long a client keeps trying its ``connect`` endpoints before opening fails (s); None
            keeps Zenoh's (one try for a client), so a process started a moment before its router gives up.
    """

    mode: Mode | None = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    cfg: tuple[str, ...] = ()
    no_multicast_scouting: bool = True
    tls: TlsFiles | None = None
    join_timeout_s: float | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError("mode", f"{self.mode!r} is not one of {', '.join(MODES)}")
        if self.join_timeout_s is not None and not self.join_timeout_s >= 0:
            raise ConfigError("--join-timeout", f"{self.join_timeout_s}: seconds, at least 0")
        if self.tls is not None:
            for name, endpoints in (("--connect", self.connect), ("--listen", self.listen)):
                for endpoint in endpoints:
                    if not endpoint.startswith("tls/"):
                        raise ConfigError(name, f"{endpoint!r}: with --tls-dir every endpoint is tls/HOST:PORT")


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--mode/--connect/--listen/--config/--cfg`` and ``--multicast-scouting`` to ``parser``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", "-m", choices=MODES, help="session mode (default: client or the --config's)")
    group.add_argument("--connect", "-e", metavar="ENDPOINT", action="append", help="endpoint to connect to")
    group.add_argument("--listen", "-l", metavar="ENDPOINT", action="append", help="endpoint to listen on")
    group.add_argument("--config", "-c", metavar="FILE", help="a Zenoh JSON5 configuration file")
    group.add_argument("--cfg", metavar="KEY:VALUE", action="append", default=[],
                       help="a config override, VALUE in JSON5: --cfg='transport/unicast/max_links:2'")
    group.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting (off)")


def zenoh_options_from_args(ns: argparse.Namespace) -> ZenohOptions:
    """The :class:`ZenohOptions` of arguments parsed by a parser given :func:`add_zenoh_args`."""
    return ZenohOptions(
        mode=ns.mode or (None if ns.config else "client"),
        connect=tuple(ns.connect or ()),
        listen=tuple(ns.listen or ()),
        config_file=ns.config,
        cfg=tuple(ns.cfg),
        no_multicast_scouting=not ns.multicast_scouting,
    )


def zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """Build the Zenoh config: the file, then the flags, then the ``--cfg`` overrides.

    Raises:
        ConfigError: an unreadable ``--config`` file, or a malformed or rejected ``--cfg`` override.
    """
    try:
        conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise ConfigError("--config", f"{opts.config_file}: {exc}") from None
    if opts.mode is not None:
        conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    if opts.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if opts.join_timeout_s is not None:  # retry every 0.2-1 s: a router coming up is joined within a second
        conf.insert_json5("connect/timeout_ms", json.dumps(round(opts.join_timeout_s * 1000)))
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 1000,
                                                       "period_increase_factor": 2}))
    if opts.tls is not None:
        tls = {"root_ca_certificate": opts.tls.ca, "enable_mtls": True,
               "connect_certificate": opts.tls.certificate, "connect_private_key": opts.tls.private_key}
        if opts.mode == "router":
            tls |= {"listen_certificate": opts.tls.certificate, "listen_private_key": opts.tls.private_key}
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))  # no other link, in or out
        for name, value in tls.items():
            conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    for item in opts.cfg:
        key, sep, value = item.partition(":")  # the first ':' only: values may hold endpoints
        if not (sep and key and value):
            raise ConfigError("--cfg", f"expected KEY:VALUE, got {item!r}")
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise ConfigError("--cfg", f"{item!r} rejected: {str(exc).split(' at /', 1)[0]}") from None
    return conf


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a Zenoh session (a context manager: ``with open_session(opts) as session:``)."""
    log.info("zenoh: %s session, connect %s, listen %s", opts.mode or "file", opts.connect, opts.listen)
    return zenoh.open(zenoh_config(opts))


@contextlib.contextmanager
def start_router(listen_endpoint: str, *, connect: tuple[str, ...] = (), cfg: tuple[str, ...] = (),
                 tls: TlsFiles | None = None, access_control: Mapping[str, Any] | None = None
                 ) -> Iterator[zenoh.Session]:
    """Run an in-process Zenoh router on ``listen_endpoint`` (e.g. ``tcp/127.0.0.1:7447``) while in the block.

    It skips the scouting delay at opening (0.5 s by default): there is no multicast scouting to wait for.

    Args:
        listen_endpoint: where to listen (``tls/127.0.0.1:7447`` with ``tls``).
        connect: other routers to link with (a mesh: each routes the others' clients' traffic); Zenoh keeps
            trying an endpoint that does not answer yet.
        cfg: further ``KEY:VALUE`` overrides.
        tls: secure mode: the router's certificate and the CA its clients' certificates must be signed by.
        access_control: Zenoh's ``access_control`` section (``orchestrator.processes.secure.access_control``).

    Raises:
        zenoh.ZError: the endpoint cannot be listened on (e.g. the port is taken).
        ConfigError: the TLS files or the access control are rejected.
    """
    if access_control is not None:
        cfg = (*cfg, f"access_control:{json.dumps(access_control)}")
    opts = ZenohOptions(mode="router", listen=(listen_endpoint,), connect=connect, cfg=("scouting/delay:0", *cfg),
                        tls=tls)
    with open_session(opts) as session:
        log.info("zenoh: router %s listening on %s", session.zid(), listen_endpoint)
        yield session


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _chunk(value: Id, kind: str) -> str:
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return str(value)
    if isinstance(value, str) and value and (value in ("*", "**") or not _FORBIDDEN & set(value)):
        return value
    raise ValueError(f"{kind} key: {value!r} is neither an id, a name nor a wildcard")


class KeySpace:
    """The keys of one run, all under ``edmpc/<run_id>``; any id or role may also be ``"*"`` or ``"**"``."""

    ROOT = "edmpc"

    def __init__(self, run_id: str) -> None:
        """Check ``run_id`` (non-empty, none of ``/ * $ ? #``), else raise ConfigError for ``run_id``."""
        if not run_id or _FORBIDDEN & set(run_id):
            raise ConfigError("run_id", f"{run_id!r} must be non-empty without any of / * $ ? #")
        self.run_id = run_id
        self.prefix = f"{self.ROOT}/{run_id}"

    def _key(self, kind: str, *ids: Id) -> str:
        return "/".join((self.prefix, kind, *(_chunk(i, kind) for i in ids)))

    def ctrl(self, i: Id) -> str:
        """Agent ``i``'s control for the plant, with its account of the step (the recorder's time series)."""
        return self._key("ctrl", i)

    def tx(self, i: Id) -> str:
        """Agent ``i``'s outgoing plans, taken up by the network emulator."""
        return self._key("tx", i)

    def rx(self, dst: Id, src: Id) -> str:
        """A plan of ``src`` delivered by the network to ``dst``."""
        return self._key("rx", dst, src)

    def clock(self) -> str:
        """The plant's step: every vehicle's state and, in lockstep, the clock."""
        return self._key("clock")

    def deliveries(self) -> str:
        """The network's end of deliveries of a step."""
        return self._key("deliveries")

    def link_records(self) -> str:
        """The network's per-message link records (sent, delivered or dropped)."""
        return self._key("links")

    def status(self, role: str, id_: Id) -> str:
        """A process's status reports."""
        return self._key("status", role, id_)

    def stop(self) -> str:
        """The orchestrator's stop."""
        return self._key("stop")

    def config(self, role: str, id_: Id) -> str:
        """The queryable that serves a process's resolved config slice."""
        return self._key("config", role, id_)

    def alive(self, role: str, id_: Id) -> str:
        """A process's liveliness token."""
        return self._key("alive", role, id_)

    def id_from_key(self, key: str, position: int) -> int:
        """The id in chunk ``position`` of ``key`` after the prefix (0 is the kind; negative: from the end).

        ``id_from_key(rx(2, 1), -1) == 1`` (the sender), ``id_from_key(state(3), 1) == 3``.

        Raises:
            WireError: the key is not of this run or that chunk is not a canonical non-negative integer (so
                receivers count the message as rejected).
        """
        chunks = key.removeprefix(self.prefix + "/").split("/") if key.startswith(self.prefix + "/") else []
        chunk = chunks[position] if -len(chunks) <= position < len(chunks) else ""
        if not (chunk.isascii() and chunk.isdigit() and str(int(chunk)) == chunk):
            raise WireError(f"key {key!r} has no id at position {position}")
        return int(chunk)


def key_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches ``key_expr`` as in Zenoh: ``*`` one chunk, ``**`` zero or more."""
    pattern, chunks = key_expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(pattern):
            return j == len(chunks)
        if pattern[i] == "**":
            return match(i + 1, j) or (j < len(chunks) and match(i, j + 1))
        return j < len(chunks) and pattern[i] in ("*", chunks[j]) and match(i + 1, j + 1)

    return match(0, 0)


class Bus(Protocol):
    """What processes need of a transport: publish bytes on a key, call back on a key expression."""

    def publish(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on the concrete ``key``."""

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        """Call ``callback(key, payload)`` for every message on a key matching ``key_expr``."""

    def close(self) -> None:
        """Release everything declared through this bus."""


class InMemoryBus:
    """A synchronous, deterministic bus: :meth:`publish` queues, :meth:`pump` delivers in publication order.

    Attributes:
        counts: messages published per key.
        last: the latest payload published per key.
    """

    def __init__(self) -> None:
        """Start with no subscribers and an empty queue."""
        self._subs: list[tuple[str, Callback]] = []
        self._matching: dict[str, list[Callback]] = {}  # key -> its subscribers' callbacks, until a subscribe
        self._queue: collections.deque[tuple[str, bytes]] = collections.deque()
        self._pumping = False
        self.counts: collections.Counter[str] = collections.Counter()
        self.last: dict[str, bytes] = {}

    def publish(self, key: str, payload: bytes) -> None:
        """Queue ``payload`` on ``key``, a concrete key (no wildcards, no empty chunks)."""
        if "*" in key or "" in key.split("/"):
            raise ValueError(f"cannot publish on {key!r}: not a concrete key")
        self._queue.append((key, bytes(payload)))
        self.counts[key] += 1
        self.last[key] = bytes(payload)

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        """Deliver messages on keys matching ``key_expr`` to ``callback``, from the next delivery on."""
        self._subs.append((key_expr, callback))
        self._matching.clear()

    def pump(self, timeout_s: float = 0.0) -> int:
        """Deliver queued messages in order, including those published by callbacks, until none is left.

        Args:
            timeout_s: ignored (the signature of :meth:`ZenohBus.pump`).

        Returns:
            The number of messages delivered (0 if called from inside a callback: the outer pump delivers).
        """
        if self._pumping:
            return 0
        self._pumping, delivered = True, 0
        try:
            while self._queue:
                key, payload = self._queue.popleft()
                delivered += 1
                callbacks = self._matching.get(key)
                if callbacks is None:
                    callbacks = self._matching[key] = [cb for expr, cb in self._subs if key_matches(expr, key)]
                for callback in callbacks:
                    callback(key, payload)
        finally:
            self._pumping = False
        return delivered

    def close(self) -> None:
        """Drop subscribers and queued messages."""
        self._subs.clear()
        self._matching.clear()
        self._queue.clear()



class ZenohBus:
    """A :class:`Bus` over a Zenoh session, plus liveliness and query/reply.

    Publications are reliable and block on congestion, so lockstep messages are never dropped. With
    ``inbox=True``, subscriber and liveliness callbacks are queued and run by :meth:`pump` on the caller's
    thread, so a process loop stays single-threaded; otherwise they run on Zenoh's threads. Queryable
    handlers (:meth:`serve`) always run on Zenoh's threads.

    With ``poll_s`` (and ``inbox``), subscriptions are polled: samples wait in Zenoh's own channel and
    :meth:`pump` runs their callbacks in batches, at most every ``poll_s`` s. That is for a process that
    records: no Python runs per sample as it arrives, so the process takes no CPU from the run's critical path
    at each message, and its loop wakes ``1 / poll_s`` times a second, not once per message.
    """

    POLLED_CAPACITY = 1 << 20  # samples a polled subscription holds before Zenoh's receive blocks

    def __init__(self, session: zenoh.Session, *, inbox: bool = False, owns_session: bool = False,
                 poll_s: float | None = None, trace: TraceRecorder | None = None) -> None:
        """Wrap ``session``; with ``owns_session``, :meth:`close` closes it too; with ``trace``, every message
        published and received is recorded (:mod:`network.trace`) and written at close."""
        if poll_s is not None and not inbox:
            raise ValueError("polled subscriptions need inbox=True")
        if poll_s is not None and trace is not None:
            raise ValueError("a polled subscription is not traced")
        self.session = session
        self._trace = trace
        self.inbox: queue.Queue[tuple[Callable[..., None], tuple]] | None = queue.Queue() if inbox else None
        self._poll_s = poll_s
        self._polled: list[tuple[Any, Callback]] = []
        self._next_poll = 0.0
        self._owns_session = owns_session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []
        self._alive: set[str] = set()  # tokens this bus's watches hold alive (see alive_keys)
        self._lock = threading.Lock()
        self._closed = False

    def _dispatch(self, callback: Callable[..., None], *args: Any) -> None:
        if self.inbox is not None:
            self.inbox.put((callback, args))
            return
        try:
            callback(*args)
        except Exception:
            log.exception("callback %r failed", callback)

    def _declare(self, entity: Any) -> Any:
        with self._lock:
            self._declared.append(entity)
        return entity

    def publish(self, key: str, payload: bytes) -> None:
        """Publish through the publisher of ``key``, declared on first use."""
        with self._lock:
            if self._closed:
                return  # a callback that outlived close(): nothing goes out any more
            if (publisher := self._publishers.get(key)) is None:
                publisher = self._publishers[key] = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
        if self._trace is not None:
            self._trace.event("pub", key, payload)
        publisher.put(payload)

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        """Call ``callback(key, payload)`` for every sample on a key matching ``key_expr``."""
        if self._poll_s is not None:
            subscriber = self.session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(self.POLLED_CAPACITY))
            with self._lock:
                self._polled.append((subscriber, callback))
            self._declare(subscriber)
            return

        trace = self._trace
        handler = trace.handler(callback) if trace is not None else callback

        def on_sample(sample: zenoh.Sample) -> None:
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            if trace is not None:
                trace.event("arr", key, payload)
            self._dispatch(handler, key, payload)

        self._declare(self.session.declare_subscriber(key_expr, on_sample))

    def pump(self, timeout_s: float = 0.0) -> int:
        """Run queued callbacks: wait up to ``timeout_s`` s for the first, then run the rest queued by then.

        Returns:
            The number of callbacks run (a callback's exception propagates; the rest stay queued).
        """
        if self.inbox is None:
            raise RuntimeError("pump() needs ZenohBus(..., inbox=True)")
        ran = 0
        if self._poll_s is not None:
            # wait for the next poll (an inbox item, a liveliness change, ends the wait early), then drain
            wait = min(self._next_poll - time.monotonic(), timeout_s)
            ran += self._run_inbox(wait)
            if time.monotonic() >= self._next_poll:
                self._next_poll = time.monotonic() + self._poll_s
                ran += self._drain_polled()
            return ran + self._run_inbox(0.0)
        return self._run_inbox(timeout_s)

    def _drain_polled(self) -> int:
        ran = 0
        with self._lock:
            polled = list(self._polled)
        for subscriber, callback in polled:
            while (sample := subscriber.try_recv()) is not None:
                ran += 1
                callback(str(sample.key_expr), sample.payload.to_bytes())
        return ran

    def _run_inbox(self, timeout_s: float) -> int:
        ran = 0
        try:
            item = self.inbox.get(timeout=timeout_s) if timeout_s > 0 else self.inbox.get_nowait()
            while True:
                callback, args = item
                ran += 1
                callback(*args)
                item = self.inbox.get_nowait()
        except queue.Empty:
            return ran

    def pump_until(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Pump until ``condition()`` holds or ``timeout_s`` s have passed; whether it holds."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            if (remaining := deadline - time.monotonic()) <= 0:
                return False
            self.pump(remaining)
        return True

    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token on ``key`` (a context manager; undeclared by :meth:`close` too)."""
        return self._declare(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, on_change: Callable[[str, bool], None]) -> None:
        """Call ``on_change(key, alive)`` as tokens matching ``key_expr`` appear (True) or vanish (False).

        Tokens present at the call are reported too.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            key, alive = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                (self._alive.add if alive else self._alive.discard)(key)
            self._dispatch(on_change, key, alive)

        self._declare(self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

    def alive_keys(self, key_expr: str, timeout_s: float) -> list[str]:
        """The sorted keys of the liveliness tokens matching ``key_expr`` (waits at most ``timeout_s`` s).

        In a session that also holds a liveliness subscriber, Zenoh 1.10's liveliness get now and then misses
        a token (3 in 500 gets on loopback), so the tokens this bus's watches hold alive are added in.
        """
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        keys = {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}
        with self._lock:
            keys |= {key for key in self._alive if key_matches(key_expr, key)}
        return sorted(keys)

    def serve(self, key: str, handler: Callable[[], bytes]) -> None:
        """Answer queries on ``key`` with ``handler()``, run on a Zenoh thread (a failure replies error)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key, handler())
            except Exception as exc:
                log.exception("queryable %s failed", key)
                query.reply_err(f"{type(exc).__name__}: {exc}".encode())

        self._declare(self.session.declare_queryable(key, on_query))

    def query(self, key: str, timeout_s: float) -> bytes | None:
        """The reply to a query on ``key``, or None after an error reply or ``timeout_s`` s without one.

        With no queryable yet (a process started before the orchestrator serves), it asks again every 50 ms; an
        attempt that has no reply after QUERY_ATTEMPT_S is asked again too: a get can wait for a final reply from
        a face that never sends one (zenoh issue 2454: a router that went away), and once, in CI, an agent behind a
        second router waited out the whole 120 s without its configuration while its twin got it.
        """
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            for reply in self.session.get(key, timeout=min(remaining, QUERY_ATTEMPT_S)):
                if reply.ok is None:
                    log.error("query %s: error reply %r", key, reply.err.payload.to_bytes())
                    return None
                return reply.ok.payload.to_bytes()
            threading.Event().wait(min(0.05, max(deadline - time.monotonic(), 0.0)))
        return None

    def close(self) -> None:
        """Undeclare every publisher, subscriber, queryable and token; close the session if owned."""
        with self._lock:
            self._closed = True
            # subscribers, queryables and tokens first: a callback still running may publish, and a publisher
            # undeclared under it fails ("Already borrowed", seen in bench's echo)
            entities = [*reversed(self._declared), *self._publishers.values()]
            self._declared.clear()
            self._publishers.clear()
        for entity in entities:
            try:
                entity.undeclare()
            except (zenoh.ZError, RuntimeError) as exc:  # closing the session releases it all the same
                log.debug("undeclare %r: %s", entity, exc)
        if self._owns_session:
            self.session.close()
        if self._trace is not None:
            try:
                self._trace.write()
            except OSError as exc:  # a trace that cannot be written must not fail the process's exit
                log.warning("trace not written to %s: %s", self._trace.path, exc)

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def transport_latency(n_messages: int, payload: bytes, opts: ZenohOptions) -> list[float]:
    """Round-trip times (ms) of ``payload`` between two sessions: published, echoed back, received.

    Without ``opts.connect``, both sessions connect to an in-process router on a free loopback port.

    Raises:
        TimeoutError: the echo path was not up within 5 s, or a round trip took longer than 5 s.
    """
    with contextlib.ExitStack() as stack:
        if not opts.connect:
            endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
            stack.enter_context(start_router(endpoint))
            opts = dataclasses.replace(opts, connect=(endpoint,))
        ping_key, pong_key = (f"edmpc/bench-{uuid.uuid4().hex[:8]}/{name}" for name in ("ping", "pong"))
        pinger = stack.enter_context(ZenohBus(open_session(opts), owns_session=True))
        echoer = stack.enter_context(ZenohBus(open_session(opts), owns_session=True))
        echoer.subscribe(ping_key, lambda _key, data: echoer.publish(pong_key, data))
        expected, arrived = [0], threading.Event()

        def on_pong(_key: str, data: bytes) -> None:
            if data[:8] == expected[0].to_bytes(8, "little"):
                arrived.set()

        pinger.subscribe(pong_key, on_pong)
        deadline = time.monotonic() + 5.0
        pinger.publish(ping_key, bytes(8) + payload)
        while not arrived.wait(0.1):  # warm-up: ping until both subscriptions have reached the router
            if time.monotonic() > deadline:
                raise TimeoutError("transport_latency: no echo within 5 s")
            pinger.publish(ping_key, bytes(8) + payload)
        times_ms = []
        for seq in range(1, n_messages + 1):
            expected[0] = seq
            arrived.clear()
            start = time.perf_counter()
            pinger.publish(ping_key, seq.to_bytes(8, "little") + payload)
            if not arrived.wait(5.0):
                raise TimeoutError(f"transport_latency: message {seq} not echoed within 5 s")
            times_ms.append((time.perf_counter() - start) * 1e3)
        return times_ms
