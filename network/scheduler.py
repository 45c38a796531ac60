"""The network emulator's pure logic: per-link loss, delay and FIFO scheduling of broadcast plans, in steps.

No transport: the emulator process hands each broadcast to :meth:`DelayScheduler.submit` and publishes
:meth:`DelayScheduler.due` for each step (lockstep, docs/processes.md: at step k it first submits the plans broadcast at
k − 1, then publishes ``due(k)``; every delay is ≥ 1 step, so nothing is delivered in the step it was sent).
In realtime runs a message is due ``delay_s(record, dt_s)`` seconds of wall time after it was sent.

Every directed link has its own Generator, seeded from ``SeedSequence([seed, src, dst])``, and its own
loss-law state, so the draws on one link never depend on the traffic on another. On a FIFO link (every profile
but ``reorder``) the delivery step is max(sent step + drawn delay, previous delivery step on the link)
(Assumption 4); a message delivered in the same step as its predecessor also gets at least its jitter, so the
wall-clock order holds too (across steps it holds while the jitter stays below one step).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from common.config import check
from network.profiles import LinkSampler, ProfileSpec, parse_profile

FIELD = "network.links"


@dataclass(frozen=True)
class LinkRecord:
    """What happened to one link message (one broadcast towards one out-neighbour).

    Attributes:
        src: sender vehicle id.
        dst: receiver vehicle id.
        seq: the sender's plan sequence number.
        sent_step: step at which the plan was broadcast (steps).
        delivered_step: step from which the receiver holds the plan (steps); None if dropped.
        delay_steps: delivered_step − sent_step, FIFO clamp included (steps); None if dropped.
        jitter_ms: extra wall-clock delay in realtime runs (ms); 0.0 without jitter or if dropped.
    """

    src: int
    dst: int
    seq: int
    sent_step: int
    delivered_step: int | None
    delay_steps: int | None
    jitter_ms: float = 0.0

    @property
    def dropped(self) -> bool:
        """Whether the message was lost."""
        return self.delivered_step is None


@dataclass(frozen=True)
class Delivery:
    """A plan handed to its receiver.

    Attributes:
        src: sender vehicle id.
        dst: receiver vehicle id.
        seq: the sender's plan sequence number.
        sent_step: step at which the plan was broadcast (steps).
        delivered_step: step from which the receiver holds it (steps).
    """

    src: int
    dst: int
    seq: int
    sent_step: int
    delivered_step: int


def delay_s(record: LinkRecord, dt_s: float) -> float:
    """Wall-clock delay of a delivered message in realtime runs: delay_steps · dt + jitter (s).

    Raises:
        ValueError: if the record is a drop.
    """
    if record.delay_steps is None:
        raise ValueError(f"message {record.src}->{record.dst} seq {record.seq} was dropped: it has no delay")
    return record.delay_steps * dt_s + record.jitter_ms / 1000.0


class DelayScheduler:
    """Delays, drops and orders the link messages of every broadcast, one step at a time."""

    def __init__(self, links: Iterable[tuple[int, int, ProfileSpec | str]], seed: int,
                 dt_s: float | None = None) -> None:
        """Build one sampler per directed link.

        Args:
            links: ``(src, dst, profile)`` per directed edge; profiles may differ per link and per direction
                (text is parsed with :func:`~network.profiles.parse_profile`).
            seed: the run's seed (≥ 0).
            dt_s: the sampling period (s): a partition's window is in seconds of the send step k Δt.

        Raises:
            ConfigError: on a duplicate link, a self-loop, a negative id or seed, a bad profile, a partition
                without ``dt_s`` or naming a link that is not in ``links``.
        """
        check(isinstance(seed, int) and seed >= 0, "seed", f"expected an integer ≥ 0, got {seed!r}")
        self._dt_s = dt_s
        self._samplers: dict[tuple[int, int], LinkSampler] = {}
        self._out: dict[int, list[int]] = {}
        for i, (src, dst, profile) in enumerate(links):
            check(min(src, dst) >= 0 and src != dst, f"{FIELD}.{i}", f"bad link {src}->{dst}")
            check((src, dst) not in self._samplers, f"{FIELD}.{i}", f"link {src}->{dst} given twice")
            if not isinstance(profile, ProfileSpec):
                profile = parse_profile(profile, f"{FIELD}.{i}.profile")
            rng = np.random.default_rng(np.random.SeedSequence([seed, src, dst]))
            self._samplers[(src, dst)] = LinkSampler(profile, rng)
            self._out.setdefault(src, []).append(dst)
        for dsts in self._out.values():
            dsts.sort()
        for sampler in self._samplers.values():
            for law in sampler.spec.outages:
                check(dt_s is not None and dt_s > 0, "network.profile", f"{law}: a partition needs the step length")
                unknown = sorted(law.named_links() - set(self._samplers))
                check(not unknown, "network.profile", f"{law}: no such link {unknown} ({sorted(self._samplers)})")
        self._last: dict[tuple[int, int], tuple[int, float]] = {}  # last (delivered step, jitter ms) per link
        self._due: dict[int, list[Delivery]] = {}
        self._pending = 0
        self._records: list[LinkRecord] = []

    @classmethod
    def from_edges(
        cls, edges: Sequence[tuple[int, int]], profile: ProfileSpec | str, seed: int, dt_s: float | None = None
    ) -> DelayScheduler:
        """A scheduler with the same profile on every edge."""
        return cls([(src, dst, profile) for src, dst in edges], seed, dt_s)

    @property
    def links(self) -> dict[tuple[int, int], ProfileSpec]:
        """The profile of every directed link."""
        return {link: sampler.spec for link, sampler in self._samplers.items()}

    @property
    def tau_max(self) -> int:
        """The largest delay any link can draw (steps; 1 without links): what broadcast padding must cover."""
        return max((s.spec.bounds()[1] for s in self._samplers.values()), default=1)

    @property
    def records(self) -> list[LinkRecord]:
        """Every link message so far, delivered or dropped, in submission order (a copy)."""
        return list(self._records)

    def pending(self) -> int:
        """Number of messages in flight (scheduled, not yet returned by :meth:`due`)."""
        return self._pending

    def submit(self, src: int, seq: int, sent_step: int, skip: Collection[int] = ()) -> list[LinkRecord]:
        """Schedule a plan broadcast by ``src`` at ``sent_step`` on each of its out-links (loss, then delay).

        Args:
            skip: receivers whose link does not carry this plan (out of range): nothing is drawn for them.

        Returns:
            One record per out-neighbour of ``src`` but ``skip``, in increasing receiver id (empty for a node
            without any).

        Raises:
            ValueError: if ``sent_step`` is not an integer ≥ 0.
        """
        if not (isinstance(sent_step, int) and sent_step >= 0):
            raise ValueError(f"sent_step: expected a step ≥ 0, got {sent_step!r}")
        out = []
        for dst in self._out.get(src, ()):
            if dst in skip:
                continue
            sampler = self._samplers[(src, dst)]
            lost = sampler.draw_lost()
            # a partitioned message draws its delay all the same: the link's later draws do not see the outage
            step, jitter = (0, 0.0) if lost else (sent_step + sampler.draw_delay(), sampler.draw_jitter_ms())
            if lost or (sampler.spec.outages and sampler.down(src, dst, sent_step * self._dt_s)):
                out.append(LinkRecord(src, dst, seq, sent_step, None, None))
                continue
            if sampler.spec.fifo and (src, dst) in self._last:
                last_step, last_jitter = self._last[(src, dst)]
                jitter = max(jitter, last_jitter) if step <= last_step else jitter
                step = max(step, last_step)
            self._last[(src, dst)] = (step, jitter)
            out.append(LinkRecord(src, dst, seq, sent_step, step, step - sent_step, jitter))
            self._due.setdefault(step, []).append(Delivery(src, dst, seq, sent_step, step))
            self._pending += 1
        self._records.extend(out)
        return out

    def due(self, step: int) -> list[Delivery]:
        """The deliveries at exactly ``step``, sorted by (dst, src, seq); each is returned once."""
        deliveries = sorted(self._due.pop(step, ()), key=lambda d: (d.dst, d.src, d.seq))
        self._pending -= len(deliveries)
        return deliveries
