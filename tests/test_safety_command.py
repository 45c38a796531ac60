"""``python -m orchestrator safety`` from a user's side: its runs in the stress pool, their folders, the tables,
a bad option, an interrupted table."""

from __future__ import annotations

import contextlib
import json
import os
import signal
from collections.abc import Callable
from pathlib import Path

import pytest

from orchestrator.__main__ import main
from orchestrator.experiments.safety import figures
from tests.conftest import Cli, harness_run, wait_for

pytestmark = pytest.mark.stress


def test_the_table_and_stress_grid_are_run_folders_whose_metrics_it_reports(tmp_path: Path) -> None:
    out = tmp_path / "safety"
    code = main(["safety", "--scenarios", "paper", "--controllers", "edmpc,edmpc-safe", "--set", "duration_s=20.0",
                 "--stress", "--stress-controllers", "edmpc-safe", "--max-delay", "4", "--loss", "0,0.3",
                 "--seeds", "1", "--jobs", "2", "--out", str(out)])
    assert code == 0
    result = json.loads((out / "safety.json").read_text())
    table, grid = result["table"], result["stress"]
    assert [(r["scenario"], r["controller"]) for r in table] == [("paper", "edmpc"), ("paper", "edmpc-safe")]
    assert [(r["controller"], r["tau_bar"], r["loss"]) for r in grid] == [("edmpc-safe", 4, 0.0),
                                                                         ("edmpc-safe", 4, 0.3)]
    for row in table + grid:
        run_dir = Path(row["run_dir"])
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert (row["status"], manifest["status"], manifest["transport"]) == ("completed", "completed", "in-memory")
        assert figures(json.loads((run_dir / "metrics.json").read_text())).items() <= row.items()
    # a run of the pool is the harness's run: the same figures as the in-memory run made here, but the wall time
    clean = figures(harness_run("paper", "edmpc", duration_s=20.0)[0])
    assert {k: table[0][k] for k in clean if k != "solve_ms_median"} == \
        {k: v for k, v in clean.items() if k != "solve_ms_median"}
    # what issue 20 asks of edmpc-safe, from t = 0: no near miss, where edmpc comes within centimetres
    assert table[0]["near_misses"] > 0 and table[0]["min_separation_m"] < 0.1
    assert all(r["near_misses"] == 0 and r["min_separation_m"] >= 0.4 for r in [table[1], *grid])
    md = (out / "safety.md").read_text()
    assert "| paper | edmpc-safe |" in md and "Stress, edmpc-safe: 0 of 2 runs with a near miss" in md


def test_a_bad_jobs_value_exits_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["safety", "--jobs", "0", "--out", str(tmp_path / "s")]) == 2
    assert "--jobs" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def _running(out: Path) -> bool:
    for path in out.glob("runs/*/manifest.json"):
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            if json.loads(path.read_text())["status"] == "running":
                return True
    return False


def test_sigterm_stops_the_table_and_writes_what_finished(tmp_path: Path, cli: Callable[..., Cli]) -> None:
    out = tmp_path / "safety"
    # an hour of simulated flight: the run cannot end between the poll and the signal
    c = cli("safety", "--scenarios", "paper", "--controllers", "dmpc,edmpc", "--set", "duration_s=3600.0",
            "--jobs", "1", out=out)
    wait_for(lambda: _running(out), 120, "the first run")
    os.kill(c.proc.pid, signal.SIGTERM)
    assert c.wait(60) == 130
    assert "interrupted: 0 of 2 runs finished" in c.output()
    table = json.loads((out / "safety.json").read_text())["table"]
    assert [(r["controller"], r["status"]) for r in table] == [("dmpc", "interrupted")]
    assert json.loads((Path(table[0]["run_dir"]) / "manifest.json").read_text())["status"] == "interrupted"
