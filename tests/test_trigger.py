"""The event trigger (7)-(8) and its threshold; the measured trigger level of edmpc-measured."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import MeasuredLevelConfig, TriggerConfig
from agents.trigger import EventTrigger
from common.config import ConfigError

pytestmark = pytest.mark.unit


def test_threshold_matches_spec_reading_of_section5() -> None:
    cfg = TriggerConfig()
    o = cfg.threshold(5.0)
    assert o == pytest.approx(0.80, abs=0.01)
    # Δ_i = O L_p^(T − ζT) = 3.58 is where L_p = 1.645 comes from
    assert o * cfg.lipschitz ** (5.0 - 0.4 * 5.0) == pytest.approx(3.58, abs=0.01)


def test_event_trigger_reasons() -> None:
    trig = EventTrigger(TriggerConfig(min_interval_steps=2, max_interval_steps=7), 5.0)
    x = np.zeros(12)
    assert trig.decide(0, x, None, None).reason == "initial"
    assert trig.decide(0, x, None, None, first="first_plan").reason == "first_plan"
    far = np.full(12, 1.0)  # ‖ξ̄ − ξ*‖ = √12 > O
    assert trig.decide(1, far, 0, x).reason is None  # before min_interval_steps
    assert trig.decide(2, far, 0, x).reason == "deviation"
    near = np.full(12, 0.01)
    assert trig.decide(6, near, 0, x).reason is None
    assert trig.decide(7, near, 0, x).reason == "max_interval"
    assert trig.decide(3, near, 0, None).reason == "max_interval"  # plan exhausted


def test_periodic_trigger_solves_every_step() -> None:
    trig = EventTrigger(TriggerConfig(kind="periodic"), 5.0)
    assert trig.decide(5, np.zeros(12), 4, np.zeros(12)).reason == "periodic"


def _measured(**kw: float) -> EventTrigger:
    """The measured trigger level of edmpc-measured, after 50 steps of calm flight (δ ~ 1.6 mm, as measured)."""
    cfg = TriggerConfig(measured=MeasuredLevelConfig(**{"gain": 20.0, "window_steps": 50, **kw}))
    trig = EventTrigger(cfg, 5.0)
    for delta in np.random.default_rng(0).uniform(0.0005, 0.003, 50):
        trig.observe(float(delta))
    return trig


def test_measured_level_fires_on_a_step_disturbance_and_not_in_calm_flight() -> None:
    trig = _measured()
    x = np.zeros(12)
    calm = np.full(12, 0.02 / np.sqrt(12))  # 2 cm: what 7 steps of calm flight accumulate (p95, measured)
    assert trig.level == pytest.approx(20 * trig.calm)
    assert 0.02 < trig.level < 0.06
    assert trig.decide(3, calm, 0, x).reason is None
    trig.observe(0.6)  # one step of the 3 m/s² gust of paper-gust
    gust = np.full(12, 0.6 / np.sqrt(12))
    assert trig.decide(1, gust, 0, x).reason == "deviation"
    assert trig.level < 0.06  # a gust of a few steps does not move the median
    # the paper's level O = 0.80 does not see that gust at all
    assert EventTrigger(TriggerConfig(), 5.0).decide(1, gust, 0, x).reason is None


def test_measured_level_needs_an_observation_and_falls_back_to_the_papers() -> None:
    trig = EventTrigger(TriggerConfig(measured=MeasuredLevelConfig()), 5.0)
    assert trig.level == pytest.approx(TriggerConfig().threshold(5.0))


def test_measured_level_is_capped_at_the_papers_so_a_large_median_cannot_silence_it() -> None:
    """A window full of large one-step errors (PX4's fly-in, off the plan) would put gain x median at metres:
    the level stays at O, and a deviation beyond O still fires."""
    trig = _measured()
    for _ in range(50):
        trig.observe(0.5)
    o = TriggerConfig().threshold(5.0)
    assert 20 * trig.calm == pytest.approx(10.0) and trig.level == pytest.approx(o)
    x = np.zeros(12)
    assert trig.decide(3, np.full(12, 1.5 * o / np.sqrt(12)), 0, x).reason == "deviation"


def test_neighbour_trigger_fires_on_a_reference_shift_beyond_its_own_level() -> None:
    x = np.zeros(12)
    trig = _measured(neighbour_gain=60.0)
    level = 60.0 * trig.calm
    assert trig.decide(3, x, 0, x, reference_shift=0.5 * level).reason is None
    assert trig.decide(3, x, 0, x, reference_shift=2.0 * level).reason == "neighbour"
    assert _measured().decide(3, x, 0, x, reference_shift=2.0 * level).reason is None  # not configured


def test_only_a_one_step_error_that_stands_out_is_a_disturbance() -> None:
    trig = _measured(disturbance_gain=5.0)
    calm = np.full(12, 2.0 * trig.calm / np.sqrt(12))
    np.testing.assert_array_equal(trig.disturbance(calm), np.zeros(12))
    push = np.zeros(12)
    push[1] = 0.6  # 3 m/s² over 0.2 s on the x velocity
    np.testing.assert_array_equal(trig.disturbance(push), push)


@pytest.mark.parametrize("field, value", [("gain", 0.0), ("window_steps", 0), ("neighbour_gain", -1.0),
                                          ("disturbance_gain", 0.0)])
def test_measured_level_rejects_bad_values_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ConfigError) as exc:
        MeasuredLevelConfig(**{field: value})
    assert exc.value.field == field
