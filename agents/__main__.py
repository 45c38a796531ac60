"""``python -m agents --id I --run RUN_ID --connect ENDPOINT``: one quadrotor's controller process."""

from __future__ import annotations

import sys
from typing import Any

from agents.agent import Agent
from agents.config import AgentConfig
from agents.node import AgentNode
from common.config import build
from network.bus import KeySpace, ZenohBus
from network.runtime import ProcessOptions, options_from_args, process_parser, run_process


def main(opts: ProcessOptions) -> int:
    """Run agent ``opts.id`` of run ``opts.run_id`` until stopped."""

    def make(config: dict[str, Any], bus: ZenohBus, keys: KeySpace) -> AgentNode:
        cfg = build(AgentConfig, config["agent"], "agent")
        lockstep = config["clock"] == "lockstep"
        rejoin = config.get("rejoin")  # a restart (orchestrator.supervision): where its plans' seq goes on from
        agent = Agent(cfg, first_seq=int(rejoin["first_seq"])) if rejoin else Agent(cfg)
        return AgentNode(agent, bus, keys, lockstep=lockstep, period_s=None if lockstep else config["period_s"],
                         rejoin=bool(rejoin))

    return run_process(opts, make)


if __name__ == "__main__":
    ns = process_parser("agents", "An EDMPC quadrotor controller process.", with_id=True).parse_args()
    sys.exit(main(options_from_args("agent", ns)))
