"""The process shell every testbed process shares: join Zenoh, fetch the config slice, run a node, stop.

A process started by hand needs only ``--connect``, ``--run`` and its role and id (docs/processes.md, "Across
machines"): it asks the orchestrator for its resolved slice of the scenario over a Zenoh query, builds its node,
declares its liveliness token and pumps its bus until a stop message, SIGINT/SIGTERM, or the orchestrator's token
is gone for longer than the grace period (so no process outlives a killed orchestrator).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import zenoh

from common.config import ConfigError
from common.stacks import dump_stacks_on_signal
from network import wire
from network.bus import (
    KeySpace,
    ZenohBus,
    ZenohOptions,
    add_zenoh_args,
    identity,
    open_session,
    tls_files,
    zenoh_options_from_args,
)
from network.trace import TraceRecorder

log = logging.getLogger(__name__)

EXIT_OK, EXIT_CONFIG, EXIT_FAILED, EXIT_INTERRUPTED = 0, 2, 3, 130
POLL_S = 0.05  # the longest a loop waits before it looks at its stop conditions again
HEARTBEAT_S = 5.0  # a running process restates its counters and queue lengths this often (a soak watches them)


class Node(Protocol):
    """What a process runs: event handlers on the bus, plus a poll for timed work."""

    def poll(self) -> float | None:
        """Do timed work; seconds until it wants to be polled again (None: no timed work)."""
        ...

    def status(self) -> wire.StatusMessage:
        """The node's account (counters) for its final status message."""
        ...

    def close(self) -> None:
        """Release what the node holds (the PX4 vehicles, for the plant)."""
        ...


@dataclass(frozen=True)
class ProcessOptions:
    """How a testbed process joins a run.

    Attributes:
        role: ``network``, ``plant`` or ``agent``.
        id: the vehicle id for agents, 0 otherwise.
        run_id: the run's id: its keys live under ``edmpc/<run_id>/``.
        zenoh: how to join Zenoh.
        config_timeout_s: how long to wait for the orchestrator to serve the config slice (s): as long as
            ``up``'s ``--ready-timeout``, since a hundred processes starting together on 2 cores take most of a
            minute to import and join, and their orchestrator answers them all in that time.
        orphan_grace_s: how long the process outlives the orchestrator's liveliness token (s).
        join_timeout_s: how long to keep trying the router before exiting 3 (s): on a second host the agents
            may start before their router listens.
        log_level: logging level name.
        tls_dir: secure mode: the folder of the run's CA certificate and of this process's certificate and key
            (``<role>-<id>.pem``, ``<role>-<id>.key``); None: plain TCP.
        trace_dir: where the process writes its per-hop trace (:mod:`network.trace`); None: no trace.
    """

    role: str
    id: int
    run_id: str
    zenoh: ZenohOptions
    config_timeout_s: float = 120.0
    orphan_grace_s: float = 2.0
    join_timeout_s: float = 30.0
    log_level: str = "INFO"
    tls_dir: str | None = None
    trace_dir: str | None = None

    @property
    def identity(self) -> str:
        """``<role>-<id>``: the common name of the process's certificate in secure mode."""
        return identity(self.role, self.id)

    def session_options(self) -> ZenohOptions:
        """The Zenoh options, with this process's TLS files in secure mode.

        Raises:
            ConfigError: naming ``--tls-dir`` (a file missing, a key readable by others) or the endpoint
                option (a ``tcp/`` endpoint in secure mode).
        """
        zenoh_opts = dataclasses.replace(self.zenoh, join_timeout_s=self.join_timeout_s)
        if self.tls_dir is None:
            return zenoh_opts
        return dataclasses.replace(zenoh_opts, tls=tls_files(self.tls_dir, self.identity))


