"""Live progress: the status texts, the bar, both output modes (a pipe and a terminal), the ETA of a sweep, and
the status of a run computed from its recording."""

from __future__ import annotations

import io
import math
from collections.abc import Iterator

import numpy as np
import pytest

from agents.config import LeaderPath
from network.wire import LinkRecordMessage
from orchestrator.experiments.stress import Progress
from orchestrator.experiments.stress.pool import RunResult
from orchestrator.processes.launch import run_status
from orchestrator.results.progress import (
    BAR_EVERY_S,
    PLAIN_EVERY_S,
    Display,
    RunStatus,
    SweepStatus,
    eta_s,
    format_run,
    format_run_short,
    format_sweep,
    render_bar,
)
from orchestrator.results.record import Recording, RunInfo

pytestmark = pytest.mark.unit

STATUS = RunStatus(steps=62, total_steps=300, sim_s=12.4, wall_s=3.14, solves=120, broadcasts=80, error_m=0.0342,
                   in_flight=3)


class FakeTerminal(io.StringIO):
    """What the progress writes to an interactive terminal."""

    def isatty(self) -> bool:
        return True


def clock(*times: float) -> Iterator[float]:
    return iter(times)


def display(stream: io.StringIO, *times: float, interactive: bool | None = None) -> Display:
    return Display(stream, interactive, clock=clock(*times).__next__)


@pytest.fixture
def columns(monkeypatch: pytest.MonkeyPatch) -> int:
    """A terminal 60 columns wide (``shutil.get_terminal_size`` reads ``COLUMNS`` first)."""
    monkeypatch.setenv("COLUMNS", "60")
    return 60


# ------------------------------------------------------------------------------------------------- texts
def test_run_status_text() -> None:
    assert format_run(STATUS) == ("t =  12.4 s  step  62/300  formation |error|  0.034 m  solves   120  "
                                  "broadcasts   80  wall   3.1 s  in flight   3")
    assert STATUS.fraction == pytest.approx(62 / 300)
    assert "formation |error|    n/a m" in format_run(RunStatus(0, 300, 0.0, 0.0, 0, 0, math.nan, 0))  # not nan
    assert format_run_short(STATUS) == (" 62/300   12.4 s  err 0.034 m  solves  120  bcast   80  wall   3 s  "
                                        "in flight  3")
    assert "err   n/a m" in format_run_short(RunStatus(0, 300, 0.0, 0.0, 0, 0, math.nan, 0))


def test_sweep_status_text() -> None:
    s = SweepStatus(done=3, running=2, total=8, elapsed_s=72.0, eta_s=45.0)
    assert s.waiting == 3 and s.fraction == 3 / 8
    assert format_sweep(s) == "2 running, 3 left; 1.2 min elapsed, ~45 s to go"
    assert format_sweep(SweepStatus(0, 2, 8, 5.0, None)) == "2 running, 6 left; 5 s elapsed"
    assert format_sweep(SweepStatus(8, 0, 8, 600.0, 0.0)) == "0 running, 0 left; 10.0 min elapsed"


def test_eta_is_the_work_left_over_the_busy_workers() -> None:
    assert eta_s([], running=2, waiting=6, jobs=2) is None  # nothing finished: no estimate
    assert eta_s([10.0, 20.0], running=0, waiting=0, jobs=2) == 0.0
    # mean 15 s: four waiting runs and two half-done ones on two workers
    assert eta_s([10.0, 20.0], running=2, waiting=4, jobs=2) == pytest.approx(15 * (4 + 1) / 2)
    # the last run alone is not shared with the idle worker
    assert eta_s([10.0, 20.0], running=1, waiting=0, jobs=2) == pytest.approx(7.5)
    assert eta_s([30.0], running=1, waiting=5, jobs=1) == pytest.approx(165.0)


