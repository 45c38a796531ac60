"""Delay profiles: parsing, canonical text, bounds, and the laws' statistics at a fixed seed.

The statistical tests use 99.9 % acceptance regions computed here without scipy (a normal quantile from
:class:`statistics.NormalDist`, the chi-square tail from the regularised incomplete gamma series); each has a
companion showing that the same check rejects a slightly biased sampler, so they can fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from common.config import ConfigError
from network import profiles
from network.profiles import LinkSampler, Loss, ProfileSpec, Uniform, parse_profile
from tests.stats import ALPHA, Z, binomial_ok, chi2_sf

pytestmark = pytest.mark.unit

SEED = 20240601


def sampler(text: str, seed: int = SEED) -> LinkSampler:
    return LinkSampler(parse_profile(text), np.random.default_rng(seed))


def chi2_ok(counts: np.ndarray, probs: np.ndarray) -> bool:
    """Pearson's goodness-of-fit test at level ALPHA."""
    expected = probs * counts.sum()
    stat = float(((counts - expected) ** 2 / expected).sum())
    return chi2_sf(stat, len(counts) - 1) > ALPHA


# --- parsing ---------------------------------------------------------------------------------------------

CANONICAL = [
    ("uniform:min=1,max=4", "uniform:min=1,max=4"),
    (" uniform : max = 4 , min = 1 ", "uniform:min=1,max=4"),
    ("constant:tau=3", "constant:tau=3"),
    ("none", "none"),
    ("loss:p=0.3", "none+loss:p=0.3"),
    ("uniform:min=1,max=4+loss:p=0.3", "uniform:min=1,max=4+loss:p=0.3"),
    ("burst:p_gb=0.05,p_bg=0.3,loss_bad=0.8", "none+burst:p_gb=0.05,p_bg=0.3,loss_bad=0.8,loss_good=0.0"),
    ("spikes:base=1,max=8,p=0.05", "spikes:base=1,max=8,p=0.05"),
    ("jitter:ms=20", "none+jitter:ms=20.0"),
    ("reorder:min=1,max=4", "reorder:min=1,max=4"),
    ("uniform:min=1,max=4+jitter:ms=10+loss:p=0.1", "uniform:min=1,max=4+jitter:ms=10.0+loss:p=0.1"),
    ("loss:p=0.1+jitter:ms=1e3+constant:tau=2", "constant:tau=2+jitter:ms=1000.0+loss:p=0.1"),
    (
        "burst:p_gb=0.1,p_bg=0.2+loss:p=1",
        "none+burst:p_gb=0.1,p_bg=0.2,loss_bad=1.0,loss_good=0.0+loss:p=1.0",
    ),
    ("loss:p=1e-7", "none+loss:p=1e-07"),
]


@pytest.mark.parametrize(("text", "canonical"), CANONICAL)
def test_parse_gives_canonical_text_that_round_trips(text: str, canonical: str) -> None:
    spec = parse_profile(text)
    assert str(spec) == canonical
    assert parse_profile(canonical) == spec
    assert str(parse_profile(canonical)) == canonical


def test_parsed_structure() -> None:
    spec = parse_profile("loss:p=0.3")
    assert spec == ProfileSpec(profiles.NoDelay(), (Loss(p=0.3),), None)
    spec = parse_profile("uniform:min=2,max=5+jitter:ms=10+burst:p_gb=0.1,p_bg=0.5")
    assert spec.delay == Uniform(min=2, max=5)
    assert spec.jitter == profiles.Jitter(ms=10.0)
    assert spec.losses == (profiles.Burst(p_gb=0.1, p_bg=0.5, loss_bad=1.0, loss_good=0.0),)


