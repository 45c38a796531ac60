"""The soak's summary: memory flat or growing, the largest queue lengths (the long run itself is on demand)."""

from __future__ import annotations

import pytest

from orchestrator.experiments.soak import FLAT_MB, Sample, summarise

pytestmark = pytest.mark.unit


def test_a_process_whose_memory_grows_is_not_flat_and_queues_keep_their_peak() -> None:
    samples = []
    for t in range(0, 600, 10):
        samples.append(Sample(float(t), "agent", 1, 80.0 + (0.5 if t % 20 else 0.0), {"inbox": 1, "states_queued": 0}))
        samples.append(Sample(float(t), "network", 0, 60.0 + t * 0.05, {"in_flight": 3 if t == 300 else 1}))
    agent, network = summarise(samples)
    assert agent["role"] == "agent" and agent["flat"] is True and agent["max_inbox"] == 1
    assert network["flat"] is False  # 30 MB more in its last minute than in its second
    assert network["rss_mb_last_minute"] - network["rss_mb_second_minute"] > FLAT_MB
    assert network["max_in_flight"] == 3 and network["rss_mb_peak"] == pytest.approx(60.0 + 590 * 0.05)


def test_a_process_gone_before_the_end_has_no_last_minute_reading() -> None:
    rows = [Sample(float(t), "plant", 0, 50.0 if t < 100 else None, {}) for t in range(0, 300, 10)]
    (plant,) = summarise(rows)
    assert plant["rss_mb_last_minute"] is None and plant["flat"] is None


@pytest.mark.integration
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "-1"], "--duration: must be > 0 s, got -1"),
        (["--every", "0"], "--every: must be > 0 s, got 0"),
        (["--duration", "5", "--", "--set", "trigger.zeta=2"], "trigger.zeta"),  # up's own rejection
    ],
)
def test_a_rejected_input_exits_2_and_writes_nothing(cli, tmp_path, args: list[str], message: str) -> None:
    out = tmp_path / "soak"
    run = cli("soak", "--out", str(out), *args)
    assert run.wait(60) == 2
    assert message in run.output()
    assert not out.exists()
