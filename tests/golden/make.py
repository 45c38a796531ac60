"""Write the golden metrics (metrics.json minus ``timing``) of the MPC presets: ``python -m tests.golden.make``.

Made once from the code before the controller interface (``controllers/``: EDMPC moved behind it) and committed;
``tests/test_golden.py`` checks that every later commit reproduces them exactly. Rerun only on purpose (a change of
the algorithm's results). One key was added to the files since, by hand, without a change of any value:
``formation.keeping_from_s`` (20.0, the keeping phase's start that the formation keys are over). Rewritten once
on purpose, when the scenarios' solver became ``sqp-native`` (2026-12-23): no count, trigger or event moved, and
486 figures by at most 6.3e-7 (m), float rounding of the same SQP iterates. They are made on casadi's wheel's hpipm
(``ocp.solver.hpipm = "wheel"``), so that an installed Haswell build (agents/hpipm.py) does not move them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).parent
CONTROLLERS = ("edmpc", "dmpc", "decoupled", "edmpc-measured")
# (name, scenario, delay profile or None for the scenario's own)
CASES = (
    ("paper", "paper", None),
    ("paper-gust", "paper-gust", None),
    ("tau8-loss30", "paper", "uniform:min=1,max=8+loss:p=0.3"),
)


def golden_path(case: str, controller: str) -> Path:
    """Where the golden metrics of a case and controller live."""
    return HERE / f"{case}-{controller}.json"


def golden_metrics(scenario: str, profile: str | None, controller: str) -> dict:
    """The metrics of an in-memory run (the same as through the processes, docs/processes.md), without ``timing``."""
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics
    from orchestrator.scenarios import load_scenario, resolve

    # casadi's wheel's hpipm whatever is installed: the Haswell build's figures differ in float rounding (agents.hpipm)
    sc = load_scenario(scenario, ('ocp.solver.hpipm="wheel"',), profile, controller=controller)
    m = compute_metrics(run_in_memory(resolve(sc)))
    return json.loads(json.dumps({k: v for k, v in m.items() if k != "timing"}))


def main() -> int:
    """Write every golden file."""
    for case, scenario, profile in CASES:
        for controller in CONTROLLERS:
            path = golden_path(case, controller)
            path.write_text(json.dumps(golden_metrics(scenario, profile, controller), indent=1, sort_keys=True) + "\n")
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
