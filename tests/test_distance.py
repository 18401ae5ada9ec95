import numpy as np
import pytest

from mjca import skeleton_distance


def brute_force(points, skeleton, radii, samples=20001):
    """Dense sampling of each segment's axis; distance to the envelope surface."""
    t = np.linspace(0, 1, samples)
    best = np.full(len(points), np.inf)
    seg = np.full(len(points), -1)
    for k in range(len(radii)):
        axis = skeleton[k] + t[:, None] * (skeleton[k + 1] - skeleton[k])
        d = np.sqrt(((points[:, None, :] - axis[None]) ** 2).sum(-1)).min(1) - radii[k]
        better = d < best
        best[better], seg[better] = d[better], k
    return best, seg


def test_against_dense_sampling(rng):
    skeleton = rng.uniform(-0.5, 0.5, (4, 3))
    radii = np.array([0.05, 0.08, 0.03])
    points = rng.uniform(-1, 1, (200, 3))
    result = skeleton_distance(points, skeleton, radii)
    best, seg = brute_force(points, skeleton, radii)
    # dense sampling overestimates by at most (step/2)^2 / (2 d); 1e-6 is ample here
    np.testing.assert_allclose(result.distances, best, atol=2e-6)
    i = int(np.argmin(best))
    assert result.distance == pytest.approx(best[i], abs=2e-6)
    assert result.segment == seg[i]
    np.testing.assert_array_equal(result.obstacle_point, points[i])
    # P_e lies on the envelope surface, between O and P
    k = result.segment
    assert np.linalg.norm(result.surface_point - result.robot_point) == pytest.approx(radii[k])
    assert np.linalg.norm(result.obstacle_point - result.surface_point) == pytest.approx(abs(result.distance))


@pytest.mark.parametrize(
    "point, expected_p, expected_d",
    [
        ((-0.3, 0.4, 0.0), (0.0, 0.0, 0.0), 0.5 - 0.1),  # sigma < 0: nearest to A
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -0.1),  # sigma = 0, on A
        ((0.5, 0.0, 0.3), (0.5, 0.0, 0.0), 0.3 - 0.1),  # 0 < sigma < 1: perpendicular foot
        ((1.3, 0.0, -0.4), (1.0, 0.0, 0.0), 0.5 - 0.1),  # sigma > 1: nearest to B
        ((0.25, 0.0, 0.0), (0.25, 0.0, 0.0), -0.1),  # on the axis
    ],
)
def test_hand_worked_cases(point, expected_p, expected_d):
    skeleton = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    result = skeleton_distance(np.array([point]), skeleton, np.array([0.1]))
    np.testing.assert_allclose(result.robot_point, expected_p, atol=1e-15)
    assert result.distance == pytest.approx(expected_d, abs=1e-15)
    assert result.segment == 0
    assert np.isfinite(result.surface_point).all()


def test_zero_length_segment_is_a_sphere():
    skeleton = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 1.0]])
    result = skeleton_distance(np.array([[0.0, 0.6, -0.8]]), skeleton, np.array([0.2, 0.1]))
    assert result.distance == pytest.approx(1.0 - 0.2)
    assert result.segment == 0
    np.testing.assert_allclose(result.surface_point, [0, 0.12, -0.16])


def test_nearest_segment_wins():
    skeleton = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0]])
    result = skeleton_distance(np.array([[0.9, 0.5, 0.0]]), skeleton, np.array([0.0, 0.0]))
    assert result.segment == 1 and result.distance == pytest.approx(0.1)


def test_empty_cloud():
    result = skeleton_distance(np.empty((0, 3)), np.zeros((2, 3)), np.array([0.1]))
    assert result.distance == np.inf and result.segment == -1
    assert result.obstacle_point is None and result.robot_point is None and result.surface_point is None
    assert result.distances.shape == (0,)


@pytest.mark.parametrize(
    "points, skeleton, radii, match",
    [
        (np.zeros((3, 2)), np.zeros((2, 3)), [0.1], "points_base"),
        (np.array([[np.nan, 0, 0]]), np.zeros((2, 3)), [0.1], "points_base"),
        (np.zeros((3, 3)), np.zeros((1, 3)), [], "skeleton_points"),
        (np.zeros((3, 3)), np.zeros((3, 3)), [0.1], "radii"),
        (np.zeros((3, 3)), np.zeros((2, 3)), [-0.1], "radii"),
    ],
)
def test_bad_input(points, skeleton, radii, match):
    with pytest.raises(ValueError, match=match):
        skeleton_distance(points, skeleton, radii)


@pytest.mark.parametrize("seen", [False, True])
def test_pruned_projection_is_the_dense_one(seen):
    """``project_near`` skips an obstacle segment's skeleton segments that its point's
    distance bound rules out; the result must be the dense projection's (every point against
    every segment) bit for bit: each point's least d_e and nearest segment (the first on
    ties, here exact ties of points at a segment's midpoint), and every pair nearer than the
    bound in the same order, at bounds from below every distance to beyond all of them, for
    zero-length skeleton segments and zero offsets too."""
    from mjca.distance import NearPairs, project_near, project_onto_segments

    rng = np.random.default_rng(7)
    for trial in range(60):
        n_seg = int(rng.integers(1, 8))
        skeleton = np.cumsum(rng.normal(0.0, 0.2, (n_seg + 1, 3)), axis=0)
        if trial % 4 == 0 and n_seg > 1:
            skeleton[2] = skeleton[1]
        radii = rng.uniform(0.0, 0.12, n_seg)
        n = int(rng.integers(1, 300))
        points = skeleton[rng.integers(0, n_seg + 1, n)] + rng.normal(0.0, rng.choice([0.05, 0.3, 1.0]), (n, 3))
        if trial % 5 == 0:
            points[: n // 3] = 0.5 * (skeleton[0] + skeleton[1])
        offsets = rng.normal(0.0, 0.06, (n, 3))
        offsets[::7] = 0.0
        bound = float(rng.choice([-1.0, 0.1, 0.3, 5.0]))
        dense = project_onto_segments(points, skeleton, radii, offsets=offsets)
        result, pairs = project_near(points, skeleton, radii, bound, offsets=offsets, seen=seen)
        envelope = dense.envelope_distance
        np.testing.assert_array_equal(result.distances, envelope.min(axis=1))
        assert result.distance == envelope.min()
        assert result.segment == np.argmin(envelope[np.argmin(envelope.min(axis=1))])
        expected = NearPairs.from_projection(dense, bound)
        np.testing.assert_array_equal(pairs.point, expected.point)
        np.testing.assert_array_equal(pairs.column, expected.column)
        np.testing.assert_array_equal(pairs.envelope_distance, expected.envelope_distance)
        np.testing.assert_array_equal(pairs.sigma, expected.sigma)
        np.testing.assert_array_equal(pairs.closest, expected.closest)
        if not seen:
            np.testing.assert_array_equal(pairs.obstacle, expected.obstacle)
            np.testing.assert_array_equal(pairs.axis_distance, expected.axis_distance)
