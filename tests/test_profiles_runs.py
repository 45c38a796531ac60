"""Every delay profile in closed loop: the message log of a run (the in-memory harness runs the same network
node as the processes) is audited against the profile's law, and the agents' accounting against the log.

Statistical checks use 99.9 % acceptance regions at fixed seeds; each is paired with the same check against a
slightly wrong law, which must reject, so every test could fail. The FIFO clamp (delivery no earlier than the
previous delivery on the link) changes the delivered delays, so the histogram tests use the messages whose
delay the clamp could not have touched: those whose link's previous delivery came no later than their sent
step + τ_min (that does not depend on the message's own draw, so they are an unbiased sample of the law).
DMPC broadcasts every step, 20 link messages per simulated second (4 links × 5 steps) for the statistics;
EDMPC broadcasts every few steps.
"""

from __future__ import annotations

import functools
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from network.wire import LinkRecordMessage
from orchestrator.processes.harness import run_in_memory
from orchestrator.results.metrics import compute_metrics, formation_errors
from orchestrator.results.record import Recording
from orchestrator.scenarios import load_scenario, resolve
from tests.conftest import pid_alive
from tests.stats import ALPHA, Z, binomial_ok, chi2_sf

pytestmark = pytest.mark.closed_loop

STATS_S = 12.0  # DMPC: 60 steps × 4 links ≈ 240 link messages per run
Link = tuple[int, int]


@functools.cache
def run(profile: str, controller: str = "dmpc", duration_s: float = STATS_S, scenario: str = "paper",
        overrides: tuple[str, ...] = (), **fields: Any) -> tuple[dict[str, Any], Recording]:
    """Metrics and recording of an in-memory run (cached: several tests read one run)."""
    sc = load_scenario(scenario, overrides, profile, controller=controller, duration_s=duration_s, **fields)
    rec = run_in_memory(resolve(sc))
    return compute_metrics(rec), rec


def by_link(rec: Recording) -> dict[Link, list[LinkRecordMessage]]:
    """The message log per directed link, in the sender's seq order."""
    out: dict[Link, list[LinkRecordMessage]] = defaultdict(list)
    for r in sorted(rec.link_records(), key=lambda r: (r.src, r.dst, r.plan_seq)):
        out[(r.src, r.dst)].append(r)
    return dict(out)


def delays(rec: Recording) -> np.ndarray:
    """Delivered delays (steps), FIFO clamp included."""
    return np.array([r.delivered_step - r.sent_step for r in rec.link_records() if r.delivered_step >= 0])


def unclamped_delays(rec: Recording, tau_min: int) -> np.ndarray:
    """Delays of the messages the FIFO clamp could not touch (see the module docstring)."""
    out = []
    for records in by_link(rec).values():
        last = -1  # delivery step of the previous delivered message on the link
        for r in records:
            if r.delivered_step < 0:
                continue
            if last <= r.sent_step + tau_min:
                out.append(r.delivered_step - r.sent_step)
            last = r.delivered_step
    return np.array(out)


def inversions(rec: Recording) -> int:
    """Deliveries that came at an earlier step than a delivery of a lower seq on the same link."""
    count = 0
    for records in by_link(rec).values():
        steps = [r.delivered_step for r in records if r.delivered_step >= 0]
        count += sum(later < earlier for earlier, later in zip(steps, steps[1:], strict=False))
    return count


def discards_from_log(rec: Recording) -> dict[int, int]:
    """Per receiver: deliveries whose seq is not newer than one delivered before (a discard, by the log).

    Within a step the network hands plans over in (dst, src, seq) order, so an older plan delivered in the
    same step as a newer one arrives first and is not discarded.
    """
    out: dict[int, int] = defaultdict(int)
    for (_, dst), records in by_link(rec).items():
        newest = -1
        delivered = [r for r in records if r.delivered_step >= 0]
        for r in sorted(delivered, key=lambda r: (r.delivered_step, r.plan_seq)):
            if r.plan_seq <= newest:
                out[dst] += 1
            newest = max(newest, r.plan_seq)
    return dict(out)


def fits(samples: np.ndarray, support: range, probs: np.ndarray) -> bool:
    """Pearson's goodness of fit of integer samples to a law on ``support`` at level ALPHA.

    A sample outside the support rejects at once.
    """
    if samples.size == 0 or np.any(~np.isin(samples, list(support))):
        return False
    counts = np.array([np.sum(samples == v) for v in support])
    expected = samples.size * np.asarray(probs, dtype=float)
    stat = float(np.sum((counts - expected) ** 2 / expected))
    return chi2_sf(stat, len(support) - 1) > ALPHA


