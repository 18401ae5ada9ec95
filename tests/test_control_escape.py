"""The QP's dampers per obstacle and the finite look-ahead escape (mjca.control.escape)."""

import numpy as np
import pytest

from mjca.control.escape import escape_candidates, lookahead_escape, obstacle_damper_points

# one vertical segment from z = 0.6 down to z = 0.4 at the origin, radius 0.09
SKELETON = np.array([[0.0, 0.0, 0.6], [0.0, 0.0, 0.4]])
RADII = np.array([0.09])


def _board(y: float) -> np.ndarray:
    """A board's face: a 0.3 x 0.12 m grid of points 1 cm apart in the plane y."""
    x, z = np.meshgrid(np.linspace(-0.15, 0.15, 31), np.linspace(0.44, 0.56, 13))
    return np.column_stack([x.ravel(), np.full(x.size, y), z.ravel()])


def test_a_large_obstacle_does_not_take_a_small_ones_damper():
    board = _board(-0.12)
    sphere = np.array([[0.0, 0.2, 0.5], [0.01, 0.2, 0.5], [0.0, 0.21, 0.5]])
    points = np.vstack([board, sphere])
    # two slots: one per obstacle, the board's nearest point and the sphere's nearest point
    chosen, segments = obstacle_damper_points(points, SKELETON, RADII, reach=0.45, per_segment=2, link=0.1)
    assert len(chosen) == 2 and (segments == 0).all()
    radial = np.linalg.norm(points[:, :2], axis=1)  # brute force: the segment is vertical, z inside it
    assert np.allclose(chosen[0], points[np.argmin(radial)])
    assert np.allclose(chosen[1], sphere[np.argmin(np.linalg.norm(sphere[:, :2], axis=1))])
    # four slots: the two left go to the board's nearest points 0.1 m from those taken
    four, _ = obstacle_damper_points(points, SKELETON, RADII, 0.45, 4, 0.1)
    assert len(four) == 4 and np.allclose(four[:2], chosen)
    assert np.allclose(four[2:, 1], -0.12) and (np.linalg.norm(four[2:, None] - four[None, :2], axis=2) >= 0.1).all()
    # beyond reach: none; per_segment = 1: the nearer obstacle only
    assert len(obstacle_damper_points(points, SKELETON, RADII, 0.01, 4, 0.1)[0]) == 0
    one, _ = obstacle_damper_points(points, SKELETON, RADII, 0.45, 1, 0.1)
    assert np.allclose(one, chosen[:1])


def test_the_candidates_move_the_point_along_each_axis_at_the_velocity_limit(rng):
    jacobian = rng.normal(size=(3, 7))
    vmax = np.linspace(1.0, 2.6, 7)
    candidates = escape_candidates(jacobian, vmax, damping=1e-6)
    assert candidates.shape == (20, 7)
    assert np.allclose(np.abs(candidates / vmax).max(axis=1), 1.0)  # the fastest joint at its limit
    moved = candidates[14:] @ jacobian.T  # (6, 3): the point's velocity
    directions = moved / np.linalg.norm(moved, axis=1, keepdims=True)
    assert np.allclose(directions, np.vstack([np.eye(3), -np.eye(3)]), atol=1e-6)


def each(distances):
    """``lookahead_escape``'s batched ``distances_of`` from a function of one configuration."""
    return lambda qs: np.array([distances(q) for q in qs])


def test_the_look_ahead_finds_a_way_out_that_has_no_gradient():
    """Segment 1 is squeezed: its distance is flat in q[1] at 0 (no first-order escape) and
    rises as q[1]^2 once the move is finite; segment 0, the worst, no move changes."""
    def distances(q):
        return np.array([-0.05, 0.02 + 4.0 * q[1] ** 2 - 0.5 * abs(q[0])])

    candidates = np.vstack([np.eye(2), -np.eye(2)])
    lower, upper = np.full(2, -3.0), np.full(2, 3.0)
    u = lookahead_escape(np.zeros(2), candidates, 0.3, lower, upper, each(distances), np.zeros(2))
    assert u is not None and u[0] == 0.0 and abs(u[1]) == 1.0
    # a move that only makes things worse: standing still wins
    def worse(q):
        return np.array([0.1 - abs(q[0]) - abs(q[1]), 0.2])

    assert lookahead_escape(np.zeros(2), candidates, 0.3, lower, upper, each(worse), np.zeros(2)) is None
    # the joint limit clips the move: at the upper limit, only the way down is a way out
    u = lookahead_escape(np.array([0.0, 3.0]), candidates, 0.3, lower, upper,
                         each(lambda q: np.array([1.0, -(q[1] - 3.0)])), np.zeros(2))
    assert np.allclose(u, [0.0, -1.0])


def test_the_look_ahead_counts_the_obstacles_closing_speed():
    """Two segments: moving +1 opens segment 0 and closes segment 1 by half as much. In a still
    world that is worse than standing still (segment 1 ends nearer than either is now); with
    segment 0's obstacle closing at 1 m/s, standing still lets it within -0.1 m, the move
    keeps both at 0.05 m or more: the move wins."""
    def distances(q):
        return np.array([0.2 + q[0], 0.2 - 0.5 * q[0]])

    candidates = np.array([[1.0], [-1.0]])
    lower, upper = np.array([-3.0]), np.array([3.0])
    assert lookahead_escape(np.zeros(1), candidates, 0.3, lower, upper, each(distances), np.zeros(2)) is None
    u = lookahead_escape(np.zeros(1), candidates, 0.3, lower, upper, each(distances), np.array([1.0, 0.0]))
    assert np.allclose(u, [1.0])


def test_point_chains_are_scipys_connected_components(rng):
    """``point_chains`` against scipy: the connected components of ``cKDTree.query_pairs``'
    pairs (|p - q| <= link), on clouds from sparse to dense (a few to dozens of neighbours),
    as one partition, each chain labelled by its least index; a lone point is its own chain."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from mjca.control.avoidance import point_chains

    for count, spread, link in ((1, 0.1, 0.05), (40, 0.5, 0.05), (400, 0.3, 0.05), (900, 0.15, 0.06),
                                (300, 5.0, 0.3)):
        points = rng.normal(scale=spread, size=(count, 3))
        labels = point_chains(points, link)
        pairs = cKDTree(points).query_pairs(link, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(count, count))
        k, expected = connected_components(graph, directed=False)
        assert len(np.unique(labels)) == k
        # the same partition: each chain one component, labelled by its least index
        for c in range(k):
            members = np.flatnonzero(expected == c)
            assert (labels[members] == members.min()).all()
    with pytest.raises(ValueError, match="link must be > 0"):
        point_chains(np.zeros((2, 3)), 0.0)
