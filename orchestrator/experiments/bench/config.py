"""What ``bench`` measures: its sections, its configuration and its command-line options."""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError, check
from network.profiles import parse_profile
from orchestrator.scenarios import scenario_help

log = logging.getLogger(__name__)


# the sections, in the order they run
SECTIONS = ("solver", "accuracy", "run", "trace", "controller", "scaling", "secure", "routers", "transport")
CONTROLLER_BENCH = ("edmpc", "consensus")  # the controller section's presets: an MPC and a law with no solve


@dataclass(frozen=True)
class BenchConfig:
    """What to measure.

    Attributes:
        scenario: scenario name or path (``--scenario``); ``overrides``: ``--set`` assignments.
        instance_duration_s: simulated seconds of the DMPC run whose solves are replayed.
        run_duration_s: simulated seconds of each full run (None: the scenario's).
        scaling: formation sizes N of the scaling runs (empty: the section is not run; ``--scaling``).
        scaling_profiles: the delay profiles every size runs with (empty: ``none``, τ = 1, and the scenario's
            own, τ ∈ [1, 4] in ``paper``).
        scaling_shape: ``v`` or ``grid``.
        scaling_duration_s: simulated seconds of each scaling run.
        transport_messages: messages of each transport measurement.
        secure_repeats: plain and secure runs of the secure section (each).
        routers_repeats: one-router and two-router runs of the routers section (each).
        skip: sections left out.
        out: where run folders go (None: a temporary folder, removed at the end).
        quick: the reduced settings (reported in the output).
    """

    scenario: str = "paper"
    overrides: tuple[str, ...] = ()
    instance_duration_s: float = 60.0
    run_duration_s: float | None = None
    scaling: tuple[int, ...] = ()
    scaling_profiles: tuple[str, ...] = ()
    scaling_shape: str = "v"
    scaling_duration_s: float = 60.0
    transport_messages: int = 1000
    secure_repeats: int = 5
    routers_repeats: int = 3
    skip: tuple[str, ...] = ()
    out: Path | None = None
    quick: bool = False

    def __post_init__(self) -> None:
        check(self.instance_duration_s > 0, "--instance-duration", "must be positive")
        check(all(n >= 1 for n in self.scaling), "--scaling", f"sizes must be >= 1, got {self.scaling}")
        check(self.scaling_duration_s > 0, "--scaling-duration", "must be positive")
        for profile in self.scaling_profiles:
            parse_profile(profile, "--scaling-profiles")
        check(self.transport_messages >= 10, "--transport-messages", "must be >= 10")
        check(self.secure_repeats >= 1, "--secure-repeats", "must be >= 1")
        check(self.routers_repeats >= 1, "--routers-repeats", "must be >= 1")
        for s in self.skip:
            check(s in SECTIONS, "--skip", f"{s!r} is not one of {', '.join(SECTIONS)}")


QUICK = {"instance_duration_s": 3.0, "run_duration_s": 10.0, "scaling": (5, 10), "scaling_duration_s": 6.0,
         "scaling_profiles": ("none",), "transport_messages": 200, "routers_repeats": 1,
         "skip_extra": ("accuracy", "secure")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bench`` options."""
    parser.add_argument("--scenario", default="paper", metavar="NAME|gen:SHAPE:N|FILE.toml", help=scenario_help())
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="dotted.key=VALUE",
                        help="override a scenario field, e.g. ocp.solver.name=fatrop (repeatable)")
    parser.add_argument("--quick", action="store_true",
                        help="a reduced bench for CI: 3 s of instances, 10 s runs, N = 5 and 10 for 6 s "
                             "with τ = 1, no accuracy runs")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--instance-duration", type=float, help="simulated s of replayed DMPC solves (60)")
    parser.add_argument("--duration", type=float, help="simulated s of each full run (the scenario's)")
    parser.add_argument("--scaling", metavar="N[,N...]",
                        help="run the scaling section with these formation sizes, e.g. 5,10,20,40,100 (default: "
                             "not run; it is the long one, see the README)")
    parser.add_argument("--scaling-profiles", metavar="LAW[;LAW...]",
                        help="semicolon-separated delay profiles of the scaling runs (none and the scenario's)")
    parser.add_argument("--shape", choices=("v", "grid"), default="v", help="formation of the scaling runs")
    parser.add_argument("--scaling-duration", type=float, help="simulated s of each scaling run (60)")
    parser.add_argument("--transport-messages", type=int, help="messages per transport measurement (1000)")
    parser.add_argument("--secure-repeats", type=int, help="plain and secure runs each of the secure section (5)")
    parser.add_argument("--routers-repeats", type=int,
                        help="one-router and two-router runs each of the routers section (3; 1 with --quick)")
    parser.add_argument("--skip", default="", help=f"sections to leave out: {','.join(SECTIONS)}")
    parser.add_argument("--out", type=Path, help="keep the run folders here (default: a temporary folder)")


def config_from_args(ns: argparse.Namespace) -> BenchConfig:
    """The bench configuration from the command line (``--quick`` first, explicit options over it)."""
    base: dict[str, Any] = {}
    skip = [s.strip() for s in ns.skip.split(",") if s.strip()]
    if ns.quick:
        base = {k: v for k, v in QUICK.items() if k != "skip_extra"}
        skip += [s for s in QUICK["skip_extra"] if s not in skip]
    explicit = {"instance_duration_s": ns.instance_duration, "run_duration_s": ns.duration,
                "scaling_duration_s": ns.scaling_duration, "transport_messages": ns.transport_messages,
                "secure_repeats": ns.secure_repeats, "routers_repeats": ns.routers_repeats}
    base.update({k: v for k, v in explicit.items() if v is not None})
    if ns.scaling_profiles:
        base["scaling_profiles"] = tuple(x.strip() for x in ns.scaling_profiles.split(";") if x.strip())
    if ns.scaling:
        try:
            base["scaling"] = tuple(int(x) for x in ns.scaling.split(",") if x.strip())
        except ValueError:
            raise ConfigError("--scaling", f"{ns.scaling!r} is not a comma-separated list of sizes") from None
    return BenchConfig(scenario=ns.scenario, overrides=tuple(ns.overrides), scaling_shape=ns.shape,
                       skip=tuple(skip), out=ns.out, quick=ns.quick, **base)