def uniform_probs(lo: int, hi: int) -> tuple[range, np.ndarray]:
    """Support and probabilities of the uniform law on lo … hi."""
    return range(lo, hi + 1), np.full(hi - lo + 1, 1.0 / (hi - lo + 1))


def assert_fifo(rec: Recording) -> None:
    """Delivery steps are non-decreasing in seq on every link (Assumption 4)."""
    for link, records in by_link(rec).items():
        steps = [r.delivered_step for r in records if r.delivered_step >= 0]
        assert steps == sorted(steps), link


def assert_log_complete(m: dict[str, Any], rec: Recording, tau_max: int) -> None:
    """One log row per broadcast per out-neighbour, delivered or dropped; the metrics count the same.

    A plan still in flight when the run ends has no row (its delivery step is past the last step): that is
    at most the broadcasts of the last τ̄ + 1 steps, one per step at most.
    """
    records = rec.link_records()
    settled = rec.steps_recorded - tau_max - 2  # a plan sent by then was delivered or dropped within the run
    for (src, dst), link_records in by_link(rec).items():
        seqs = [r.plan_seq for r in link_records]
        early = [r.plan_seq for r in link_records if r.sent_step <= settled]
        assert len(set(seqs)) == len(seqs), (src, dst)  # a row per message, none twice
        assert early == list(range(early[0], early[0] + len(early))), (src, dst)  # none missing
        broadcasts = m["per_agent"][str(src)]["broadcasts"]
        assert 0 <= broadcasts - len(seqs) <= tau_max + 1, (src, dst, broadcasts, len(seqs))
    assert {link for link in by_link(rec)} == set(rec.info.links)
    n = m["network"]
    # sent counts the messages still in flight at the end too; messages.csv has the delivered and the dropped
    assert n["sent"] == len(records) + n["in_flight"] and n["delivered"] + n["dropped"] == len(records)
    assert n["dropped"] == sum(r.delivered_step < 0 for r in records)
    for r in records:
        assert r.delivered_step < 0 or r.delivered_step > r.sent_step  # usable one step later at the earliest


# --------------------------------------------------------------------------------------------- delay laws
def test_none_delivers_every_message_one_step_later() -> None:
    m, rec = run("none", "edmpc", 20.0)
    assert_log_complete(m, rec, 1)
    assert m["network"]["sent"] > 40 and m["network"]["dropped"] == 0
    assert set(delays(rec)) == {1}
    assert_fifo(rec)
    assert m["network"]["discarded"] == 0 and m["totals"]["stale_solves"] == 0


def test_constant_delays_every_message_by_tau() -> None:
    m, rec = run("constant:tau=3", "edmpc", 20.0)
    assert_log_complete(m, rec, 3)
    assert set(delays(rec)) == {3} and m["network"]["dropped"] == 0
    assert m["network"]["delay_steps"] == {"min": 3, "mean": 3.0, "max": 3}
    for link, aoi in m["network"]["age_of_information_steps"].items():
        assert aoi["max"] >= 3 and aoi["mean"] >= 3, link  # a plan is never fresher than its delay


def test_uniform_delays_follow_the_law_inside_bounds_and_in_order() -> None:
    m, rec = run("uniform:min=1,max=4")
    assert_log_complete(m, rec, 4)
    d = delays(rec)
    assert d.min() >= 1 and d.max() <= 4 and m["network"]["dropped"] == 0
    assert_fifo(rec)
    clean = unclamped_delays(rec, 1)
    assert clean.size >= 80, clean.size
    assert fits(clean, *uniform_probs(1, 4))
    assert not fits(clean, *uniform_probs(1, 5)) and not fits(clean, *uniform_probs(2, 4))
    lo, hi = uniform_probs(1, 4)[0], np.array([0.4, 0.3, 0.2, 0.1])  # a law skewed towards short delays
    assert not fits(clean, lo, hi)
    # the clamp only ever lengthens a delay, and it does bind at DMPC's one broadcast per step
    assert d.mean() > clean.mean()


def test_spikes_are_rare_long_delays_on_a_base_delay() -> None:
    m, rec = run("spikes:base=1,max=8,p=0.2")
    assert_log_complete(m, rec, 8)
    d = delays(rec)
    assert d.min() >= 1 and d.max() <= 8
    assert_fifo(rec)
    clean = unclamped_delays(rec, 1)
    spikes = clean[clean > 1]
    assert clean.size >= 100, clean.size
    assert binomial_ok(spikes.size, clean.size, 0.2)
    assert not binomial_ok(spikes.size, clean.size, 0.1) and not binomial_ok(spikes.size, clean.size, 0.4)
    # spike sizes uniform on base+1 … max: mean 5, variance (7² − 1) / 12 = 4
    z = (spikes.mean() - 5.0) / math.sqrt(4.0 / spikes.size)
    assert abs(z) < Z, z
    assert spikes.max() > 5  # the tail of the spike law is reached


