"""The run's journal: a round trip of recorded messages, a torn last record, the lock, and the replay."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.config import ConfigError
from network import wire
from orchestrator.results.journal import Journal, journal_in_use, read_journal, replay
from orchestrator.results.record import Recording
from orchestrator.scenarios import load_scenario, resolve
from tests.test_wire import _equal

pytestmark = pytest.mark.unit

INFO = resolve(load_scenario("paper", duration_s=0.6)).info  # 3 steps of 5 vehicles


def _messages() -> list[wire.Message]:
    """Every kind the recorder keeps, for 3 steps of 5 vehicles."""
    out: list[wire.Message] = [wire.StatusMessage(id=0, seq=0, k=0, role="plant", state="ready")]
    ids = np.array(INFO.vehicle_ids)
    for k in range(INFO.steps + 1):
        out.append(wire.ClockMessage(id=0, seq=k, k=k, vehicles=ids,
                                     states=np.linspace(-1, 1, 12) * (k + ids[:, None]), t_s=0.2 * k))
        for v in INFO.vehicle_ids:
            if k < INFO.steps:
                out.append(wire.ControlMessage(id=v, seq=k, k=k, triggered=k == 0, reason="initial" if k == 0
                                               else "", reference=np.full(12, 0.1 * v), thrust=np.full(4, 4.9),
                                               solve_ms=3.5, iterations=k, broadcast_bytes=6299 * (k == 0)))
        if k == 0:
            out.append(wire.PlanMessage(id=1, seq=1, k=0, states=np.arange(37 * 12, dtype=float).reshape(37, 12),
                                        frames=np.repeat(np.eye(3)[None], 37, axis=0), genuine=26))
        if k == 2:
            out.append(wire.LinkRecordMessage(id=0, seq=0, k=2, src=1, dst=2, plan_seq=1, sent_step=0,
                                              delivered_step=2))
    return out


def _write(path: Path, messages: list[wire.Message]) -> list[int]:
    """A journal of ``messages``; the file size after each append."""
    journal = Journal(path, INFO, flush_interval_s=3600.0)  # no flush but ours: known record ends
    sizes = []
    for n, msg in enumerate(messages):
        journal.append(wire.encode(msg))
        if n == 0:
            journal.mark("first_step")
        journal.flush()  # so that each record's end is a file size
        sizes.append(path.stat().st_size)
    journal.close()
    return sizes


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "journal.msgpack"
    messages = _messages()
    _write(path, messages)
    content = read_journal(path)
    assert content.info == INFO
    assert len(content.messages) == len(messages)
    assert all(_equal(a, b) for a, b in zip(content.messages, messages, strict=True))
    assert content.whole_bytes == path.stat().st_size and content.torn_bytes == 0 and content.skipped == 0
    assert content.started_at <= content.marks["first_step"] <= content.marks["flush"] == content.ended_at


def test_a_torn_last_record_is_dropped_cleanly(tmp_path: Path) -> None:
    path = tmp_path / "journal.msgpack"
    messages = _messages()
    sizes = _write(path, messages)
    whole = path.read_bytes()
    # cut the plan (the largest record) at its first byte, inside its header, inside its arrays, before its end
    plan = next(n for n, m in enumerate(messages) if isinstance(m, wire.PlanMessage))
    start, length = sizes[plan - 1], len(msgpack.packb(wire.encode(messages[plan]), use_bin_type=True))
    for cut in (start + 1, start + 3, start + 200, start + length - 1):
        path.write_bytes(whole[:cut])
        content = read_journal(path)
        assert len(content.messages) == plan  # every message before the torn one, none after
        assert all(_equal(a, b) for a, b in zip(content.messages, messages, strict=False))
        assert content.torn_bytes == cut - content.whole_bytes > 0


def test_a_garbled_tail_or_record_is_skipped_or_ends_the_journal(tmp_path: Path) -> None:
    path = tmp_path / "journal.msgpack"
    messages = _messages()[:3]
    _write(path, messages)
    with path.open("ab") as fh:
        fh.write(b"\xc4\x03abc")  # a bin that is not a message: skipped
        fh.write(b"\x07")  # an int: skipped
        fh.write(b"\xc1\xc1\xc1")  # never-used bytes: the reader stops there
    content = read_journal(path)
    assert len(content.messages) == 3 and content.skipped >= 2


def test_no_header_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "journal.msgpack"
    _write(path, _messages()[:1])
    path.write_bytes(path.read_bytes()[:10])  # the header torn
    with pytest.raises(ConfigError, match="no header"):
        read_journal(path)


def test_the_writer_holds_the_lock_until_it_closes(tmp_path: Path) -> None:
    path = tmp_path / "journal.msgpack"
    journal = Journal(path, INFO)
    journal.append(wire.encode(_messages()[0]))
    journal.flush()
    size = path.stat().st_size
    assert journal_in_use(path)
    with pytest.raises(ConfigError, match="another run"):
        Journal(path, INFO)
    assert path.stat().st_size == size  # the second writer truncated nothing
    journal.close()
    assert not journal_in_use(path)


def test_replay_makes_the_recording_the_messages_make(tmp_path: Path) -> None:
    path = tmp_path / "journal.msgpack"
    messages = _messages()
    _write(path, messages)
    rebuilt = replay(read_journal(path))
    direct = Recording(INFO)
    for msg in messages:
        direct.add(msg)
    assert rebuilt.steps_recorded == direct.steps_recorded == INFO.steps
    for name in ("states", "thrust", "reference", "triggered", "reasons", "state_seen", "telemetry_seen"):
        assert np.array_equal(getattr(rebuilt, name), getattr(direct, name), equal_nan=name != "reasons"), name
    assert rebuilt.links == direct.links and rebuilt.status == direct.status
    assert rebuilt.plans.keys() == direct.plans.keys()
    assert rebuilt.timing["wall_s"] >= 0 and rebuilt.timing["startup_s"] >= 0


def test_report_refuses_a_live_run_and_marks_a_killed_one_with_no_step(tmp_path: Path) -> None:
    from orchestrator.__main__ import main

    (tmp_path / "manifest.json").write_text(json.dumps({"run_id": "r", "status": "running"}))
    journal = Journal(tmp_path / "journal.msgpack", INFO)
    assert main(["report", str(tmp_path)]) == 2  # its orchestrator holds the journal: the run goes on
    assert json.loads((tmp_path / "manifest.json").read_text())["status"] == "running"
    journal.close()  # as a kill before the first step would
    assert main(["report", str(tmp_path)]) == 2  # nothing to report
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "killed" and manifest["recovered"]["steps_complete"] == 0
    assert not (tmp_path / "metrics.json").exists()
