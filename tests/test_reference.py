"""Leader path, formation frame, broadcast padding (5), neighbour store and reference (6)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import LeaderPath
from agents.reference import (
    NeighbourStore,
    Plan,
    formation_reference,
    frame_from_velocity,
    frames_along,
    leader_path_state,
    pad_plan,
    path_frames,
    path_reference,
)

pytestmark = pytest.mark.unit
PATH = LeaderPath()


def test_leader_path_matches_section5_and_its_derivatives() -> None:
    t = np.linspace(0, 60, 601)
    ref = leader_path_state(t, PATH)
    s, c = np.sin(0.1 * t), np.cos(0.1 * t)
    np.testing.assert_allclose(ref[:, 0], 10 * (s - s**3))
    np.testing.assert_allclose(ref[:, 2], 10 * (c - c**3))
    np.testing.assert_allclose(ref[:, 4], 5 + s)
    h = 1e-5
    fd = (leader_path_state(t + h, PATH) - leader_path_state(t - h, PATH)) / (2 * h)
    np.testing.assert_allclose(ref[:, [1, 3, 5]], fd[:, [0, 2, 4]], atol=1e-6)
    assert np.all(ref[:, 6:] == 0)


def test_frame_is_orthonormal_right_handed_and_held_at_low_speed() -> None:
    r = frame_from_velocity(np.array([1.0, 1.0, 0.2]), np.eye(3), 0.1)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert r[2, 1] == pytest.approx(0.0)  # N is horizontal
    prev = np.eye(3)[:, [1, 0, 2]] * np.array([1, -1, 1])
    assert np.array_equal(frame_from_velocity(np.array([0.01, 0.0, 0.5]), prev, 0.1), prev)


def test_path_frames_follow_the_path_without_flipping() -> None:
    frames = path_frames(np.arange(300), 0.2, PATH, 0.1)
    # the path starts along +x, climbing at 0.1 m/s: T = (1, 0, 0.1) / ‖·‖, N = +y
    np.testing.assert_allclose(frames[0][:, 0], np.array([1.0, 0.0, 0.1]) / np.sqrt(1.01))
    np.testing.assert_allclose(frames[0][:, 1], [0.0, 1.0, 0.0], atol=1e-12)
    tangents = frames[:, :, 0]
    assert np.all(np.einsum("ij,ij->i", tangents[1:], tangents[:-1]) > 0.5)


@pytest.mark.parametrize("padding", ["hold", "velocity", "path"])
def test_padding_extends_the_plan(padding: str) -> None:
    states = np.zeros((26, 12))
    states[:, 0] = np.arange(26) * 0.2  # moving along x at 1 m/s
    states[:, 1] = 1.0
    path = path_reference(np.arange(26 + 11), 0.2, PATH, np.zeros(3), 0.1).states
    out = pad_plan(states, 11, padding, 0.2, path)  # type: ignore[arg-type]
    assert out.shape == (37, 12)
    np.testing.assert_array_equal(out[:26], states)
    if padding == "hold":
        np.testing.assert_array_equal(out[26:], np.repeat(states[-1:], 11, axis=0))
    elif padding == "velocity":
        np.testing.assert_allclose(out[26:, 0], 5.0 + 0.2 * np.arange(1, 12))
    else:
        np.testing.assert_allclose(out[26:, 0] - out[25, 0], path[26:, 0] - path[25, 0])


def _plan(sender: int, seq: int, k: int, n: int = 30, genuine: int = 26) -> Plan:
    states = np.zeros((n, 12))
    states[:, 0] = np.arange(k, k + n) * 0.2
    states[:, 1] = 1.0
    return Plan(sender, seq, k, states, np.repeat(np.eye(3)[None], n, axis=0), genuine)


def test_neighbour_store_newest_wins_and_discards() -> None:
    store = NeighbourStore((1, 2))
    assert store.offer(_plan(1, 2, 0))
    assert not store.offer(_plan(1, 1, 0))  # older: discarded
    assert not store.offer(_plan(1, 2, 0))  # duplicate: discarded
    assert not store.offer(_plan(9, 1, 0))  # not an in-neighbour
    assert store.discarded == 3 and not store.complete()
    assert store.offer(_plan(2, 1, 0)) and store.complete()
    assert store.get(1).seq == 2  # type: ignore[union-attr]


def test_plan_sampling_holds_past_its_end_and_flags_padding() -> None:
    plan = _plan(1, 1, 10, n=30, genuine=26)
    states, _, pad = plan.sample(np.arange(30, 45))
    assert pad[:5].sum() == 0 and pad[6:].all()  # genuine up to k + 25 = 35
    np.testing.assert_array_equal(states[-1], plan.states[-1])


def test_formation_reference_adds_rotated_offsets() -> None:
    plan = _plan(1, 1, 0)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # frame turned 90° about z
    plan = Plan(1, 1, 0, plan.states, np.repeat(rot[None], 30, axis=0), 26)
    steps = np.arange(3, 29)
    ref = formation_reference([(plan, np.zeros(3))], np.array([0.5, 0.0, 0.0]), steps, 0.2, "broadcast",
                              path_frames(steps, 0.2, PATH, 0.1), 0.1, np.eye(3))
    np.testing.assert_allclose(ref.states[:, 0], plan.states[3:29, 0])
    np.testing.assert_allclose(ref.states[:, 2], 0.5)  # e_i along the frame's T = world +y
    np.testing.assert_allclose(ref.states[:, [3, 5]], 0.0, atol=1e-12)
    assert ref.plan_ages == (3,)
    assert ref.padding_fraction == pytest.approx(3 / 26)  # steps 26, 27, 28 are padding


def test_neighbour_frame_is_built_from_the_plan_velocity() -> None:
    plan = _plan(1, 1, 0)
    steps = np.arange(0, 26)
    ref = formation_reference([(plan, np.zeros(3))], np.array([0.0, 0.5, 0.0]), steps, 0.2, "neighbour",
                              path_frames(steps, 0.2, PATH, 0.1), 0.1, np.eye(3))
    np.testing.assert_allclose(ref.frames, np.repeat(frames_along(np.array([[1.0, 0, 0]]), np.eye(3), 0.1), 26, 0))
    np.testing.assert_allclose(ref.states[:, 2], 0.5)