def process_parser(role: str, description: str, with_id: bool) -> argparse.ArgumentParser:
    """The command line of a testbed process: ``--run``, ``--id`` (agents), the Zenoh options."""
    parser = argparse.ArgumentParser(prog=f"python -m {role}", description=description)
    parser.add_argument("--run", required=True, metavar="RUN_ID", help="the run to join (its key prefix)")
    if with_id:
        parser.add_argument("--id", type=int, required=True, help="vehicle id (1 = leader)")
    parser.add_argument("--config-timeout", type=float, default=120.0,
                        help="seconds to wait for the config (120)")
    parser.add_argument("--orphan-grace", type=float, default=2.0,
                        help="seconds to outlive the orchestrator's liveliness token (2)")
    parser.add_argument("--join-timeout", type=float, default=30.0,
                        help="seconds to keep trying the router before exiting 3 (30)")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_zenoh_args(parser)
    parser.add_argument("--tls-dir", metavar="DIR",
                        help="secure mode: mutual TLS with DIR's ca.pem and this process's ROLE-ID.pem and ROLE-ID.key "
                             "(mode 0600); the endpoints are then tls/HOST:PORT")
    parser.add_argument("--trace-dir", metavar="DIR",
                        help="write this process's per-hop trace to DIR/trace-ROLE-ID.csv at its end (network.trace)")
    return parser


def options_from_args(role: str, ns: argparse.Namespace) -> ProcessOptions:
    """The typed options of a parsed command line."""
    return ProcessOptions(
        role=role,
        id=getattr(ns, "id", 0),
        run_id=ns.run,
        zenoh=zenoh_options_from_args(ns),
        config_timeout_s=ns.config_timeout,
        orphan_grace_s=ns.orphan_grace,
        join_timeout_s=ns.join_timeout,
        log_level=ns.log_level,
        tls_dir=ns.tls_dir,
        trace_dir=ns.trace_dir,
    )


class _StopFlag:
    def __init__(self) -> None:
        self.reason = ""
        self.signalled = False

    def set(self, reason: str, signalled: bool = False) -> None:
        if not self.reason:
            self.reason, self.signalled = reason, signalled


def join(opts: ProcessOptions) -> zenoh.Session | int:
    """The process's Zenoh session, or the exit code after saying why there is none: 2 for a bad
    configuration (an endpoint, ``--tls-dir``), 3 when the router is not there or refuses the TLS handshake."""
    try:
        KeySpace(opts.run_id)  # a bad run id is a configuration error too
        return open_session(opts.session_options())
    except ConfigError as exc:
        log.error("bad configuration: %s", exc)
        return EXIT_CONFIG
    except zenoh.ZError as exc:
        log.error("cannot join the router %s: %s", ", ".join(opts.zenoh.connect) or "(config)", exc)
        return EXIT_FAILED


def run_process(opts: ProcessOptions, make_node: Callable[[dict[str, Any], ZenohBus, KeySpace], Node]) -> int:
    """Run one testbed process to its end; returns the exit code.

    Args:
        opts: how to join the run.
        make_node: builds the node from the config slice (raises ConfigError on a bad slice).
    """
    logging.basicConfig(level=opts.log_level, stream=sys.stderr,
                        format=f"%(asctime)s {opts.role}-{opts.id} %(levelname)s %(name)s: %(message)s")
    dump_stacks_on_signal()
    stop = _StopFlag()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.set(signal.Signals(signum).name, True))
    session = join(opts)
    if isinstance(session, int):
        return session
    keys = KeySpace(opts.run_id)
    trace = TraceRecorder(Path(opts.trace_dir), opts.identity) if opts.trace_dir else None
    with ZenohBus(session, inbox=True, owns_session=True, trace=trace) as bus:
        payload = bus.query(keys.config(opts.role, opts.id), opts.config_timeout_s)
        if payload is None:
            log.error("no config for %s %d from run %s within %.0f s", opts.role, opts.id, opts.run_id,
                      opts.config_timeout_s)
            return EXIT_FAILED
        try:
            node = make_node(wire.decode_config(payload), bus, keys)
        except (ConfigError, wire.WireError) as exc:
            log.error("bad configuration slice: %s", exc)
            return EXIT_CONFIG
        except Exception:  # a backend that cannot start (PX4 not reachable, ...): a failed process, logged
            log.exception("%s %d could not start", opts.role, opts.id)
            return EXIT_FAILED
        try:
            return _serve(opts, node, bus, keys, stop)
        finally:
            node.close()


