"""docs/controllers.md's tutorial, exactly as written, from a package in a temporary folder, through the processes;
and what a run does with a controller of one's own that raises, blocks or cannot be imported."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

DOC = Path(__file__).resolve().parents[1] / "docs" / "controllers.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", DOC.read_text(), re.S | re.M)


def _package(root: Path, code: str) -> None:
    (root / "mypkg").mkdir()
    (root / "mypkg" / "__init__.py").write_text("")
    (root / "mypkg" / "ctrl.py").write_text(code)


def test_the_tutorial_is_short_and_names_its_files() -> None:
    code, scenario = _blocks("python")[0], _blocks("toml")[0]
    assert len(code.splitlines()) < 40
    assert 'kind = "mypkg.ctrl:MyController"' in scenario and "class MyController(Controller)" in code


def test_the_tutorials_controller_runs_through_up(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    work = tmp_path / "elsewhere"  # not the repository: the package is found through PYTHONPATH only
    work.mkdir()
    _package(work, _blocks("python")[0])
    (work / "mine.toml").write_text(_blocks("toml")[0])
    monkeypatch.setenv("PYTHONPATH", str(work))
    run_dir = tmp_path / "run"
    run = cli("up", "--scenario", str(work / "mine.toml"), "--duration", "30", "--quiet", out=run_dir)
    assert run.wait(300) == 0, run.output()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "completed" and manifest["controller"] == "mine"
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["controller"] == "mine" and m["nan_count"] == 0 and not m["diverged"]
    # a plan every step from the leader; 2 and 3 send theirs once they have heard from it (4, 5 send none)
    assert m["per_agent"]["1"]["broadcasts"] == 150 and 140 < m["per_agent"]["2"]["broadcasts"] < 150
    assert m["per_agent"]["4"]["broadcasts"] == 0
    assert m["network"]["delivered"] > 0
    f = m["formation"]
    assert abs(f["distance_error_min_m"]) < 2.0 and abs(f["distance_error_max_m"]) < 2.0, f  # a tutorial's law


BROKEN = '''
import time

import numpy as np

from controllers import Controller, Output


class Raises(Controller):
    def step(self, k, state):
        if k == 4 and self.ctx.id == 3:
            raise ValueError("my bug")
        return Output(thrust=np.full(4, self.ctx.airframe.hover_thrust_n))


class Blocks(Raises):
    def step(self, k, state):
        if k == 2 and self.ctx.id == 5:
            time.sleep(3600)  # the block under test
        return Output(thrust=np.full(4, self.ctx.airframe.hover_thrust_n))
'''


@pytest.mark.parametrize(("kind", "said"), [
    ("Raises", "controller 'mine' of agent 3 raised in step at step 4: ValueError: my bug"),
    ("Blocks", "controller 'mine' of agent 5 blocked: its step 2 has run"),
])
def test_a_controller_that_raises_or_blocks_stops_the_run_with_exit_3_and_its_folder(
        cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str, said: str) -> None:
    _package(tmp_path, BROKEN)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    run_dir = tmp_path / "run"
    run = cli("up", "--set", f'controllers.mine.kind="mypkg.ctrl:{kind}"', "--set",
              "controllers.mine.step_timeout_s=2", "--controller", "mine", "--duration", "10", "--quiet",
              out=run_dir)
    assert run.wait(120) == 3
    out = run.output()
    assert said in out, out
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] != "completed"
    assert (run_dir / "metrics.json").exists() and (run_dir / "timeseries.csv").exists()


def test_an_unimportable_kind_exits_2_naming_the_field(cli, tmp_path: Path) -> None:
    run = cli("up", "--set", 'controllers.mine.kind="nosuchpkg.ctrl:Mine"', "--controller", "mine",
              out=tmp_path / "run")
    assert run.wait(60) == 2
    out = run.output()
    assert "controllers.mine.kind" in out and "No module named 'nosuchpkg'" in out, out
