"""``python -m plant --run RUN_ID --connect ENDPOINT``: the plant process (sim or PX4 SITL backend)."""

from __future__ import annotations

import sys
from typing import Any

from common.config import build
from network.bus import KeySpace, ZenohBus
from network.runtime import ProcessOptions, options_from_args, process_parser, run_process
from plant.config import PlantConfig
from plant.node import PlantNode
from plant.sim import PlantBackend, SimPlant


def make_backend(cfg: PlantConfig) -> PlantBackend:
    """The backend named by the config."""
    if cfg.backend == "px4":  # MAVSDK and pymavlink are imported only when PX4 is used
        if cfg.px4.simulator == "hil":
            from plant.px4.hil import HilPlant

            return HilPlant(cfg)
        from plant.px4.sih import SihPlant

        return SihPlant(cfg)
    return SimPlant(cfg)


def main(opts: ProcessOptions) -> int:
    """Run the plant of run ``opts.run_id`` until stopped."""

    def make(config: dict[str, Any], bus: ZenohBus, keys: KeySpace) -> PlantNode:
        cfg = build(PlantConfig, config["plant"], "plant")
        return PlantNode(cfg, bus, keys, make_backend(cfg), wait_for_start=True)

    return run_process(opts, make)


if __name__ == "__main__":
    ns = process_parser("plant", "The plant process: owns the vehicles and, in lockstep, the time.", False)
    sys.exit(main(options_from_args("plant", ns.parse_args())))