def _heartbeat(node: Node, bus: ZenohBus) -> wire.StatusMessage:
    """``running`` (``done`` for a node that has finished its run, the plant: the orchestrator keeps the newest
    status, and a heartbeat due right after the plant's done, as after the hil plant's landing, hid it): the node's
    counters so far, and how many callbacks wait in its inbox."""
    st = node.status()
    inbox = bus.inbox.qsize() if bus.inbox is not None else 0
    state = "done" if getattr(node, "done", False) else "running"
    return dataclasses.replace(st, state=state, counters={**st.counters, "inbox": inbox})


def _serve(opts: ProcessOptions, node: Node, bus: ZenohBus, keys: KeySpace, stop: _StopFlag) -> int:
    """Pump the bus for the node until a stop message, a signal, or the orchestrator is gone."""

    def on_stop(_key: str, data: bytes) -> None:
        try:
            stop.set(wire.decode(data, wire.StopMessage).reason or "stop")
        except wire.WireError as exc:
            log.debug("rejected stop: %s", exc)

    orphaned_at: list[float | None] = [None]

    def on_orchestrator(key: str, alive: bool) -> None:
        log.debug("orchestrator token %s: %s", key, "alive" if alive else "gone")
        orphaned_at[0] = None if alive else time.monotonic()

    bus.subscribe(keys.stop(), on_stop)
    bus.watch_liveliness(keys.alive("orchestrator", "*"), on_orchestrator)
    bus.declare_token(keys.alive(opts.role, opts.id))
    ready = wire.StatusMessage(id=opts.id, seq=0, k=0, role=opts.role, state="ready")
    bus.publish(keys.status(opts.role, opts.id), wire.encode(ready))
    # the router(s) it joined, by Zenoh id (each router logs its own): where a process sits on the router mesh
    log.info("%s %d ready in run %s via router %s", opts.role, opts.id, opts.run_id,
             ",".join(str(zid) for zid in bus.session.info.routers_zid()) or "none")
    next_beat = time.monotonic() + HEARTBEAT_S
    while not stop.reason:
        if time.monotonic() >= next_beat:
            next_beat += HEARTBEAT_S
            bus.publish(keys.status(opts.role, opts.id), wire.encode(_heartbeat(node, bus)))
        try:
            wait = node.poll()
            bus.pump(POLL_S if wait is None else min(max(wait, 0.0), POLL_S))
        except Exception as exc:  # the node cannot go on (an autopilot lost, ...): a failed process, said so
            log.exception("%s %d failed", opts.role, opts.id)
            failed = wire.StatusMessage(id=opts.id, seq=1, k=0, role=opts.role, state="error",
                                        counters={}, detail=f"{exc}"[:wire.MAX_STRING])
            bus.publish(keys.status(opts.role, opts.id), wire.encode(failed))
            bus.pump_until(lambda: False, 0.5)  # bounded: let the status leave before the session closes
            return EXIT_FAILED
        if orphaned_at[0] is not None and time.monotonic() - orphaned_at[0] > opts.orphan_grace_s:
            log.error("the orchestrator is gone; stopping")
            return EXIT_FAILED
    final = node.status()
    bus.publish(keys.status(opts.role, opts.id), wire.encode(final))
    # Linger until the orchestrator, which waits for every final status, lets go of its token: closing the
    # session at once can lose the status still on its way (bounded: the orchestrator may be gone).
    if not stop.signalled:
        bus.pump_until(lambda: orphaned_at[0] is not None, opts.orphan_grace_s + 3.0)
    log.info("%s %d stopped (%s)", opts.role, opts.id, stop.reason)
    return EXIT_INTERRUPTED if stop.signalled else EXIT_OK
