"""Formation geometry a controller may need: the leader's path and offsets in the formation frame."""

from __future__ import annotations

import numpy as np

from agents.config import LeaderPath
from agents.reference import frames_along, leader_path_state
from plant.model import POS, VEL

FRAME_MIN_SPEED_MPS = 0.1  # below this horizontal speed the formation frame is held (the scenarios' default)


def leader_reference(path: LeaderPath, t_s: float, previous_frame: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The leader's predefined path at time ``t_s``: position (3, m), velocity (3, m/s), acceleration (3, m/s²,
    a central difference of the analytic velocity) and the formation frame R = [T N B] of its velocity (3, 3)."""
    h = 1e-3
    now, before, after = leader_path_state(np.array([t_s, t_s - h, t_s + h]), path)
    frame = frames_along(now[list(VEL)][None, :], np.eye(3) if previous_frame is None else previous_frame,
                         FRAME_MIN_SPEED_MPS)[0]
    return now[list(POS)], now[list(VEL)], (after[list(VEL)] - before[list(VEL)]) / (2 * h), frame


def offset_in_frame(frame: np.ndarray, offset_m: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """An offset given in the formation frame, in the world frame (m)."""
    return np.asarray(frame) @ np.asarray(offset_m, dtype=float)
