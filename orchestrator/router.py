"""``python -m orchestrator.router --listen ENDPOINT --run RUN_ID``: the run's Zenoh router, as a child process.

A session of eclipse-zenoh itself in router mode: nothing else to install. It prints ``ready`` once it
listens, and ends on SIGINT/SIGTERM or once the orchestrator's liveliness token has been gone for the grace
period, so a killed orchestrator leaves no router behind.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from network.bus import KeySpace, ZenohBus, start_router

log = logging.getLogger(__name__)


def main(listen: str, run_id: str, grace_s: float) -> int:
    """Run the router until stopped or orphaned."""
    logging.basicConfig(level="INFO", stream=sys.stderr, format="%(asctime)s router %(levelname)s: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = KeySpace(run_id)
    gone_at: list[float | None] = [None]
    run_over = threading.Event()

    def on_orchestrator(_key: str, alive: bool) -> None:
        gone_at[0] = None if alive else time.monotonic()

    with start_router(listen) as session, ZenohBus(session) as bus:
        bus.declare_token(keys.alive("router", 0))
        bus.watch_liveliness(keys.alive("orchestrator", "*"), on_orchestrator)
        # The run's stop message: the run is over, so going away with the orchestrator is then a normal exit.
        # (The router stays up after it: the processes still send their final statuses through it.)
        bus.subscribe(keys.stop(), lambda _key, _payload: run_over.set())
        print("ready", flush=True)
        log.info("router listening on %s for run %s", listen, run_id)
        while not stop.wait(0.1):
            if gone_at[0] is not None and time.monotonic() - gone_at[0] > grace_s:
                if run_over.is_set():
                    log.info("the run is over and the orchestrator gone; stopping")
                    return 0
                log.error("the orchestrator is gone; stopping")
                return 3
    return 0


def parser() -> argparse.ArgumentParser:
    """The router's command line."""
    p = argparse.ArgumentParser(prog="python -m orchestrator.router", description=__doc__)
    p.add_argument("--listen", required=True, help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run", required=True, help="the run id")
    p.add_argument("--orphan-grace", type=float, default=2.0, help="seconds to outlive the orchestrator")
    return p


if __name__ == "__main__":
    ns = parser().parse_args()
    sys.exit(main(ns.listen, ns.run, ns.orphan_grace))
