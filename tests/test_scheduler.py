"""The network emulator's scheduler: delivery steps, FIFO, order of deliveries, drops, seeding per link."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest

from common.config import ConfigError
from network.profiles import parse_profile
from network.scheduler import DelayScheduler, Delivery, LinkRecord, delay_s

pytestmark = pytest.mark.unit

PAPER = [(1, 2), (1, 3), (2, 4), (3, 5)]


def sends(steps: int, seed: int = 7) -> list[int]:
    """Random broadcast steps (zero, one or two per step), increasing."""
    rng = np.random.default_rng(seed)
    return [step for step in range(steps) for _ in range(int(rng.integers(0, 3)))]


def traffic(scheduler: DelayScheduler, src: int, steps: int, seed: int = 7) -> None:
    """Broadcasts from ``src`` at :func:`sends` steps, seq 0, 1, 2, ..."""
    for seq, step in enumerate(sends(steps, seed)):
        scheduler.submit(src, seq, step)


def deliveries_in_order(scheduler: DelayScheduler, last_step: int) -> list[Delivery]:
    return [d for step in range(last_step + 1) for d in scheduler.due(step)]


def test_none_delivers_one_step_later_once_each() -> None:
    sched = DelayScheduler.from_edges(PAPER, "none", seed=0)
    records = sched.submit(1, seq=0, sent_step=5)
    assert records == [LinkRecord(1, 2, 0, 5, 6, 1, 0.0), LinkRecord(1, 3, 0, 5, 6, 1, 0.0)]
    assert sched.pending() == 2
    assert sched.due(5) == []
    assert sched.due(6) == [Delivery(1, 2, 0, 5, 6), Delivery(1, 3, 0, 5, 6)]
    assert sched.due(6) == [] and sched.pending() == 0
    assert sched.submit(4, seq=0, sent_step=6) == []  # 4 has no out-neighbour
    assert sched.records == records


def test_due_is_sorted_by_receiver_sender_seq() -> None:
    links = [(s, d, "constant:tau=2") for s in (1, 2, 3) for d in (1, 2, 3) if s != d]
    sched = DelayScheduler(links, seed=0)
    for src, seq in [(3, 9), (1, 4), (2, 8), (1, 3)]:
        sched.submit(src, seq, sent_step=0)
    got = [(d.dst, d.src, d.seq) for d in sched.due(2)]
    assert got == [(1, 2, 8), (1, 3, 9), (2, 1, 3), (2, 1, 4), (2, 3, 9), (3, 1, 3), (3, 1, 4), (3, 2, 8)]


def test_uniform_links_stay_fifo_within_bounds() -> None:
    sched = DelayScheduler.from_edges(PAPER, "uniform:min=1,max=4", seed=3)
    traffic(sched, 1, steps=2000)
    records = sched.records
    assert len(records) > 3000
    delivered = deliveries_in_order(sched, 2010)
    for dst in (2, 3):
        link = [r for r in records if r.dst == dst]
        assert all(a.delivered_step <= b.delivered_step for a, b in zip(link, link[1:], strict=False))
        assert {r.delay_steps for r in link} == {1, 2, 3, 4}  # FIFO clamps but never exceeds τ̄
        seqs = [d.seq for d in delivered if d.dst == dst]
        assert seqs == sorted(seqs) == [r.seq for r in link]
    assert sched.pending() == 0


def test_fifo_also_holds_in_wall_time_with_jitter() -> None:
    sched = DelayScheduler.from_edges([(1, 2)], "uniform:min=1,max=4+jitter:ms=50", seed=3)
    traffic(sched, 1, steps=2000)
    arrivals = [r.sent_step * 0.2 + delay_s(r, 0.2) for r in sched.records]  # wall time from step 0 (s)
    assert all(a <= b + 1e-12 for a, b in zip(arrivals, arrivals[1:], strict=False))
    assert 0 < min(r.jitter_ms for r in sched.records) and max(r.jitter_ms for r in sched.records) <= 50


def test_reorder_delivers_out_of_order() -> None:
    sched = DelayScheduler.from_edges([(1, 2)], "reorder:min=1,max=4", seed=3)
    traffic(sched, 1, steps=500)
    records = sched.records
    inversions = sum(a.delivered_step > b.delivered_step for a, b in zip(records, records[1:], strict=False))
    assert inversions > 50
    assert {r.delay_steps for r in records} == {1, 2, 3, 4}
    seqs = [d.seq for d in deliveries_in_order(sched, 510)]
    assert seqs != sorted(seqs) and sorted(seqs) == list(range(len(records)))


def test_same_seed_same_records_other_seed_other_records() -> None:
    def run(seed: int) -> list[LinkRecord]:
        sched = DelayScheduler.from_edges(
            PAPER, "uniform:min=1,max=4+jitter:ms=5+burst:p_gb=0.1,p_bg=0.3", seed
        )
        for src in (1, 2, 3):
            traffic(sched, src, steps=300, seed=src)
        return sched.records

    assert run(11) == run(11)
    assert run(11) != run(12)


def test_a_links_draws_do_not_depend_on_other_traffic() -> None:
    profile = "uniform:min=1,max=4+loss:p=0.2+burst:p_gb=0.1,p_bg=0.3"
    alone = DelayScheduler.from_edges(PAPER, profile, seed=5)
    traffic(alone, 1, steps=400)
    busy = DelayScheduler.from_edges([*PAPER, (2, 1), (3, 1), (1, 4)], profile, seed=5)
    for seq, step in enumerate(sends(400)):  # the same broadcasts from 1, between others from 2 and 3
        busy.submit(2, seq, step)
        busy.submit(1, seq, step)
        busy.submit(3, seq, step)
    for dst in (2, 3):
        assert [r for r in alone.records if r.src == 1 and r.dst == dst] == [
            r for r in busy.records if r.src == 1 and r.dst == dst
        ]
    to_2 = [r.delay_steps for r in alone.records if r.dst == 2]
    to_3 = [r.delay_steps for r in alone.records if r.dst == 3]
    assert to_2 != to_3  # each link has its own stream


def test_drops_are_recorded_and_never_delivered() -> None:
    sched = DelayScheduler.from_edges([(1, 2)], "uniform:min=1,max=4+loss:p=1", seed=0)
    for step in range(20):
        (record,) = sched.submit(1, step, step)
        assert record.dropped and record.delivered_step is None and record.delay_steps is None
        assert record.jitter_ms == 0.0
    assert sched.pending() == 0 and deliveries_in_order(sched, 30) == []
    assert len(sched.records) == 20
    with pytest.raises(ValueError, match="dropped"):
        delay_s(sched.records[0], 0.2)


def test_loss_fraction_over_a_link() -> None:
    sched = DelayScheduler.from_edges([(1, 2)], "constant:tau=2+loss:p=0.3", seed=0)
    n = 20000
    for step in range(n):
        sched.submit(1, step, step)
    dropped = sum(r.dropped for r in sched.records)
    z = NormalDist().inv_cdf(1 - 0.0005)
    assert abs(dropped - 0.3 * n) <= z * math.sqrt(n * 0.3 * 0.7)
    assert sched.pending() == n - dropped


def test_per_link_asymmetric_profiles() -> None:
    sched = DelayScheduler([(1, 2, "constant:tau=2"), (2, 1, parse_profile("constant:tau=3"))], seed=0)
    assert sched.links == {(1, 2): parse_profile("constant:tau=2"), (2, 1): parse_profile("constant:tau=3")}
    assert sched.tau_max == 3
    assert [r.delay_steps for r in sched.submit(1, 0, 0) + sched.submit(2, 0, 0)] == [2, 3]
    assert DelayScheduler([], seed=0).tau_max == 1


def test_delay_s() -> None:
    assert delay_s(LinkRecord(1, 2, 0, 0, 3, 3, 10.0), 0.2) == pytest.approx(0.61)


@pytest.mark.parametrize(
    ("links", "seed", "field"),
    [
        ([(1, 2, "none"), (1, 2, "none")], 0, "network.links.1"),
        ([(1, 1, "none")], 0, "network.links.0"),
        ([(1, 2, "none"), (2, 1, "uniform:min=0,max=2")], 0, "network.links.1.profile"),
        ([(1, 2, "none")], -1, "seed"),
    ],
)
def test_bad_links_raise_config_error(links: list, seed: int, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        DelayScheduler(links, seed)
    assert info.value.field == field


def test_bad_sent_step() -> None:
    with pytest.raises(ValueError, match="sent_step"):
        DelayScheduler.from_edges(PAPER, "none", 0).submit(1, 0, -1)


def test_a_partition_drops_its_links_in_its_window_and_leaves_every_other_draw_alone() -> None:
    profile = "uniform:min=1,max=4+partition:from=2,to=4,links=1->2"
    cut = DelayScheduler.from_edges(PAPER, profile, seed=7, dt_s=0.2)
    whole = DelayScheduler.from_edges(PAPER, "uniform:min=1,max=4", seed=7, dt_s=0.2)
    for k in range(40):
        for src in (1, 2, 3):
            cut.submit(src, k, k)
            whole.submit(src, k, k)
    for a, b in zip(cut.records, whole.records, strict=True):
        inside = (a.src, a.dst) == (1, 2) and 10 <= a.sent_step < 20  # [2, 4) s at 0.2 s a step
        assert a.dropped == inside
        if (a.src, a.dst) != (1, 2):
            assert a == b  # another link's draws do not see the partition


def test_a_partition_needs_the_step_length_and_its_links() -> None:
    with pytest.raises(ConfigError, match="step length"):
        DelayScheduler.from_edges(PAPER, "partition:from=1,to=2", seed=0)
    with pytest.raises(ConfigError, match="no such link"):
        DelayScheduler.from_edges(PAPER, "partition:from=1,to=2,links=4->1", seed=0, dt_s=0.2)
