"""Many skeletons' per-segment distances in one call (``mjca.distance.segment_minima``), the
batched forward kinematics behind it (``Robot.skeleton_points_many``), and the controller's
look-ahead that scores its candidates with them (``mjca.control.escape.lookahead_escape``)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import mjca
from mjca.control.approach import frame_minima, segment_distances_many
from mjca.control.escape import LOOKAHEAD_HORIZON, escape_candidates, lookahead_escape
from mjca.distance import segment_minima
from mjca.pipeline import FrameResult
from mjca.sim.truth import segment_segment_distance

HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])


def _cloud(robot, rng, count=300):
    """Points and shadow-like offsets round the arm at home (some inside its envelope)."""
    skeleton = robot.skeleton_points(HOME)
    around = skeleton[rng.integers(0, len(skeleton), count)] + rng.normal(scale=0.25, size=(count, 3))
    offsets = rng.normal(scale=0.05, size=(count, 3))
    offsets[::5] = 0.0  # a point without a shadow: a zero-length segment
    return around, offsets


def _configurations(robot, rng, count):
    """Home and configurations up to a joint velocity limit's 0.3 s away (the look-ahead's
    reach), so the pruning sees small and large moves alike."""
    spread = rng.uniform(-1.0, 1.0, size=(count, robot.nq)) * 2.6 * LOOKAHEAD_HORIZON
    return np.clip(HOME + spread, robot.lower, robot.upper)


def test_the_batched_kinematics_are_pinocchios_to_the_bit(panda, rng):
    qs = _configurations(panda, rng, 25)
    many = panda.skeleton_points_many(qs)
    assert many.shape == (25, len(panda.radii) + 1, 3)
    for q, points in zip(qs, many):
        assert np.array_equal(points, panda.skeleton_points(q))
    with pytest.raises(ValueError, match=r"qs must have shape \(m, 7\)"):
        panda.skeleton_points_many(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="finite"):
        panda.skeleton_points_many(np.full((1, 7), np.nan))


@pytest.mark.parametrize("shadows", [False, True])
def test_each_entry_is_the_skeleton_distance_of_that_segment(panda, rng, shadows):
    """Against ``skeleton_distance`` segment by segment (the same bits) and against Ericson's
    closest points written apart (``mjca.sim.truth``), point by point, to 1e-12 m."""
    points, offsets = _cloud(panda, rng)
    offsets = offsets if shadows else None
    skeletons = panda.skeleton_points_many(_configurations(panda, rng, 12))
    reference = panda.skeleton_points(HOME)
    radii = panda.radii
    got = segment_minima(points, skeletons, radii, offsets=offsets, reference=reference)
    ends = points + (offsets if shadows else 0.0)
    for j, skeleton in enumerate(skeletons):
        for k in range(len(radii)):
            expected = mjca.skeleton_distance(points, skeleton[k:k + 2], radii[k:k + 1], offsets=offsets).distance
            assert got[j, k] == expected
            brute = min(segment_segment_distance(skeleton[k], skeleton[k + 1], p, e) for p, e in zip(points, ends))
            assert got[j, k] == pytest.approx(brute - radii[k], abs=1e-12)
    # the reference decides the cost only
    assert np.array_equal(segment_minima(points, skeletons, radii, offsets=offsets), got)
    far = reference + 5.0
    assert np.array_equal(segment_minima(points, skeletons, radii, offsets=offsets, reference=far), got)


def test_without_points_every_entry_is_infinite_and_bad_input_is_named(panda):
    skeletons = panda.skeleton_points_many(HOME[None])
    assert np.isinf(segment_minima(np.empty((0, 3)), skeletons, panda.radii)).all()
    with pytest.raises(ValueError, match=rf"skeletons must have shape \(m, {len(panda.radii) + 1}, 3\)"):
        segment_minima(np.zeros((1, 3)), skeletons[0], panda.radii)
    with pytest.raises(ValueError, match="offsets must have shape"):
        segment_minima(np.zeros((2, 3)), skeletons, panda.radii, offsets=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="points_base must be finite"):
        segment_minima(np.full((1, 3), np.inf), skeletons, panda.radii)


def test_a_frames_minima_are_its_distance_at(panda, rng):
    """``FrameResult.segment_minima`` (its segments, or its points and held points) and a
    frame with only ``distance_at`` (``frame_minima``'s fallback) against ``distance_at``."""
    points, offsets = _cloud(panda, rng, 120)
    skeletons = panda.skeleton_points_many(_configurations(panda, rng, 6))
    radii = panda.radii
    held = points[:7] + 0.3
    for segments in ((points, offsets), None):
        frame = SimpleNamespace(segments=segments, obstacles=points, held=held,
                                distance_points=np.concatenate([points, held]))
        at = lambda s, r, frame=frame: FrameResult.distance_at(frame, s, r)  # noqa: E731
        expected = np.array([[at(s[k:k + 2], radii[k:k + 1]).distance for k in range(len(radii))] for s in skeletons])
        assert np.array_equal(FrameResult.segment_minima(frame, skeletons, radii), expected)
        assert np.array_equal(frame_minima(SimpleNamespace(distance_at=at))(skeletons, radii), expected)
    plain = SimpleNamespace(obstacles=points)
    assert np.array_equal(segment_distances_many(points, skeletons, radii, frame_minima(plain, points)),
                          segment_minima(points, skeletons, radii))


def test_the_look_ahead_on_a_real_arm_chooses_as_one_configuration_at_a_time(panda, rng):
    """The controller's batched scoring (its ``distances_of``) against the scoring of every
    configuration alone, by Pinocchio's skeleton and ``skeleton_distance`` per segment: the
    same direction, over pincer-like clouds round the forearm."""
    radii = panda.radii
    skeleton = panda.skeleton_points(HOME)
    chosen = 0
    for trial in range(6):
        mid = 0.5 * (skeleton[1] + skeleton[2])
        side = rng.normal(size=3)
        side /= np.linalg.norm(side)
        gap = 0.1 + 0.03 * trial
        points = np.vstack([mid + gap * side + 0.02 * rng.normal(size=(40, 3)),
                            mid - gap * side + 0.02 * rng.normal(size=(40, 3))])
        offsets = 0.03 * rng.normal(size=points.shape)
        jacobians = panda.skeleton_jacobians(HOME)  # (n+1, 3, n_q): the forearm's middle's
        jacobian = 0.5 * (jacobians[1] + jacobians[2])
        candidates = escape_candidates(jacobian, np.full(7, 2.2))
        closing = np.where(np.arange(len(radii)) == 1, 0.5, 0.0)

        def batched(qs):
            return segment_minima(points, panda.skeleton_points_many(qs), radii, offsets=offsets, reference=skeleton)

        def alone(qs):
            return np.array([[mjca.skeleton_distance(points, panda.skeleton_points(q)[k:k + 2], radii[k:k + 1],
                                                     offsets=offsets).distance for k in range(len(radii))]
                             for q in qs])

        fast = lookahead_escape(HOME, candidates, LOOKAHEAD_HORIZON, panda.lower, panda.upper, batched, closing)
        slow = lookahead_escape(HOME, candidates, LOOKAHEAD_HORIZON, panda.lower, panda.upper, alone, closing)
        assert (fast is None) == (slow is None)
        if fast is not None:
            chosen += 1
            assert np.array_equal(fast, slow)
    assert chosen > 0  # some trial had an escape to choose