def test_the_bar_fills_the_line_but_its_last_column() -> None:
    line = render_bar("abc", 0.5, 40)
    assert len(line) == 39 and line.endswith("] abc")
    assert line.startswith("[" + "#" * 16 + "-" * 17 + "]")  # 33 cells, half of them full
    assert render_bar("abc", 1.0, 40).startswith("[" + "#" * 33 + "]")
    assert render_bar("abc", 0.999, 40).count("-") == 1  # full only when done
    assert render_bar("abc", 0.5, 200).startswith("[" + "#" * 20 + "-" * 20 + "] abc")  # at most 40 cells
    narrow = render_bar("x" * 50, 0.0, 30)
    assert narrow == "[" + "-" * 10 + "] " + "x" * 16  # 10 cells at least; the text is cut
    assert render_bar("aaa  bbb  ccc", 0.0, 24) == "[" + "-" * 10 + "] aaa  bbb  "  # whole fields dropped
    assert render_bar(format_run(STATUS), 0.0, 80).rstrip().endswith("formation |error|  0.034 m")
    # with its short text, an 80-column bar keeps the solves, broadcasts and wall time
    at_80 = render_bar(format_run(STATUS), 0.0, 80, short=format_run_short(STATUS))
    assert len(at_80) == 79 and at_80.rstrip().endswith("solves  120  bcast   80  wall   3 s")
    assert render_bar(format_run(STATUS), 0.0, 200, short="short").rstrip().endswith("in flight   3")  # room: all


# ----------------------------------------------------------------------------------------------- the modes
def test_plain_lines_where_the_output_is_not_a_terminal() -> None:
    out = io.StringIO()
    d = display(out, 0.0, 1.0, PLAIN_EVERY_S - 0.1, PLAIN_EVERY_S, PLAIN_EVERY_S + 1, PLAIN_EVERY_S + 1.5)
    assert not d.interactive
    for i in range(5):
        d.status(f"status {i}", i / 5)
    d.status("last", 1.0, final=True)
    d.close()
    assert out.getvalue() == "status 0\nstatus 3\nlast\n"  # the first, one every PLAIN_EVERY_S, the final


def test_a_bar_redrawn_in_place_on_a_terminal(columns: int) -> None:
    out = FakeTerminal()
    d = display(out, 0.0, BAR_EVERY_S / 2, BAR_EVERY_S, BAR_EVERY_S * 1.5)
    assert d.interactive
    for i in range(3):
        d.status(f"step {i}", i / 4)
    d.status("step 3", 1.0, final=True)
    text = out.getvalue()
    assert "\n" not in text  # one line, until closed
    draws = text.split("\r")[1:]
    assert text.startswith("\r") and len(draws) == 3  # step 1 came too soon after step 0
    assert all(len(draw) == columns - 1 for draw in draws)
    assert [draw.rstrip().split("] ")[1] for draw in draws] == ["step 0", "step 2", "step 3"]
    assert draws[-1].startswith("[" + "#" * 40 + "]")
    d.close()
    d.close()  # once only
    assert out.getvalue() == text + "\n"


def test_lines_that_stay_go_above_the_bar(columns: int) -> None:
    out = FakeTerminal()
    d = display(out, 0.0, 0.0)
    d.line("before the bar")
    d.status("2/8 runs done", 0.25)
    d.line("[3/8] a run: completed")
    d.close()
    lines = out.getvalue().split("\n")
    assert lines[0] == "before the bar"
    assert lines[1].startswith("\r[") and lines[1].split("\r")[2].rstrip() == "[3/8] a run: completed"
    assert lines[2].startswith("[" + "#" * 10) and lines[2].rstrip().endswith("2/8 runs done")  # redrawn
    assert lines[3] == ""


def test_the_mode_can_be_forced(columns: int) -> None:
    pipe, terminal = io.StringIO(), FakeTerminal()
    display(pipe, 0.0, interactive=True).status("s", 0.5)
    display(terminal, 0.0, interactive=False).status("s", 0.5)
    assert pipe.getvalue().startswith("\r[#") and terminal.getvalue() == "s\n"


