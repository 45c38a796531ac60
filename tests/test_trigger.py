"""The event trigger (7)-(8) and its threshold."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import TriggerConfig
from agents.trigger import EventTrigger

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
