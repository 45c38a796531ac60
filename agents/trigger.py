"""The event trigger (7)-(8), the periodic trigger of the DMPC baseline, and the start-up rule."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from agents.config import TriggerConfig

# "conflict": the last line of defence (issue 20, agents/separation.py): a predicted conflict with a held plan
Reason = Literal["initial", "first_plan", "deviation", "neighbour", "max_interval", "periodic", "conflict"]
REASONS: tuple[Reason, ...] = ("initial", "first_plan", "deviation", "neighbour", "max_interval", "periodic",
                               "conflict")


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
    With ``measured`` the level is gain × the median one-step prediction error seen (:meth:`observe`), capped
    at O, and a reference shift (a newer in-neighbour plan) beyond ``neighbour_gain`` × that median fires too
    (reason ``neighbour``).
    """

    def __init__(self, cfg: TriggerConfig, horizon_s: float) -> None:
        self.cfg = cfg
        self.threshold = cfg.threshold(horizon_s)
        self._errors: deque[float] = deque(maxlen=cfg.measured.window_steps if cfg.measured else 1)
        self._calm = 0.0

    def observe(self, one_step_error: float) -> None:
        """Record δ(k) = ‖ξ̄(k) − f(ξ̄(k−1), F(k−1))‖, the disturbance seen over the last step."""
        self._errors.append(one_step_error)
        self._calm = float(np.median(self._errors))  # once a step: the level, the neighbour test and δ̂ read it

    @property
    def calm(self) -> float:
        """The median one-step error δ observed in the window (0 before the first)."""
        return self._calm

    def disturbance(self, one_step_error: np.ndarray) -> np.ndarray:
        """The one-step error if it stands out of calm flight (above ``disturbance_gain`` × median δ), else 0."""
        m = self.cfg.measured
        big = m is not None and float(np.linalg.norm(one_step_error)) > m.disturbance_gain * self.calm
        return one_step_error if big else np.zeros_like(one_step_error)

    @property
    def level(self) -> float:
        """The trigger level in force: O of (7), or gain × median δ once one has been observed, never above O.

        The cap: a median that grows with the error it should fire on silences the trigger for good. On PX4 the
        fly-in (PX4 takes off at its own pace, off the plan) filled the window with large δ, the level rose past
        metres, no deviation ever fired, and the followers swung 1-4 m about their references until one was lost
        (docs/safety.md); at O the trigger fires as EDMPC's does. In the sim plant's calm flight the level is
        about 0.03, far below O (0.81 in the paper scenario)."""
        m = self.cfg.measured
        if m is None or not self._errors:
            return self.threshold
        return min(m.gain * self.calm, self.threshold)

    def decide(
        self,
        k: int,
        state: np.ndarray,
        last_solve_k: int | None,
        predicted: np.ndarray | None,
        first: Reason = "initial",
        reference_shift: float = 0.0,
    ) -> TriggerDecision:
        """Decide at step k.

        Args:
            k: current step.
            state: measured ξ̄_i(k).
            last_solve_k: t_k of the stored plan, or None if there is none yet.
            predicted: ξ*(k|t_k) of the stored plan (None if the plan does not reach k).
            first: reason to report for the first solve (``initial``, or ``first_plan`` for a follower that
                waited for its in-neighbours' first plans).
            reference_shift: how far (m) newer in-neighbour plans move the stored plan's reference (6) (0 if
                none came since t_k; used with ``measured.neighbour_gain``).
        """
        if last_solve_k is None:
            return TriggerDecision(first, 0.0)
        deviation = float(np.linalg.norm(state - predicted)) if predicted is not None else float("inf")
        if self.cfg.kind == "periodic":
            return TriggerDecision("periodic", deviation)
        elapsed = k - last_solve_k
        if elapsed >= self.cfg.max_interval_steps or predicted is None:
            return TriggerDecision("max_interval", deviation)
        if elapsed < self.cfg.min_interval_steps:
            return TriggerDecision(None, deviation)
        if deviation > self.level:  # (7)
            return TriggerDecision("deviation", deviation)
        m = self.cfg.measured
        if m is not None and m.neighbour_gain is not None and reference_shift > m.neighbour_gain * self.calm > 0:
            return TriggerDecision("neighbour", deviation)
        return TriggerDecision(None, deviation)