# ----------------------------------------------------------------------------------------------- the sweep
def test_sweep_lines_carry_the_counts_and_the_time_left_in_plain_mode() -> None:
    out = io.StringIO()
    progress = Progress(3, 2, quiet=False, display=Display(out))
    progress.start(4)
    progress.update("edmpc uniform tau=4", RunResult(0, "completed", "", {"distance_error_abs_max_m": 0.05}, 10.0))
    progress.update("dmpc none", RunResult(1, "failed", "agent 3 died", {}, 30.0))
    progress.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "stress: 3 runs (4 grid points), 2 at a time"
    assert lines[1].startswith("[1/3] edmpc uniform tau=4: completed, max |e| 0.050 m, 10 s; 2 running, 0 left; ")
    assert lines[1].endswith(", ~5 s to go")  # two runs half done on two workers: 10 s × 1 / 2
    assert lines[2].startswith("[2/3] dmpc none: failed (agent 3 died), no metrics, 30 s; 1 running, 0 left; ")
    assert lines[2].endswith(", ~10 s to go")  # the last run, half done: mean 20 s / 2
    assert len(lines) == 3 and "\r" not in out.getvalue()


def test_sweep_bar_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    out = FakeTerminal()
    progress = Progress(3, 2, quiet=False, display=Display(out))
    progress.start(3)
    progress.update("edmpc none", RunResult(0, "completed", "", {"distance_error_abs_max_m": 0.05}, 10.0))
    progress.close()
    text = out.getvalue()
    assert text.endswith("\n") and text.count("\n") == 3  # the announcement, the run's line, the closed bar
    bars = [draw.rstrip() for draw in text.replace("\n", "\r").split("\r") if draw.startswith("[")]
    assert bars[0].endswith("] 0/3 runs done, 2 running, 1 left; 0 s elapsed")
    assert "[1/3] edmpc none: completed, max |e| 0.050 m, 10 s" in bars
    assert bars[-1].endswith("1/3 runs done, 2 running, 0 left; 0 s elapsed, ~5 s to go")


def test_quiet_sweep_prints_nothing() -> None:
    out = FakeTerminal()
    progress = Progress(2, 1, quiet=True, display=Display(out))
    progress.start(2)
    progress.update("a", RunResult(0, "completed", "", {}, 1.0))
    progress.close()
    assert out.getvalue() == "" and progress.status().done == 1


# ------------------------------------------------------------------------------------ a run's status
def test_run_status_from_a_recording() -> None:
    offsets = {1: (0.0, 0.0, 0.0), 2: (0.5, 0.0, 0.0), 3: (-0.5, 0.0, 0.0)}
    info = RunInfo(controller="edmpc", dt_s=0.2, steps=4, vehicle_ids=(1, 2, 3), leader_id=1, offsets_m=offsets,
                   leader_path=LeaderPath(), frame_min_speed_mps=0.1, links=((1, 2), (1, 3), (2, 3)))
    rec = Recording(info)
    empty = run_status(rec, 0.5)
    assert (empty.steps, empty.solves, empty.broadcasts, empty.in_flight) == (0, 0, 0, 0)
    assert math.isnan(empty.error_m)  # no step recorded: no error to show yet
    for k in range(3):  # steps 0..2 complete, step 3 only in part
        rec.states[k, :, [0, 2, 4]] = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [-0.5, 0.0, 1.0]]).T
        rec.state_seen[k] = True
    rec.states[2, 1, [0, 2, 4]] = (0.7, 0.0, 1.0)  # follower 2 is 0.2 m too far at step 2
    rec.states[3, 1, [0, 2, 4]] = (3.0, 0.0, 1.0)  # step 3 is not complete: not the status yet
    rec.state_seen[3, 1] = True
    rec.telemetry_seen[:2] = True
    rec.triggered[:2] = [[True, True, False], [True, False, True]]
    rec.triggered[2] = True  # telemetry of step 2 is past what is recorded
    rec.telemetry["broadcast_bytes"][:3] = [[100, 100, 0], [100, 0, 0], [100, 100, 100]]
    rec.add(LinkRecordMessage(id=0, seq=0, k=1, src=1, dst=2, plan_seq=0, sent_step=0, delivered_step=1))
    s = run_status(rec, 1.5)
    assert (s.steps, s.total_steps, s.sim_s, s.wall_s) == (2, 4, pytest.approx(0.4), 1.5)
    assert (s.solves, s.broadcasts) == (4, 3)
    assert s.error_m == pytest.approx(0.2)
    # leader's two plans to two followers each, follower 2's one to follower 3, one link recorded
    assert s.in_flight == 2 * 2 + 1 - 1
