"""EDMPC and its presets reproduce, exactly, the metrics they had before the controller interface (controllers/).

The golden files (metrics.json minus ``timing``) were written by ``python -m tests.golden.make`` from the code
before the refactoring; the in-memory harness gives the same metrics as the processes (docs/processes.md).
"""

from __future__ import annotations

import json

import pytest

from tests.golden.make import CASES, CONTROLLERS, golden_metrics, golden_path

pytestmark = pytest.mark.closed_loop


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize(("case", "scenario", "profile"), CASES)
def test_metrics_identical_to_the_golden_files(case: str, scenario: str, profile: str | None,
                                               controller: str) -> None:
    expected = json.loads(golden_path(case, controller).read_text())
    assert golden_metrics(scenario, profile, controller) == expected
