"""``compare``: run several controllers on the same scenario and seed, and write ``comparison.md``."""

from __future__ import annotations

from pathlib import Path

from orchestrator.processes.run import RunRequest, execute, summary
from orchestrator.results import stamped_folder
from orchestrator.results.report import write_comparison
from orchestrator.scenarios import Scenario, scenario_mapping


def compare(scenarios: dict[str, Scenario], out: Path | None, quiet: bool = False, listen: str | None = None,
            connect: str | None = None, ready_timeout_s: float = 120.0, secure: bool = False) -> int:
    """Run each controller's scenario through the processes, one after the other; 3 if a run failed."""
    first = next(iter(scenarios.values()))
    out = out or stamped_folder(f"compare-{first.name}")  # made by the first run: a rejected one leaves none
    runs = {}
    worst = 0
    for n, (controller, sc) in enumerate(scenarios.items(), 1):
        print(f"compare {n}/{len(scenarios)}: {controller} on {sc.name} (seed {sc.seed}) -> {out / controller}",
              flush=True)
        outcome = execute(RunRequest(scenario=sc, out=out / controller, quiet=quiet, listen=listen, connect=connect,
                                     timeouts={"ready_timeout_s": ready_timeout_s}, secure=secure))
        print(summary(outcome))
        if outcome.recording is not None and outcome.metrics:
            runs[controller] = (outcome.recording, outcome.metrics)
        worst = max(worst, 3 if outcome.exit_code not in (0, 1) else 0)
    if runs:
        print(write_comparison(out, runs, scenario_mapping(first)))
    return worst
