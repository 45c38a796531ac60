"""EDMPC and its presets reproduce, exactly, the metrics they had before the controller interface (controllers/).

The golden files (metrics.json minus ``timing``) were written by ``python -m tests.golden.make`` from the code
before the refactoring; the in-memory harness gives the same metrics as the processes (docs/processes.md).
"""

from __future__ import annotations

import json

import pytest

from agents import hpipm
from tests.golden.make import CASES, CONTROLLERS, golden_metrics, golden_path

pytestmark = pytest.mark.closed_loop


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize(("case", "scenario", "profile"), CASES)
def test_metrics_identical_to_the_golden_files(case: str, scenario: str, profile: str | None,
                                               controller: str) -> None:
    expected = json.loads(golden_path(case, controller).read_text())
    assert golden_metrics(scenario, profile, controller) == expected


def _figures(tree: object, path: str = "") -> dict[str, object]:
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _figures(sub, f"{path}.{key}").items()}
    if isinstance(tree, list):
        return {k: v for i, sub in enumerate(tree) for k, v in _figures(sub, f"{path}[{i}]").items()}
    return {path: tree}


def test_the_haswell_hpipm_flies_the_golden_dmpc_run_to_float_rounding() -> None:
    # the golden files are made on casadi's wheel's hpipm; the installed Haswell build (the default where it is)
    # must give every count, trigger and event of the run with the most solves, and its figures to 1e-5 m
    build, why = hpipm.select("auto")
    if build.name != "haswell":
        pytest.skip(f"no Haswell hpipm: {why}")
    from orchestrator.processes.harness import run_in_memory
    from orchestrator.results.metrics import compute_metrics
    from orchestrator.scenarios import load_scenario, resolve

    sc = load_scenario("paper", ('ocp.solver.hpipm="auto"',), controller="dmpc")
    assert hpipm.select(sc.ocp.solver.hpipm)[0].name == "haswell"
    got = _figures(json.loads(json.dumps({k: v for k, v in compute_metrics(run_in_memory(resolve(sc))).items()
                                          if k != "timing"})))
    expected = _figures(json.loads(golden_path("paper", "dmpc").read_text()))
    assert got.keys() == expected.keys()
    floats = [k for k, v in expected.items() if isinstance(v, float)]
    assert floats and all(abs(got[k] - expected[k]) <= 1e-5 for k in floats), \
        max((abs(got[k] - expected[k]), k) for k in floats)
    assert {k: got[k] for k in expected if k not in floats} == {k: v for k, v in expected.items() if k not in floats}
