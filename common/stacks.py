"""What a process that seems to hang is waiting on: every testbed process (the orchestrator, the router, the
agents, the network node, the plant, the autopilot wrapper) writes the Python stack of each of its threads to its
stderr (for a run's process, its ``logs/<role>-<id>.log``) on SIGUSR1, ``kill -USR1 PID``, and goes on running."""

from __future__ import annotations

import faulthandler
import io
import signal
import sys
from typing import TextIO

DUMP_SIGNAL = getattr(signal, "SIGUSR1", None)  # None where there is none (Windows)


def dump_stacks_on_signal() -> None:
    """Install the handler (faulthandler's: it runs in C, so a thread blocked in a native call, Zenoh's or
    CasADi's, is shown where it waits). It writes to a file descriptor: a stderr without one (a command called
    in-process under a capture, as the tests do) gives the process's own stderr, and none at all no handler."""
    if DUMP_SIGNAL is None:
        return
    stream = next((s for s in (sys.stderr, sys.__stderr__) if _has_descriptor(s)), None)
    if stream is not None:
        faulthandler.register(DUMP_SIGNAL, file=stream, all_threads=True, chain=False)


def _has_descriptor(stream: TextIO | None) -> bool:
    try:
        return stream is not None and stream.fileno() >= 0
    except (AttributeError, ValueError, io.UnsupportedOperation):
        return False
