"""``python -m agents --id I --run RUN_ID --connect ENDPOINT``: one quadrotor's controller process.

The controller is the one its preset's ``kind`` names (:mod:`controllers.loader`), imported here as in the
orchestrator: a controller of one's own must be importable on the host that runs this process.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from typing import Any

from agents.config import AgentConfig
from agents.node import AgentNode, StepWatchdog
from common.config import build
from controllers.loader import make_controller
from network import wire
from network.bus import KeySpace, ZenohBus
from network.runtime import EXIT_FAILED, ProcessOptions, options_from_args, process_parser, run_process

log = logging.getLogger(__name__)


def main(opts: ProcessOptions) -> int:
    """Run agent ``opts.id`` of run ``opts.run_id`` until stopped."""

    def make(config: dict[str, Any], bus: ZenohBus, keys: KeySpace) -> AgentNode:
        cfg = build(AgentConfig, config["agent"], "agent")
        lockstep = config["clock"] == "lockstep"
        # a restart (orchestrator.processes.supervision): where its plans' seq goes on from
        rejoin = config.get("rejoin")
        node = AgentNode(make_controller(cfg), bus, keys, lockstep=lockstep,
                         period_s=None if lockstep else config["period_s"], rejoin=bool(rejoin),
                         first_seq=int(rejoin["first_seq"]) if rejoin else 1)

        def blocked(why: str) -> None:  # from the watchdog's thread: the loop is stuck in the controller
            log.error("%s", why)
            failed = wire.StatusMessage(id=cfg.id, seq=1, k=node.stepping[0] if node.stepping else 0, role="agent",
                                        state="error", counters={}, detail=why[:wire.MAX_STRING])
            bus.publish(keys.status("agent", cfg.id), wire.encode(failed))
            threading.Event().wait(0.5)  # bounded: let the status leave before the process ends
            os._exit(EXIT_FAILED)  # the blocked step cannot be interrupted; the orchestrator sees exit 3

        StepWatchdog(node, cfg.step_timeout_s, blocked)
        return node

    return run_process(opts, make)


if __name__ == "__main__":
    ns = process_parser("agents", "A quadrotor controller process.", with_id=True).parse_args()
    sys.exit(main(options_from_args("agent", ns)))
