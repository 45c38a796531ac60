"""EDMPC and its presets reproduce the metrics they had before the controller interface (controllers/): every
count, trigger and event exactly, every figure to float rounding (the last bits follow the CPU's kernels,
tests/conftest.py FLOAT_ROUNDING).

The golden files (metrics.json minus ``timing``) were written by ``python -m tests.golden.make`` from the code
before the refactoring; the in-memory harness gives the same metrics as the processes (docs/processes.md).
"""

from __future__ import annotations

import json

import pytest

from agents import hpipm
from tests.conftest import assert_same_run
from tests.golden.make import CASES, CONTROLLERS, golden_metrics, golden_path

pytestmark = pytest.mark.closed_loop


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize(("case", "scenario", "profile"), CASES)
def test_metrics_equal_the_golden_files(case: str, scenario: str, profile: str | None, controller: str) -> None:
    expected = json.loads(golden_path(case, controller).read_text())
    assert_same_run(golden_metrics(scenario, profile, controller), expected)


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
    got = {k: v for k, v in compute_metrics(run_in_memory(resolve(sc))).items() if k != "timing"}
    assert_same_run(got, json.loads(golden_path("paper", "dmpc").read_text()), float_tol=1e-5)


def test_the_comparison_takes_every_count_exactly_and_every_figure_to_float_rounding() -> None:
    run = {"solves": 215, "min_separation_m": 0.0593539584756667, "diverged": False, "rms": float("nan")}
    assert_same_run({**run, "min_separation_m": 0.059353958475664985}, run)  # an AVX-512 CPU's last bits
    for other in ({"solves": 216}, {"min_separation_m": 0.0594}, {"diverged": True}, {"rms": 0.0}):
        with pytest.raises(AssertionError):
            assert_same_run({**run, **other}, run)
    with pytest.raises(AssertionError):
        assert_same_run({k: v for k, v in run.items() if k != "solves"}, run)
