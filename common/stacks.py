"""What a process that seems to hang is waiting on: every testbed process (the orchestrator, the router, the
agents, the network node, the plant, the autopilot wrapper) writes the Python stack of each of its threads to its
stderr (for a run's process, its ``logs/<role>-<id>.log``) on SIGUSR1, ``kill -USR1 PID``, and goes on running."""

from __future__ import annotations

import faulthandler
import signal
import sys

DUMP_SIGNAL = getattr(signal, "SIGUSR1", None)  # None where there is none (Windows)


def dump_stacks_on_signal() -> None:
    """Install the handler (faulthandler's: it runs in C, so a thread blocked in a native call, Zenoh's or
    CasADi's, is shown where it waits)."""
    if DUMP_SIGNAL is not None:
        faulthandler.register(DUMP_SIGNAL, file=sys.stderr, all_threads=True, chain=False)
