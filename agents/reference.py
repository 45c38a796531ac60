"""The leader's path, the formation frame, the broadcast (5), the neighbour store and the reference (6).

Pure functions and small classes over NumPy arrays; no transport. Times are integer steps k (t = k Δt).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from agents.config import LeaderPath, Padding
from plant.model import NX, POS, VEL

_Z = np.array([0.0, 0.0, 1.0])


def leader_path_state(t_s: np.ndarray | float, path: LeaderPath) -> np.ndarray:
    """The leader's reference ξ_r(t) of Section 5: positions, their analytic derivatives, level attitude, ψ = 0.

    Args:
        t_s: time(s) (s), scalar or (n,).
        path: the path parameters.

    Returns:
        (n, 12) reference states (or (12,) for a scalar time).
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    w, a = path.rate_radps, path.amplitude_m
    s, c = np.sin(w * t), np.cos(w * t)
    out = np.zeros((t.size, NX))
    out[:, 0] = a * (s - s**3)
    out[:, 1] = a * w * c * (1.0 - 3.0 * s**2)
    out[:, 2] = a * (c - c**3)
    out[:, 3] = -a * w * s * (1.0 - 3.0 * c**2)
    out[:, 4] = path.altitude_m + path.altitude_amplitude_m * s
    out[:, 5] = path.altitude_amplitude_m * w * c
    return out[0] if np.ndim(t_s) == 0 else out


def frame_from_velocity(velocity: np.ndarray, previous: np.ndarray, min_speed_mps: float) -> np.ndarray:
    """Formation frame R = [T N B] from a velocity (docs/method.md, the reference).

    T is the unit velocity, N the horizontal left normal ẑ × T (normalised), B = T × N. Frenet–Serret is
    undefined on straight pieces, so the normal is taken horizontal; below ``min_speed_mps`` of horizontal
    speed the previous frame is held, which also keeps the frame from flipping.
    """
    return frames_along(np.asarray(velocity, dtype=float)[None, :], previous, min_speed_mps)[0]


def frames_along(velocities: np.ndarray, previous: np.ndarray, min_speed_mps: float) -> np.ndarray:
    """Frames (n, 3, 3) for a sequence of velocities (n, 3), each held from the one before where the speed is
    too low (:func:`frame_from_velocity`), all at once: a horizon's frames are one pass of array operations."""
    v = np.asarray(velocities, dtype=float)
    out = np.empty((len(v), 3, 3))
    if not len(v):
        return out
    t = v / np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]
    n = np.stack([-t[:, 1], t[:, 0], np.zeros(len(t))], axis=1)  # ẑ × T
    n /= np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]
    b = np.stack([-t[:, 2] * n[:, 1], t[:, 2] * n[:, 0], t[:, 0] * n[:, 1] - t[:, 1] * n[:, 0]], axis=1)  # T × N
    fast = np.hypot(v[:, 0], v[:, 1]) >= min_speed_mps
    out[:, :, 0], out[:, :, 1], out[:, :, 2] = t, n, b
    # a slow sample holds the last fast one before it, or ``previous``
    last_fast = np.maximum.accumulate(np.where(fast, np.arange(len(v)), -1))
    held = last_fast >= 0
    out[held] = out[last_fast[held]]
    out[~held] = previous
    return out


def path_frames(steps: np.ndarray, dt_s: float, path: LeaderPath, min_speed_mps: float) -> np.ndarray:
    """R_path(t): the frame of the leader's predefined path at the given steps (n, 3, 3)."""
    ref = leader_path_state(np.asarray(steps, dtype=float) * dt_s, path)
    return frames_along(ref[:, VEL], np.eye(3), min_speed_mps)


