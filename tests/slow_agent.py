"""``python -m tests.slow_agent --id I ...``: an agent process whose every step takes ``SLOW_AGENT_S`` seconds more
(a deliberately slow controller for the realtime tests); otherwise ``python -m agents`` itself."""

from __future__ import annotations

import os
import sys
import time

from agents.__main__ import main
from agents.agent import Agent
from network.runtime import options_from_args, process_parser

_step = Agent.step


def _slow_step(self: Agent, k: int, state):  # type: ignore[no-untyped-def]
    time.sleep(float(os.environ.get("SLOW_AGENT_S", "0.5")))  # the slowness under test, not a synchronisation
    return _step(self, k, state)


if __name__ == "__main__":
    Agent.step = _slow_step  # type: ignore[method-assign]
    ns = process_parser("agents", "A deliberately slow agent.", with_id=True).parse_args()
    sys.exit(main(options_from_args("agent", ns)))