def test_reorder_draws_every_message_independently_and_breaks_fifo() -> None:
    m, rec = run("reorder:min=1,max=4")
    assert_log_complete(m, rec, 4)
    d = delays(rec)
    assert fits(d, *uniform_probs(1, 4))  # no clamp: every delay is a draw of the law
    assert not fits(d, *uniform_probs(1, 5))
    assert inversions(rec) > 10
    # the uniform law with the same draws keeps the order: reordering is the only difference
    assert inversions(run("uniform:min=1,max=4")[1]) == 0


# ---------------------------------------------------------------------------------------------- loss laws
def test_loss_drops_the_given_fraction_and_logs_every_drop() -> None:
    m, rec = run("loss:p=0.3")
    assert_log_complete(m, rec, 1)
    records = rec.link_records()
    dropped = sum(r.delivered_step < 0 for r in records)
    assert len(records) >= 200
    assert binomial_ok(dropped, len(records), 0.3)
    assert not binomial_ok(dropped, len(records), 0.15) and not binomial_ok(dropped, len(records), 0.45)
    assert set(delays(rec)) == {1}  # a loss law alone has the delay law none
    # losses age the information on every link
    for link, aoi in m["network"]["age_of_information_steps"].items():
        assert aoi["max"] >= 2, link


def test_burst_losses_come_in_runs_at_the_stationary_rate() -> None:
    # Gilbert–Elliott with loss_bad = 1, loss_good = 0: a message is lost exactly in the bad state, so
    # P(lost | previous lost) = 1 − p_bg = 0.7 and P(lost | previous delivered) = p_gb = 0.1 (rate 0.25)
    m, rec = run("burst:p_gb=0.1,p_bg=0.3")
    assert_log_complete(m, rec, 1)
    after_lost = after_delivered = lost_after_lost = lost_after_delivered = 0
    for records in by_link(rec).values():
        lost = [r.delivered_step < 0 for r in records]
        for prev, cur in zip(lost, lost[1:], strict=False):
            if prev:
                after_lost += 1
                lost_after_lost += cur
            else:
                after_delivered += 1
                lost_after_delivered += cur
    assert after_lost >= 30 and after_delivered >= 100, (after_lost, after_delivered)
    assert binomial_ok(lost_after_lost, after_lost, 0.7)
    assert binomial_ok(lost_after_delivered, after_delivered, 0.1)
    # independent losses at the same long-run rate do not fit: the losses are bursty
    assert not binomial_ok(lost_after_lost, after_lost, 0.25)
    total = after_lost + after_delivered
    assert abs((lost_after_lost + lost_after_delivered) / total - 0.25) < 0.1
    assert set(delays(rec)) == {1}


# ------------------------------------------------------------------------------------- agents under them
def test_reordered_plans_are_discarded_counted_and_the_formation_holds() -> None:
    m, rec = run("reorder:min=1,max=6", "edmpc", 30.0, scenario="paper-reorder", keeping_from_s=10.0)
    assert inversions(rec) > 0
    expected = discards_from_log(rec)
    assert sum(expected.values()) > 0
    for vid, agent in m["per_agent"].items():
        assert agent["discarded"] == expected.get(int(vid), 0), vid  # newest plan by seq wins
        assert agent["rejected"] == 0
    assert m["network"]["discarded"] == sum(expected.values())
    f = m["formation"]
    assert abs(f["distance_error_min_m"]) <= 0.3 and abs(f["distance_error_max_m"]) <= 0.3, f
    assert m["totals"]["solver_failures"] == 0 and not m["diverged"]


def test_dmpc_discards_every_overtaken_plan() -> None:
    m, rec = run("reorder:min=1,max=4")
    expected = discards_from_log(rec)
    assert sum(expected.values()) > 10
    assert {int(v): a["discarded"] for v, a in m["per_agent"].items() if a["discarded"]} == expected
    assert m["network"]["discarded"] == sum(expected.values())


