"""The per-hop trace (network.trace, ``up --trace``, bench's trace section): the analysis on events of known
times, the recorder's file, and a traced run through the real processes."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import pytest

from network.trace import Event, TraceRecorder, hops, load

MS = 1_000_000


def _ev(who: str, event: str, key: str, payload: bytes, t_ms: float, cpu_ms: float = 0.0) -> Event:
    return Event(who, event, f"edmpc/r/{key}", zlib.crc32(payload), int(t_ms * MS), int(cpu_ms * MS))


def _step(k: int, t0: float) -> list[Event]:
    """One lockstep step of a plant and two agents at known times (ms from t0)."""
    states, c1, c2 = f"states {k}".encode(), f"u1 {k}".encode(), f"u2 {k}".encode()
    return [
        _ev("plant-0", "pub", "clock", states, t0, cpu_ms=2 * k),
        _ev("agent-1", "arr", "clock", states, t0 + 1.0, cpu_ms=k), _ev("agent-1", "run", "clock", states, t0 + 1.5),
        _ev("agent-2", "arr", "clock", states, t0 + 1.0, cpu_ms=k), _ev("agent-2", "run", "clock", states, t0 + 1.5),
        _ev("agent-1", "pub", "ctrl/1", c1, t0 + 2.5), _ev("agent-2", "pub", "ctrl/2", c2, t0 + 4.5),
        _ev("plant-0", "arr", "ctrl/1", c1, t0 + 3.5), _ev("plant-0", "run", "ctrl/1", c1, t0 + 3.6),
        _ev("plant-0", "end", "ctrl/1", c1, t0 + 3.7),
        _ev("plant-0", "arr", "ctrl/2", c2, t0 + 5.5), _ev("plant-0", "run", "ctrl/2", c2, t0 + 5.6),
        _ev("plant-0", "end", "ctrl/2", c2, t0 + 5.7),
    ]


@pytest.mark.unit
def test_hops_of_known_times() -> None:
    events = [*_step(0, 0.0), *_step(1, 8.0), *_step(2, 16.0)]
    events.append(_ev("agent-1", "arr", "rx/1/2", b"never published", 3.0))  # no publisher traced: not a hop
    table = {h.name: h for h in hops(sorted(events, key=lambda e: e.t_ns))}
    assert table["plant -> agent: states of step k"].count == 6
    assert table["plant -> agent: states of step k"].median_ms == pytest.approx(1.0)
    assert table["agent -> plant: control"].median_ms == pytest.approx(1.0)
    assert table["agent: wait in its inbox (handed -> handled)"].median_ms == pytest.approx(0.5)
    assert table["plant: wait in its inbox (handed -> handled)"].median_ms == pytest.approx(0.1)
    # agent 1 steps 1 ms (1.5 -> 2.5), agent 2 3 ms (1.5 -> 4.5)
    assert table["agent: step (states handled -> control published)"].median_ms == pytest.approx(2.0)
    # the slowest agent's control reaches the plant 5.5 ms after the states left; the next states 2.5 ms later
    assert table["plant: states out -> last control in (the step's slowest agent)"].median_ms == pytest.approx(5.5)
    assert table["plant: last control in -> next states out"].median_ms == pytest.approx(2.5)
    assert table["step: states k -> states k+1 (wall)"].count == 2
    assert table["step: states k -> states k+1 (wall)"].median_ms == pytest.approx(8.0)
    assert table["plant: CPU per step (per process)"].median_ms == pytest.approx(4.0 / 3)  # 4 ms over 3 steps
    assert not any("rx" in name or "delivered" in name for name in table)


@pytest.mark.unit
def test_the_recorder_writes_what_load_reads(tmp_path: Path) -> None:
    rec = TraceRecorder(tmp_path, "agent-3")
    rec.event("pub", "edmpc/r/ctrl/3", b"\x01\x02")
    rec.event("arr", "edmpc/r/clock", b"")
    rec.write()
    events = load(tmp_path)
    assert [(e.who, e.event, e.key) for e in events] == [("agent-3", "pub", "edmpc/r/ctrl/3"),
                                                          ("agent-3", "arr", "edmpc/r/clock")]
    assert events[0].crc == zlib.crc32(b"\x01\x02") and events[0].t_ns <= events[1].t_ns


def test_up_trace_writes_every_process_trace_and_the_table(cli, tmp_path: Path) -> None:  # noqa: ANN001
    run_dir = tmp_path / "traced"
    up = cli("up", "--trace", "--duration", "4", "--quiet", out=run_dir)
    assert up.wait(300) == 0, up.output()
    logs = run_dir / "logs"
    assert sorted(p.name for p in logs.glob("trace-*.csv")) == [
        *(f"trace-agent-{i}.csv" for i in range(1, 6)), "trace-network-0.csv", "trace-plant-0.csv"]
    table = {h.name: h for h in hops(load(logs))}
    steps = json.loads((run_dir / "metrics.json").read_text())["steps"]
    assert table["agent: step (states handled -> control published)"].count == 5 * steps
    assert table["agent -> plant: control"].count == 5 * steps
    assert table["step: states k -> states k+1 (wall)"].count == steps
    assert table["network -> agent: delivered plan"].count > 0
    text = (run_dir / "trace.md").read_text()
    assert "| plant -> agent: states of step k |" in text and "| step: states k -> states k+1 (wall) |" in text
    untraced = tmp_path / "plain"
    plain = cli("up", "--duration", "4", "--quiet", out=untraced)
    assert plain.wait(300) == 0, plain.output()
    assert not list((untraced / "logs").glob("trace-*")) and not (untraced / "trace.md").exists()
