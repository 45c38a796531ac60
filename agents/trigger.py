"""The event trigger (7)-(8), the periodic trigger of the DMPC baseline, and the start-up rule."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from agents.config import TriggerConfig

Reason = Literal["initial", "first_plan", "deviation", "max_interval", "periodic"]
REASONS: tuple[Reason, ...] = ("initial", "first_plan", "deviation", "max_interval", "periodic")


@dataclass(frozen=True)
class TriggerDecision:
    """What the trigger decided at one step.

    Attributes:
        reason: why K_i is solved at this step, or None (run the stored plan open loop, Algorithm 1 line 15).
        deviation: ‖ξ̄(k) − ξ*(k|t_k)‖, the measured state against the stored prediction (0 without a plan).
    """

    reason: Reason | None
    deviation: float


class EventTrigger:
    """Decides when agent i re-solves K_i(t_k).

    ``event`` (7)-(8): solve when the measured state leaves the stored prediction by more than
    O = ω̄ ζ T e^(L_p ζ T), but not before ``min_interval_steps``, and at the latest after ``max_interval_steps``
    (the horizon bound t_k + T of (8) is the largest allowed value). ``periodic``: solve at every step.
    """

    def __init__(self, cfg: TriggerConfig, horizon_s: float) -> None:
        self.cfg = cfg
        self.threshold = cfg.threshold(horizon_s)

    def decide(
        self,
        k: int,
        state: np.ndarray,
        last_solve_k: int | None,
        predicted: np.ndarray | None,
        first: Reason = "initial",
    ) -> TriggerDecision:
        """Decide at step k.

        Args:
            k: current step.
            state: measured ξ̄_i(k).
            last_solve_k: t_k of the stored plan, or None if there is none yet.
            predicted: ξ*(k|t_k) of the stored plan (None if the plan does not reach k).
            first: reason to report for the first solve (``initial``, or ``first_plan`` for a follower that
                waited for its in-neighbours' first plans).
        """
        if last_solve_k is None:
            return TriggerDecision(first, 0.0)
        deviation = float(np.linalg.norm(state - predicted)) if predicted is not None else float("inf")
        if self.cfg.kind == "periodic":
            return TriggerDecision("periodic", deviation)
        elapsed = k - last_solve_k
        if elapsed >= self.cfg.max_interval_steps or predicted is None:
            return TriggerDecision("max_interval", deviation)
        if elapsed >= self.cfg.min_interval_steps and deviation > self.threshold:  # (7)
            return TriggerDecision("deviation", deviation)
        return TriggerDecision(None, deviation)