def test_stale_plans_are_still_used_and_a_slow_link_is_reported_silent() -> None:
    # an asymmetric network: only the leader's link to follower 2 is slow (3 s), the others are ideal
    slow = 'network.links=[{src = 1, dst = 2, profile = "constant:tau=15"}]'
    m, rec = run("none", "edmpc", 20.0, overrides=(slow,))
    per_link = defaultdict(set)
    for r in rec.link_records():
        per_link[(r.src, r.dst)].add(r.delivered_step - r.sent_step)
    assert per_link[(1, 2)] == {15} and per_link[(1, 3)] == {1}
    two = m["per_agent"]["2"]
    assert two["reference_padding_fraction"]["max"] > 0.5 and two["stale_solves"] > 0
    assert two["plan_age_steps"]["max"] >= 15  # the stale plans were used, not skipped
    assert m["per_agent"]["3"]["stale_solves"] == 0
    aoi = m["network"]["age_of_information_steps"]
    assert aoi["1->2"]["mean"] >= 15 and aoi["1->2"]["max"] <= 15 + 7
    assert aoi["1->3"]["max"] <= 7
    timeout_s = rec.info.neighbour_timeout_s
    assert set(m["network"]["silent_links"]) == {"1->2"}
    assert m["network"]["silent_links"]["1->2"] > timeout_s


# -------------------------------------------------------------------------------- jitter (wall clock)
@pytest.mark.integration
def test_jitter_adds_wall_clock_delay_in_a_realtime_run(tmp_path: Path) -> None:
    from orchestrator.processes.run import RunRequest, execute

    jitter_ms, tau, dt_ms = 150.0, 2, 200.0  # jitter below one step: the order holds
    sc = load_scenario("paper", (), f"constant:tau={tau}+jitter:ms={jitter_ms:g}", controller="dmpc",
                       duration_s=8.0, clock="realtime")
    outcome = execute(RunRequest(scenario=sc, out=tmp_path / "rt", quiet=True, plots=False))
    assert outcome.status == "completed", outcome.failure
    manifest = json.loads((tmp_path / "rt" / "manifest.json").read_text())
    assert not [p["pid"] for p in manifest["processes"] if p["pid"] and pid_alive(p["pid"])], "left behind"
    records = [r for r in outcome.recording.link_records() if r.delivered_step >= 0]
    assert len(records) >= 30  # DMPC in real time on a busy machine misses deadlines and sends fewer plans
    assert {r.delivered_step - r.sent_step for r in records} == {tau}
    excess = np.array([r.delay_ms - tau * dt_ms for r in records])  # jitter plus release lateness (ms)
    assert excess.min() >= 0.0
    assert np.mean(excess <= jitter_ms + 50.0) >= 0.9  # late releases on a busy machine are rare
    below_half = float(np.mean(excess < jitter_ms / 2))
    assert 0.2 <= below_half <= 0.8, below_half  # spread over [0, ms], not a constant


def test_a_partition_silences_one_link_and_the_follower_holds_then_rejoins() -> None:
    """Link 1→2 down for t ∈ [20, 30) s: every message on it sent then is lost and no other; follower 2 goes
    silent, then holds (hovers where the formation was last predicted), its subtree (4) follows it off the band,
    and both rejoin once the leader is heard again; follower 3, on another link, never notices."""
    metrics, rec = run("uniform:min=1,max=4+partition:from=20,to=30,links=1->2", controller="edmpc", duration_s=60.0)
    dt = rec.info.dt_s
    for m in rec.links.values():
        inside = (m.src, m.dst) == (1, 2) and 20.0 <= m.sent_step * dt < 30.0
        assert (m.delivered_step < 0) == inside, m
    assert any((m.src, m.dst) == (1, 2) and m.delivered_step < 0 for m in rec.links.values())
    modes = rec.modes[:, rec.index(2)]
    t = np.arange(len(modes)) * dt
    assert set(modes[(t >= 5) & (t < 20)]) == {"tracking"}
    assert {"silent", "holding"} <= set(modes[(t >= 20) & (t < 32)])
    assert set(modes[t >= 35]) == {"tracking"}
    assert set(rec.modes[t >= 5, rec.index(3)]) == {"tracking"}
    fe = formation_errors(rec)
    err = {f: np.abs(fe.distance_error_m[:, fe.followers.index(f)]) for f in (2, 3, 4)}
    tt = fe.t_s
    assert err[2][(tt >= 25) & (tt < 35)].max() > 1.0  # it did lose the formation while silent
    assert err[2][tt >= 40].max() < 0.1 and err[4][tt >= 42].max() < 0.15  # and came back
    assert err[3][tt >= 20].max() < 0.1
    m = metrics["per_agent"]["2"]["mode_steps"]
    assert m["silent"] > 0 and m["holding"] > 0 and sum(m.values()) == rec.info.steps
