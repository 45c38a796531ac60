"""``python -m network --run RUN_ID --connect ENDPOINT``: the network-emulation process."""

from __future__ import annotations

import sys
from typing import Any

from common.config import build
from network.bus import KeySpace, ZenohBus
from network.emulator import NetworkConfig, NetworkNode
from network.runtime import ProcessOptions, options_from_args, process_parser, run_process


def main(opts: ProcessOptions) -> int:
    """Run the network emulator of run ``opts.run_id`` until stopped."""

    def make(config: dict[str, Any], bus: ZenohBus, keys: KeySpace) -> NetworkNode:
        return NetworkNode(build(NetworkConfig, config["network"], "network"), bus, keys)

    return run_process(opts, make)


if __name__ == "__main__":
    ns = process_parser("network", "The network-emulation process: delays every inter-agent link.", False)
    sys.exit(main(options_from_args("network", ns.parse_args())))