ERRORS = [
    ("", "empty profile"),
    ("   ", "empty profile"),
    ("gauss:sigma=1", "unknown law 'gauss'"),
    ("uniform:min=1,max=4+", "empty part"),
    ("uniform:min=0,max=4", "min: must be ≥ 1 step"),
    ("uniform:min=3,max=2", "max: must be ≥ min = 3"),
    ("uniform:max=4", "missing parameter min"),
    ("constant", "missing parameter tau"),
    ("constant:", "expected KEY=VALUE"),
    ("constant:tau=0", "tau: must be ≥ 1 step"),
    ("constant:tau", "expected KEY=VALUE"),
    ("constant:tau=", "expected KEY=VALUE"),
    ("constant:tau=2,tau=3", "'tau' given twice"),
    ("constant:tau=2.5", "tau: expected int, got '2.5'"),
    ("uniform:min=1,max=4,mean=2", "unknown parameter 'mean'"),
    ("uniform:min=1,,max=4", "expected KEY=VALUE"),
    ("loss:p=1.5", "p: must be a probability in [0, 1], got 1.5"),
    ("loss:p=-0.1", "must be a probability in [0, 1]"),
    ("loss:p=nan", "expected a finite number"),
    ("loss:p=high", "p: expected float, got 'high'"),
    ("burst:p_gb=0.05", "missing parameter p_bg"),
    ("burst:p_gb=0,p_bg=0", "p_gb + p_bg must be > 0"),
    ("burst:p_gb=0.1,p_bg=0.3,loss_bad=2", "loss_bad: must be a probability"),
    ("spikes:base=2,max=2,p=0.1", "max: must be > base = 2"),
    ("spikes:base=0,max=8,p=0.1", "base: must be ≥ 1 step"),
    ("jitter:ms=-1", "ms: must be ≥ 0 ms"),
    ("uniform:min=1,max=4+constant:tau=2", "a second delay law"),
    ("none+none", "a second delay law"),
    ("jitter:ms=1+jitter:ms=2", "a second jitter law"),
    ("loss:p=0.1+loss:p=0.2", "a loss law appears twice"),
    ("reorder:min=1,max=4+loss:p=0.1+reorder:min=1,max=4", "a second delay law"),
]