@dataclass(frozen=True)
class Plan:
    """A broadcast ξ_j^b(s|t_k) as a receiver holds it: (5) with its padding and its formation frames.

    Attributes:
        sender: vehicle id j.
        seq: j's broadcast sequence number.
        k: t_k, the step the plan starts at.
        states: (n, 12) states for steps k .. k+n−1.
        frames: (n, 3, 3) formation frames at those steps.
        genuine: the number of leading samples that are genuine prediction (N + 1).
    """

    sender: int
    seq: int
    k: int
    states: np.ndarray
    frames: np.ndarray
    genuine: int

    def indices(self, steps: np.ndarray) -> np.ndarray:
        """Sample indices for absolute steps: clipped into the plan (past its end the last sample is held)."""
        return np.clip(np.asarray(steps) - self.k, 0, len(self.states) - 1)

    def sample(self, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States, frames and an is-padding mask at absolute ``steps``."""
        steps = np.asarray(steps)
        idx = self.indices(steps)
        return self.states[idx], self.frames[idx], (steps - self.k) >= self.genuine

    def genuine_until(self) -> int:
        """The last absolute step that is a genuine prediction, t_k + T."""
        return self.k + self.genuine - 1


def pad_plan(
    states: np.ndarray,
    pad_steps: int,
    padding: Padding,
    dt_s: float,
    path_states: np.ndarray | None = None,
) -> np.ndarray:
    """Extend the optimal prediction ξ*(k..k+N) by ``pad_steps`` samples, as the broadcast (5) does.

    Args:
        states: (N+1, 12) the genuine prediction.
        pad_steps: samples to append.
        padding: ``hold`` the terminal state (5); ``velocity``: move on with the terminal velocity;
            ``path``: follow the displacement of the sender's reference path from the terminal step on.
        dt_s: sampling period (s).
        path_states: (N+1+pad_steps, 12) the sender's formation reference path on the same steps (for ``path``).
    """
    if pad_steps == 0:
        return states
    term = states[-1]
    pad = np.repeat(term[None, :], pad_steps, axis=0)
    if padding == "velocity":
        j = np.arange(1, pad_steps + 1)[:, None] * dt_s
        pad[:, list(POS)] = term[list(POS)] + j * term[list(VEL)]
    elif padding == "path":
        if path_states is None:
            raise ValueError("path padding needs the reference path")
        n = len(states)
        disp = path_states[n:, :] - path_states[n - 1]
        pad[:, list(POS)] = term[list(POS)] + disp[:, list(POS)]
        pad[:, list(VEL)] = path_states[n:, list(VEL)]
    return np.vstack([states, pad])


# "braking": the last line of defence flies its braking manoeuvre (issue 20), told by the agent, not derived here
Mode = Literal["path", "waiting", "tracking", "silent", "holding", "braking"]
MODES: tuple[Mode, ...] = ("path", "waiting", "tracking", "silent", "holding", "braking")


def neighbour_mode(k: int, plans: Sequence[Plan | None], silent_after_steps: int) -> Mode:
    """What a follower's reference rests on at step k: the degraded behaviour when in-neighbours go quiet.

    ``path``: no in-neighbour plans are used (the leader, the decoupled control). ``waiting``: the start-up rule
    holds until every in-neighbour's first plan has come. ``tracking``: every plan held is younger than
    ``silent_after_steps``. ``silent``: an in-neighbour has been quiet longer; its last plan is followed on
    into its padding (``broadcast.padding``: held, velocity or path). ``holding``: k is past the end of a held
    plan, padding included; the reference holds that plan's last sample, so the follower hovers where the
    formation was last predicted to be, until the neighbour is heard again.
    """
    if not plans:
        return "path"
    if any(p is None for p in plans):
        return "waiting"
    if any(k >= p.k + len(p.states) for p in plans):  # type: ignore[union-attr]
        return "holding"
    if any(k - p.k > silent_after_steps for p in plans):  # type: ignore[union-attr]
        return "silent"
    return "tracking"


class NeighbourStore:
    """The newest plan received from each in-neighbour (CASE 1 and CASE 2 of Section 3.1).

    The agent samples whatever plan it holds: the newest if it has arrived (CASE 2), the historical one
    otherwise (CASE 1). A plan whose seq is not newer than the one held is discarded and counted.
    """

    def __init__(self, neighbours: tuple[int, ...]) -> None:
        self._plans: dict[int, Plan] = {}
        self._neighbours = frozenset(neighbours)
        self.discarded = 0

    def offer(self, plan: Plan) -> bool:
        """Keep ``plan`` if it is the newest from its sender; return whether it was kept."""
        if plan.sender not in self._neighbours:
            self.discarded += 1
            return False
        held = self._plans.get(plan.sender)
        if held is not None and plan.seq <= held.seq:
            self.discarded += 1
            return False
        self._plans[plan.sender] = plan
        return True

    def get(self, sender: int) -> Plan | None:
        """The newest plan held from ``sender``, if any."""
        return self._plans.get(sender)

    def complete(self) -> bool:
        """Whether a plan from every in-neighbour has arrived (the start-up rule)."""
        return self._neighbours.issubset(self._plans)


@dataclass(frozen=True)
class Reference:
    """The reference trajectory ξ_i,r over a horizon and what it was built from.

    Attributes:
        states: (N+1, 12) reference states for steps k .. k+N.
        frames: (N+1, 3, 3) formation frames on those steps (relayed in this agent's broadcast).
        padding_fraction: share of samples that came from a plan's padding (0 for the path reference).
        plan_ages: ages (steps) of the in-neighbour plans used, k − t_k^j.
    """

    states: np.ndarray
    frames: np.ndarray
    padding_fraction: float
    plan_ages: tuple[int, ...]


def offset_velocity(frames: np.ndarray, offset: np.ndarray, dt_s: float) -> np.ndarray:
    """d/dt [R(s) e] by central differences of the sampled frames (one-sided at the ends), (n, 3)."""
    rotated = frames @ offset
    if len(rotated) < 2:
        return np.zeros_like(rotated)
    return np.gradient(rotated, dt_s, axis=0)


def formation_reference(
    plans: list[tuple[Plan, np.ndarray]],
    own_offset: np.ndarray,
    steps: np.ndarray,
    dt_s: float,
    frame_source: str,
    path_frames_on_steps: np.ndarray,
    min_speed_mps: float,
    previous_frame: np.ndarray,
) -> Reference:
    """ξ_i,r(s) = ξ_j^b(s) + R(s)(e_i − e_j) of (6), averaged over the in-neighbours j (docs/method.md).

    Args:
        plans: the in-neighbours' held plans with their offsets e_j.
        own_offset: e_i.
        steps: the absolute steps of the horizon, k .. k+N.
        dt_s: sampling period (s).
        frame_source: ``broadcast`` (the frame relayed in the plan of the first in-neighbour), ``path``
            (``path_frames_on_steps``), ``neighbour`` (built from the first in-neighbour plan's velocity).
        path_frames_on_steps: R_path on ``steps`` (used by ``path``).
        min_speed_mps: frame hold speed (``neighbour``).
        previous_frame: the frame to hold from when a velocity is too low (``neighbour``).
    """
    k = int(steps[0])
    first_states, first_frames, _ = plans[0][0].sample(steps)
    if frame_source == "broadcast":
        frames = first_frames
    elif frame_source == "path":
        frames = path_frames_on_steps
    else:
        frames = frames_along(first_states[:, list(VEL)], previous_frame, min_speed_mps)
    ref = np.zeros((len(steps), NX))
    padded = 0
    for plan, offset_j in plans:
        states, _, is_pad = plan.sample(steps)
        rel = own_offset - offset_j
        ref[:, list(POS)] += states[:, list(POS)] + frames @ rel
        ref[:, list(VEL)] += states[:, list(VEL)] + offset_velocity(frames, rel, dt_s)
        padded += int(is_pad.sum())
    ref /= len(plans)
    return Reference(
        states=ref,
        frames=frames,
        padding_fraction=padded / (len(plans) * len(steps)),
        plan_ages=tuple(k - plan.k for plan, _ in plans),
    )


def path_reference(
    steps: np.ndarray, dt_s: float, path: LeaderPath, offset: np.ndarray, min_speed_mps: float
) -> Reference:
    """The leader's predefined path plus R_path(s) e_i: the leader's own reference, and the decoupled control's."""
    ref = leader_path_state(np.asarray(steps, dtype=float) * dt_s, path)
    frames = path_frames(steps, dt_s, path, min_speed_mps)
    if np.any(offset):
        ref[:, list(POS)] += frames @ offset
        ref[:, list(VEL)] += offset_velocity(frames, offset, dt_s)
    return Reference(states=ref, frames=frames, padding_fraction=0.0, plan_ages=())
