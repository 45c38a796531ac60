"""``python -m orchestrator.router --listen ENDPOINT --run RUN_ID``: the run's Zenoh router, as a child process.

A session of eclipse-zenoh itself in router mode: nothing else to install. It prints ``ready`` once it
listens, and ends on SIGINT/SIGTERM or once the orchestrator's liveliness token has been gone for the grace
period, so a killed orchestrator leaves no router behind.

With ``--connect ENDPOINT`` (another host's router, or ``up --routers N``'s router 0) it links with that router:
the two route each other's clients' traffic, liveliness tokens and queries (Zenoh's router mesh), and it prints
``ready`` only once the link is up. The orchestrator's token then reaches it through the link.

Secure mode (``--tls-dir DIR --access-control FILE``, as ``up --secure`` starts it): it listens on a ``tls/``
endpoint with DIR's ``router-0`` certificate, accepts only clients whose certificates the run's CA signed
(mutual TLS), and enforces FILE's access control (``orchestrator.processes.secure.access_control``).
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from common.config import ConfigError
from common.stacks import dump_stacks_on_signal
from network.bus import KeySpace, ZenohBus, identity, start_router, tls_files
from network.runtime import EXIT_CONFIG, EXIT_FAILED, POLL_S
from orchestrator.processes.secure import read_policy

log = logging.getLogger(__name__)

# Once told to stop, the router has this long to close its session and exit; past it, faulthandler writes every
# thread's stack to the log and exits 1. Seen on 2026-12-23: in 2 of 13 `up` runs the router did not end within
# the orchestrator's 10 s stop timeout and was killed (exit -9), with every client already gone: a close that
# hangs (zenoh has open reports of such), never reproduced alone. The traceback says where when it comes again.
CLOSE_TIMEOUT_S = 5.0


def main(listen: str, run_id: str, grace_s: float, tls_dir: Path | None = None,
         access_control: Path | None = None, connect: tuple[str, ...] = (), router_id: int = 0) -> int:
    """Run the router until stopped or orphaned (secure with ``tls_dir`` and ``access_control``), linked with the
    routers of ``connect``; its liveliness token is ``alive/router/<router_id>``."""
    logging.basicConfig(level="INFO", stream=sys.stderr, format="%(asctime)s router %(levelname)s: %(message)s")
    dump_stacks_on_signal()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        keys = KeySpace(run_id)
        if (tls_dir is None) != (access_control is None):
            raise ConfigError("--tls-dir", "secure mode needs both --tls-dir and --access-control")
        if tls_dir is not None and connect:  # each router would need the others' traffic in its access control
            raise ConfigError("--connect", "secure mode runs one router: linking routers is not supported")
        tls = None if tls_dir is None else tls_files(tls_dir, identity("router", 0))
        policy = None if access_control is None else read_policy(access_control)
        with start_router(listen, connect=connect, tls=tls, access_control=policy) as session:
            log.info("router %d listening on %s for run %s%s", router_id, listen, run_id,
                     " with mutual TLS and access control" if tls is not None else "")
            if connect and not _linked(session, connect, stop):
                return 0
            return _serve(session, keys, router_id, grace_s, stop)
    except ConfigError as exc:
        log.error("bad configuration: %s", exc)
        return EXIT_CONFIG
    except zenoh.ZError as exc:
        log.error("cannot listen on %s: %s", listen, exc)
        return EXIT_FAILED


def _linked(session: zenoh.Session, connect: tuple[str, ...], stop: threading.Event) -> bool:
    """Wait until the session is linked with another router (False: stopped first)."""
    log.info("linking with %s", ", ".join(connect))
    while not session.info.routers_zid():
        if stop.wait(POLL_S):
            return False
    log.info("linked with router(s) %s", ", ".join(str(z) for z in session.info.routers_zid()))
    return True


def _serve(session: zenoh.Session, keys: KeySpace, router_id: int, grace_s: float, stop: threading.Event) -> int:
    gone_at: list[float | None] = [None]
    run_over = threading.Event()

    def on_orchestrator(_key: str, alive: bool) -> None:
        gone_at[0] = None if alive else time.monotonic()

    with ZenohBus(session) as bus:
        bus.declare_token(keys.alive("router", router_id))
        bus.watch_liveliness(keys.alive("orchestrator", "*"), on_orchestrator)
        # The run's stop message: the run is over, so going away with the orchestrator is then a normal exit.
        # (The router stays up after it: the processes still send their final statuses through it.)
        bus.subscribe(keys.stop(), lambda _key, _payload: run_over.set())
        print("ready", flush=True)
        code = 0
        while not stop.wait(0.1):
            if gone_at[0] is not None and time.monotonic() - gone_at[0] > grace_s:
                if run_over.is_set():
                    log.info("the run is over and the orchestrator gone; stopping")
                else:
                    log.error("the orchestrator is gone; stopping")
                    code = 3
                break
        faulthandler.dump_traceback_later(CLOSE_TIMEOUT_S, exit=True)  # bounds the close below (and the exit)
    return code


def parser() -> argparse.ArgumentParser:
    """The router's command line."""
    p = argparse.ArgumentParser(prog="python -m orchestrator.router", description=__doc__)
    p.add_argument("--listen", required=True, help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run", required=True, help="the run id")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help="link with the router at ENDPOINT (another host's, e.g. tcp/HOSTA:7447); repeatable")
    p.add_argument("--id", type=int, default=0, help="this router's number in the run (its alive/router/ID token)")
    p.add_argument("--orphan-grace", type=float, default=2.0, help="seconds to outlive the orchestrator")
    p.add_argument("--tls-dir", type=Path, metavar="DIR",
                   help="secure mode: DIR's ca.pem and router-0.pem/.key; the endpoint is then tls/HOST:PORT")
    p.add_argument("--access-control", type=Path, metavar="FILE",
                   help="secure mode: the access_control section (JSON) to enforce, written by up --secure")
    return p


if __name__ == "__main__":
    ns = parser().parse_args()
    sys.exit(main(ns.listen, ns.run, ns.orphan_grace, ns.tls_dir, ns.access_control, tuple(ns.connect), ns.id))