@pytest.mark.parametrize(("text", "fragment"), ERRORS)
def test_bad_profiles_raise_config_error_naming_the_field(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_profile(text)
    assert info.value.field == "network.profile"
    message = str(info.value)
    assert message.startswith("network.profile: ")
    assert fragment in message


def test_errors_name_the_part_and_what_is_allowed() -> None:
    with pytest.raises(ConfigError) as info:
        parse_profile("uniform:min=1,max=4+gauss:sigma=1")
    message = str(info.value)
    assert "'gauss:sigma=1'" in message
    for usage in ("none", "constant:tau=INT", "uniform:min=INT,max=INT", "loss:p=NUM", "jitter:ms=NUM"):
        assert usage in message
    assert "burst:p_gb=NUM,p_bg=NUM[,loss_bad=1.0][,loss_good=0.0]" in message
    with pytest.raises(ConfigError) as info:
        parse_profile("loss:p=0.1+uniform:min=5,max=4")
    assert "'uniform:min=5,max=4'" in str(info.value) and "usage: uniform:min=INT,max=INT" in str(info.value)


def test_error_field_can_be_a_per_link_key() -> None:
    with pytest.raises(ConfigError) as info:
        parse_profile("uniform:min=0,max=1", field="network.links.2.profile")
    assert info.value.field == "network.links.2.profile"


def test_direct_construction_validates_and_normalises() -> None:
    with pytest.raises(ConfigError) as info:
        Uniform(min=0, max=3)
    assert info.value.field == "min"
    with pytest.raises(ConfigError):
        Uniform(min=1.0, max=3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        Loss(p=True)  # type: ignore[arg-type]
    assert str(Loss(p=1)) == "loss:p=1.0"


@pytest.mark.parametrize(
    ("text", "bounds", "fifo"),
    [
        ("none", (1, 1), True),
        ("loss:p=0.5", (1, 1), True),
        ("constant:tau=3", (3, 3), True),
        ("uniform:min=1,max=4", (1, 4), True),
        ("uniform:min=2,max=2+jitter:ms=5", (2, 2), True),
        ("spikes:base=1,max=8,p=0.05", (1, 8), True),
        ("spikes:base=2,max=8,p=0", (2, 2), True),
        ("spikes:base=2,max=8,p=1", (3, 8), True),
        ("reorder:min=1,max=4+loss:p=0.1", (1, 4), False),
    ],
)
def test_bounds_and_fifo(text: str, bounds: tuple[int, int], fifo: bool) -> None:
    spec = parse_profile(text)
    assert spec.bounds() == bounds
    assert spec.fifo is fifo
    s = sampler(text)
    draws = [s.draw_delay() for _ in range(2000)]
    assert (min(draws), max(draws)) == bounds  # the bounds are attained, not only respected


def test_loss_rate() -> None:
    assert parse_profile("uniform:min=1,max=4").loss_rate() == 0.0
    assert parse_profile("burst:p_gb=0.05,p_bg=0.3,loss_bad=0.8").loss_rate() == pytest.approx(
        0.05 / 0.35 * 0.8
    )
    assert parse_profile("loss:p=0.5+burst:p_gb=1,p_bg=1").loss_rate() == pytest.approx(0.75)


def test_a_new_law_is_one_registered_class(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(profiles, "LAWS", dict(profiles.LAWS))

    @profiles.register
    @dataclass(frozen=True)
    class Geometric(profiles.DelayLaw):
        """``geom:p``: 1 + a geometric number of extra steps, capped at 10."""

        name = "geom"
        p: float

        def bounds(self) -> tuple[int, int]:
            return (1, 10)

        def draw(self, rng: np.random.Generator) -> int:
            return min(10, int(rng.geometric(self.p)))

    spec = parse_profile("geom:p=0.5+loss:p=0.1")
    assert str(spec) == "geom:p=0.5+loss:p=0.1" and spec.bounds() == (1, 10)
    assert "geom:p=NUM" in profiles.allowed()
    assert 1 <= LinkSampler(spec, np.random.default_rng(0)).draw_delay() <= 10


# --- draws -----------------------------------------------------------------------------------------------


def test_fixed_laws_draw_without_randomness() -> None:
    s = sampler("constant:tau=3")
    assert {s.draw_delay() for _ in range(100)} == {3}
    s = sampler("none")
    assert {s.draw_delay() for _ in range(100)} == {1}
    assert not any(s.draw_lost() for _ in range(100))
    assert s.draw_jitter_ms() == 0.0


def test_chi2_helper_matches_tables() -> None:
    assert chi2_sf(13.815510558, 2) == pytest.approx(0.001, rel=1e-6)  # df = 2: sf = exp(−x/2) exactly
    assert chi2_sf(16.266, 3) == pytest.approx(0.001, rel=1e-3)  # standard table, 0.999 quantile
    assert chi2_sf(24.322, 7) == pytest.approx(0.001, rel=1e-3)
    assert chi2_sf(2.366, 3) == pytest.approx(0.5, rel=1e-3)


def test_uniform_delay_histogram_fits_its_law() -> None:
    s, n = sampler("uniform:min=1,max=4"), 8000
    counts = np.bincount([s.draw_delay() for _ in range(n)], minlength=5)[1:]
    assert chi2_ok(counts, np.full(4, 0.25))


def test_chi_square_check_rejects_a_biased_sampler() -> None:
    draws = np.random.default_rng(SEED).choice(4, size=8000, p=[0.28, 0.24, 0.24, 0.24])
    assert not chi2_ok(np.bincount(draws, minlength=4), np.full(4, 0.25))


def test_loss_fraction_inside_binomial_interval() -> None:
    s, n = sampler("uniform:min=1,max=4+loss:p=0.3"), 20000
    assert binomial_ok(sum(s.draw_lost() for _ in range(n)), n, 0.3)
    biased = sampler("loss:p=0.32")
    assert not binomial_ok(sum(biased.draw_lost() for _ in range(n)), n, 0.3)


@pytest.mark.parametrize(
    ("p_gb", "p_bg", "loss_bad", "loss_good"), [(0.05, 0.3, 0.8, 0.0), (0.02, 0.1, 1.0, 0.05)]
)
def test_gilbert_elliott_long_run_rate_and_burstiness(
    p_gb: float, p_bg: float, loss_bad: float, loss_good: float
) -> None:
    text = f"burst:p_gb={p_gb},p_bg={p_bg},loss_bad={loss_bad},loss_good={loss_good}"
    s, n = sampler(text), 200_000
    lost = np.array([s.draw_lost() for _ in range(n)])
    pi_bad = p_gb / (p_gb + p_bg)
    q = pi_bad * loss_bad + (1 - pi_bad) * loss_good
    assert parse_profile(text).loss_rate() == pytest.approx(q)
    # The losses are correlated through the chain (λ = 1 − p_gb − p_bg per message), so the variance of their
    # mean is [q(1 − q) + 2 (loss_bad − loss_good)² π(1 − π) λ / (1 − λ)] / n.
    lam = 1 - p_gb - p_bg
    var = q * (1 - q) + 2 * (loss_bad - loss_good) ** 2 * pi_bad * (1 - pi_bad) * lam / (1 - lam)
    assert abs(lost.mean() - q) <= Z * math.sqrt(var / n)
    # Bursts: after a loss the chain was bad with probability π loss_bad / q; an i.i.d. sampler would give q.
    p_bad_given_lost = pi_bad * loss_bad / q
    next_bad = p_bad_given_lost * (1 - p_bg) + (1 - p_bad_given_lost) * p_gb
    expected = next_bad * loss_bad + (1 - next_bad) * loss_good
    assert abs(lost[1:][lost[:-1]].mean() - expected) < 0.03
    assert expected - q > 0.2


def test_spikes_long_delay_fraction_and_spread() -> None:
    s, n = sampler("spikes:base=1,max=8,p=0.05"), 20000
    draws = np.array([s.draw_delay() for _ in range(n)])
    long = draws[draws > 1]
    assert binomial_ok(len(long), n, 0.05)
    assert long.min() >= 2 and long.max() <= 8
    assert chi2_ok(np.bincount(long, minlength=9)[2:], np.full(7, 1 / 7))


def test_jitter_uniform_on_zero_to_ms() -> None:
    s, n = sampler("uniform:min=1,max=4+jitter:ms=20"), 10000
    jitter = np.array([s.draw_jitter_ms() for _ in range(n)])
    assert jitter.min() >= 0.0 and jitter.max() <= 20.0
    assert abs(jitter.mean() - 10.0) <= Z * (20 / math.sqrt(12)) / math.sqrt(n)
    assert chi2_ok(np.histogram(jitter, bins=10, range=(0, 20))[0], np.full(10, 0.1))


def test_no_jitter_law_draws_nothing() -> None:
    a, b = sampler("uniform:min=1,max=4"), sampler("uniform:min=1,max=4")
    assert a.draw_jitter_ms() == 0.0
    assert [a.draw_delay() for _ in range(50)] == [b.draw_delay() for _ in range(50)]


def test_partition_parses_composes_and_round_trips() -> None:
    spec = parse_profile("partition:from=20,to=30,links=1->2;1->3+uniform:min=1,max=4+partition:from=40,to=41")
    assert str(spec) == "uniform:min=1,max=4+partition:from=20.0,to=30.0,links=1->2;1->3+partition:from=40.0,to=41.0"
    assert parse_profile(str(spec)) == spec
    first, second = spec.outages
    assert first.down(1, 3, 20.0) and first.down(1, 2, 29.9) and not first.down(1, 2, 30.0)
    assert not first.down(2, 4, 25.0) and second.down(2, 4, 40.5)  # no links: every link of the profile
    for bad, says in (("partition:from=5", "missing parameter to"), ("partition:from=5,to=5", "to: must be after"),
                      ("partition:from=1,to=2,links=1>2", "SRC->DST"), ("partition:start_s=1,to=2", "unknown")):
        with pytest.raises(ConfigError, match=says):
            parse_profile(bad)
