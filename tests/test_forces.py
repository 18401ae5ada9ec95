"""Tests of mjca.forces (SPEC 5-6) against hand computations and brute-force oracles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mjca.forces import joint_forces, merge_forces, repulsion_magnitude, split_force

V_MAX, RHO, ALPHA = 60.0, 0.30, 6.0


def v_oracle(d, v_max=V_MAX, rho=RHO, alpha=ALPHA):
    """Eq. (6) written out with math.exp, one scalar at a time."""
    if d >= rho:
        return 0.0
    return v_max / (1.0 + math.exp((2.0 * d / rho - 1.0) * alpha))


# --------------------------------------------------------------------------- eq. (6)


def test_magnitude_at_zero_is_hand_value():
    expected = 60.0 / (1.0 + math.exp(-6.0))  # = 59.8517...
    assert repulsion_magnitude(0.0) == pytest.approx(expected, rel=1e-15)
    assert repulsion_magnitude(0.0) / V_MAX == pytest.approx(0.9975, abs=1e-4)


def test_magnitude_at_half_rho_is_half_vmax():
    assert repulsion_magnitude(RHO / 2) == V_MAX / 2
    assert repulsion_magnitude(0.1, v_max=10.0, rho=0.2, alpha=3.0) == 5.0


def test_magnitude_just_below_rho():
    v = repulsion_magnitude(np.nextafter(RHO, 0.0))
    assert v == pytest.approx(60.0 / (1.0 + math.exp(6.0)), rel=1e-12)
    assert v / V_MAX == pytest.approx(0.0025, abs=1e-4)
    assert v > 0.0


def test_magnitude_zero_at_and_beyond_rho():
    d = np.array([RHO, RHO + 1e-12, 0.31, 1.0, 1e6, np.inf])
    assert np.array_equal(repulsion_magnitude(d), np.zeros_like(d))


def test_magnitude_monotone_decreasing_on_grid():
    d = np.linspace(-0.2, RHO, 2001, endpoint=False)
    v = repulsion_magnitude(d)
    assert v.shape == d.shape
    assert np.all(np.diff(v) < 0.0)
    assert np.allclose(v, [v_oracle(x) for x in d], rtol=1e-13, atol=0)


def test_magnitude_negative_distance_inside_envelope():
    v0 = repulsion_magnitude(0.0)
    for d in (-0.01, -0.1, -1.0):
        v = repulsion_magnitude(d)
        assert v0 < v <= V_MAX
        assert v == pytest.approx(v_oracle(d), rel=1e-14)
    assert repulsion_magnitude(-np.inf) == V_MAX


def test_magnitude_scalar_returns_float_and_array_keeps_shape():
    assert isinstance(repulsion_magnitude(0.1), float)
    assert repulsion_magnitude(np.zeros((2, 3))).shape == (2, 3)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"rho": 0.0}, "rho"),
        ({"rho": -0.3}, "rho"),
        ({"rho": float("nan")}, "rho"),
        ({"v_max": -1.0}, "v_max"),
        ({"v_max": float("inf")}, "v_max"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": -2.0}, "alpha"),
        ({"alpha": float("inf")}, "alpha"),
    ],
)
def test_magnitude_bad_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        repulsion_magnitude(0.1, **kwargs)


def test_magnitude_nan_distance():
    with pytest.raises(ValueError, match="d must"):
        repulsion_magnitude(np.array([0.1, np.nan]))


# --------------------------------------------------------------------------- eq. (7)


def test_split_shares_sum_to_force_and_end_cases():
    f = np.array([1.0, -2.0, 3.0])
    fa, fb = split_force(f, 0.0)
    assert np.array_equal(fa, f) and np.array_equal(fb, np.zeros(3))
    fa, fb = split_force(f, 1.0)
    assert np.array_equal(fa, np.zeros(3)) and np.array_equal(fb, f)
    fa, fb = split_force(f, 0.5)
    assert np.array_equal(fa, f / 2) and np.array_equal(fb, f / 2)
    rng = np.random.default_rng(0)
    forces = rng.normal(size=(50, 3))
    sig = rng.uniform(size=50)
    fa, fb = split_force(forces, sig)
    assert np.allclose(fa + fb, forces, atol=1e-15)


def test_split_shares_match_geometric_lengths():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=3), rng.normal(size=3)
    length = np.linalg.norm(b - a)
    f = rng.normal(size=3)
    for t in (0.0, 0.13, 0.5, 0.77, 1.0):
        p = a + t * (b - a)
        fa, fb = split_force(f, t)
        assert np.allclose(fa, np.linalg.norm(p - b) / length * f, atol=1e-12)
        assert np.allclose(fb, np.linalg.norm(a - p) / length * f, atol=1e-12)


def test_split_rejects_sigma_out_of_range():
    with pytest.raises(ValueError, match="sigma"):
        split_force(np.ones(3), 1.5)
    with pytest.raises(ValueError, match="force"):
        split_force(np.ones(2), 0.5)


# --------------------------------------------------------------------------- eq. (8)


def test_merge_magnitude_is_max_and_direction_is_sum():
    rng = np.random.default_rng(2)
    f1 = rng.normal(size=(100, 3))
    f2 = rng.normal(size=(100, 3)) * 3.0
    out, sq = merge_forces(f1, f2)
    assert not sq.any()
    n1, n2 = np.linalg.norm(f1, axis=1), np.linalg.norm(f2, axis=1)
    assert np.allclose(np.linalg.norm(out, axis=1), np.maximum(n1, n2), rtol=1e-13)
    s = f1 + f2
    cos = np.einsum("ij,ij->i", out, s) / (np.linalg.norm(out, axis=1) * np.linalg.norm(s, axis=1))
    assert np.allclose(cos, 1.0, atol=1e-13)
    # One pair by hand: F1 = (3, 0, 0), F2 = (0, 4, 0): direction (3, 4)/5, magnitude 4.
    out, sq = merge_forces([3.0, 0.0, 0.0], [0.0, 4.0, 0.0])
    assert np.allclose(out, [2.4, 3.2, 0.0], atol=1e-15) and not sq


def test_merge_keeps_single_contribution():
    f = np.array([0.3, -0.1, 2.0])
    out, sq = merge_forces(f, np.zeros(3))
    assert np.array_equal(out, f) and not sq
    out, sq = merge_forces(np.zeros(3), f)
    assert np.array_equal(out, f) and not sq
    out, sq = merge_forces(np.zeros(3), np.zeros(3))
    assert np.array_equal(out, np.zeros(3)) and not sq


def test_merge_continuous_as_one_contribution_fades():
    f2 = np.array([0.0, 2.0, 0.0])
    g = np.array([1.5, -0.5, 0.7])
    scales = np.linspace(1.0, 0.0, 10001)
    out, sq = merge_forces(scales[:, None] * g, np.broadcast_to(f2, (scales.size, 3)))
    assert not sq.any()
    assert np.array_equal(out[-1], f2)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    # Lipschitz in the scale: no jump anywhere, in particular not at the last step to zero.
    assert steps.max() < 10 * (scales[0] - scales[1]) * np.linalg.norm(g)
    assert np.linalg.norm(out[-2] - f2) < 1e-3


def test_merge_cancelling_takes_larger_and_flags():
    out, sq = merge_forces([1.0, 0.0, 0.0], [-3.0, 0.0, 0.0])
    # |F1 + F2| = 2 is no cancellation: general rule, direction -x, magnitude 3.
    assert np.allclose(out, [-3.0, 0.0, 0.0]) and not sq
    f1 = np.array([1.0, 0.0, 0.0])
    f2 = np.array([-1.0 - 5e-10, 0.0, 0.0])  # |F1 + F2| = 5e-10 < 1e-9, |F2| larger
    out, sq = merge_forces(f1, f2)
    assert bool(sq) and np.array_equal(out, f2)
    out, sq = merge_forces(f2, f1)
    assert bool(sq) and np.array_equal(out, f2)


def test_merge_tie_goes_to_segment_before():
    f1 = np.array([0.0, 2.0, -1.0])
    out, sq = merge_forces(f1, -f1)
    assert bool(sq) and np.array_equal(out, f1)
    out, sq = merge_forces(-f1, f1)
    assert bool(sq) and np.array_equal(out, -f1)
    assert np.isfinite(out).all()


# --------------------------------------------------------------------------- brute force


def brute_force(points, joints, radii, v_max, rho, alpha, mode):
    """Independent per-point loop implementation of SPEC 6."""
    n = len(radii)
    seg = np.zeros((n, 2, 3))
    for k in range(n):
        a, b = joints[k], joints[k + 1]
        ab = b - a
        l2 = float(ab @ ab)
        s_a = np.zeros(3)
        s_b = np.zeros(3)
        best = None  # (d_e, sigma, v, u)
        for o in points:
            t = 0.0 if l2 == 0.0 else min(1.0, max(0.0, float((o - a) @ ab) / l2))
            p = a + t * ab
            dist = math.sqrt(float((p - o) @ (p - o)))
            de = dist - radii[k]
            if not de < rho:
                continue
            vv = v_oracle(de, v_max, rho, alpha)
            u = (p - o) / dist if dist > 0 else np.zeros(3)
            s_a += (1 - t) * vv * u
            s_b += t * vv * u
            if best is None or de < best[0]:
                best = (de, t, vv, u)
        if best is None:
            continue
        _, t, vv, u = best
        if mode == "nearest":
            s_a = s_b = u
        for j, mag, vec in ((0, (1 - t) * vv, s_a), (1, t * vv, s_b)):
            nrm = np.linalg.norm(vec)
            if nrm >= 1e-12:
                seg[k, j] = mag * vec / nrm
    forces = np.zeros((n + 1, 3))
    squeezed = np.zeros(n + 1, dtype=bool)
    forces[0] = seg[0, 0]
    forces[n] = seg[n - 1, 1]
    for j in range(1, n):
        f1, f2 = seg[j - 1, 1], seg[j, 0]
        m1, m2 = np.linalg.norm(f1), np.linalg.norm(f2)
        if m1 == 0:
            forces[j] = f2
        elif m2 == 0:
            forces[j] = f1
        else:
            s = f1 + f2
            ns = np.linalg.norm(s)
            if ns < 1e-9:
                forces[j] = f1 if m1 >= m2 else f2
                squeezed[j] = True
            else:
                forces[j] = s / ns * max(m1, m2)
    return forces, squeezed, seg


def random_scene(rng, n_points):
    joints = np.cumsum(rng.normal(scale=0.3, size=(4, 3)), axis=0)
    radii = rng.uniform(0.02, 0.1, size=3)
    k = rng.integers(0, 3, size=n_points)
    t = rng.uniform(-0.2, 1.2, size=n_points)
    base = joints[k] + t[:, None] * (joints[k + 1] - joints[k])
    points = base + rng.normal(scale=0.15, size=(n_points, 3))
    return points, joints, radii


@pytest.mark.parametrize("mode", ["all", "nearest"])
@pytest.mark.parametrize("seed", range(6))
def test_joint_forces_matches_brute_force(mode, seed):
    rng = np.random.default_rng(100 + seed)
    points, joints, radii = random_scene(rng, 150)
    params = dict(v_max=rng.uniform(10, 100), rho=rng.uniform(0.1, 0.4), alpha=rng.uniform(2, 10))
    res = joint_forces(points, joints, radii, mode=mode, **params)
    forces, squeezed, seg = brute_force(points, joints, radii, mode=mode, **params)
    assert np.abs(forces).max() > 1.0  # the scene is not trivially empty
    np.testing.assert_allclose(res.segment_forces, seg, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.forces, forces, rtol=0, atol=1e-9)
    assert np.array_equal(res.squeezed, squeezed)
    assert res.forces.shape == (4, 3) and res.squeezed.shape == (4,)
    # Diagnostics against a direct count.
    for k in range(3):
        a, b = joints[k], joints[k + 1]
        t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        de = np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1) - radii[k]
        assert res.dangerous_counts[k] == np.count_nonzero(de < params["rho"])
        assert res.nearest_distance[k] == pytest.approx(de.min() if de.min() < params["rho"] else np.inf)


def test_joint_forces_tiled_cloud_unchanged_random_scene():
    rng = np.random.default_rng(7)
    points, joints, radii = random_scene(rng, 80)
    for mode in ("all", "nearest"):
        one = joint_forces(points, joints, radii, mode=mode)
        ten = joint_forces(np.tile(points, (10, 1)), joints, radii, mode=mode)
        np.testing.assert_allclose(ten.forces, one.forces, rtol=0, atol=1e-10)
        assert np.array_equal(ten.dangerous_counts, 10 * one.dangerous_counts)


# --------------------------------------------------------------------------- hand cases

SEG = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])


@pytest.mark.parametrize("mode", ["all", "nearest"])
def test_single_point_at_segment_middle(mode):
    res = joint_forces(np.array([[0.5, 0.1, 0.0]]), SEG, np.array([0.05]), mode=mode)
    v = 60.0 / (1.0 + math.exp((2 * 0.05 / 0.3 - 1) * 6))  # d_e = 0.1 - 0.05 = 0.05
    expected = np.array([[0.0, -0.5 * v, 0.0], [0.0, -0.5 * v, 0.0]])
    np.testing.assert_allclose(res.forces, expected, atol=1e-12)
    assert res.nearest_distance[0] == pytest.approx(0.05)
    assert res.dangerous_counts[0] == 1 and res.nearest_index[0] == 0
    assert not res.squeezed.any()


def test_force_points_from_obstacle_to_robot():
    rng = np.random.default_rng(3)
    joints = np.array([[0.0, 0.0, 0.0], [0.4, 0.1, 0.3], [0.7, -0.2, 0.5]])
    radii = np.array([0.05, 0.04])
    checked = 0
    for _ in range(40):
        o = rng.uniform(-0.3, 1.0, size=3)
        res = joint_forces(o[None, :], joints, radii)
        for k in range(2):
            a, b = joints[k], joints[k + 1]
            t = np.clip((o - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            p = a + t * (b - a)
            for j in range(2):
                f = res.segment_forces[k, j]
                if np.linalg.norm(f) > 0:
                    cos = f @ (p - o) / (np.linalg.norm(f) * np.linalg.norm(p - o))
                    assert cos == pytest.approx(1.0, abs=1e-12)
                    checked += 1
    assert checked > 10


def test_point_beyond_rho_gives_zero():
    radii = np.array([0.125])
    # d_e = 0.375 - 0.125 = 0.25 = rho exactly (all exact in binary): not dangerous.
    for y in (0.375, 0.5, 3.0):
        res = joint_forces(np.array([[0.5, y, 0.0]]), SEG, radii, rho=0.25)
        assert np.array_equal(res.forces, np.zeros((2, 3)))
        assert res.dangerous_counts[0] == 0 and res.nearest_distance[0] == np.inf
        assert res.nearest_index[0] == -1


def test_empty_cloud_gives_zeros():
    joints = np.array([[0.0, 0, 0], [0, 0, 0.3], [0.3, 0, 0.6]])
    for mode in ("all", "nearest"):
        res = joint_forces(np.empty((0, 3)), joints, np.array([0.05, 0.05]), mode=mode)
        assert np.array_equal(res.forces, np.zeros((3, 3)))
        assert not res.squeezed.any()
        assert np.array_equal(res.dangerous_counts, [0, 0])
        assert np.all(np.isinf(res.nearest_distance))


def test_point_on_axis_is_finite():
    on_axis = np.array([[0.25, 0.0, 0.0]])
    for mode in ("all", "nearest"):
        res = joint_forces(on_axis, SEG, np.array([0.05]), mode=mode)
        assert np.isfinite(res.forces).all()
        # Documented fallback: no direction, so zero force; it still is O_min.
        assert np.array_equal(res.forces, np.zeros((2, 3)))
        assert res.nearest_distance[0] == -0.05 and res.dangerous_counts[0] == 1
    # With a second point, "all" takes its direction but the on-axis point's magnitude.
    two = np.array([[0.25, 0.0, 0.0], [0.25, 0.0, 0.2]])
    res = joint_forces(two, SEG, np.array([0.05]), mode="all")
    v = v_oracle(-0.05)
    np.testing.assert_allclose(res.forces, [[0, 0, -0.75 * v], [0, 0, -0.25 * v]], atol=1e-12)


def test_squeezed_shared_joint_is_flagged_and_takes_segment_before():
    # Point-symmetric about J1 = (1, 0, 0): the two contributions at J1 cancel exactly.
    joints = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    points = np.array([[0.75, 0.125, 0.0], [1.25, -0.125, 0.0]])
    res = joint_forces(points, joints, np.array([0.05, 0.05]))
    f1, f2 = res.segment_forces[0, 1], res.segment_forces[1, 0]
    assert np.linalg.norm(f1) > 1.0
    assert np.linalg.norm(f1 + f2) < 1e-9
    assert res.squeezed.tolist() == [False, True, False]
    assert np.array_equal(res.forces[1], f1)
    assert np.isfinite(res.forces).all()


# --------------------------------------------------------------------------- Fig. 6


def fig6_scene():
    """A segment along x; obstacle A near at +y (3 points), obstacle B farther, many points,
    on the -y side and raised in +z (so not exactly opposite)."""
    a_pts = np.array([[0.5, 0.12, 0.0], [0.5, 0.125, 0.005], [0.52, 0.13, -0.005]])
    gx, gz = np.meshgrid(np.linspace(0.4, 0.6, 8), np.linspace(0.08, 0.12, 6))
    b_pts = np.column_stack([gx.ravel(), np.full(gx.size, -0.16), gz.ravel()])
    return np.vstack([a_pts, b_pts]), a_pts, b_pts


def unit(x):
    return x / np.linalg.norm(x)


def test_fig6_all_points_direction_differs_from_nearest():
    points, a_pts, b_pts = fig6_scene()
    radii = np.array([0.05])
    nearest = joint_forces(points, SEG, radii, mode="nearest")
    allpts = joint_forces(points, SEG, radii, mode="all")
    assert nearest.dangerous_counts[0] == allpts.dangerous_counts[0] == len(points)
    assert nearest.nearest_index[0] == 0  # O_min is in obstacle A
    # Nearest only: purely away from A's nearest point, i.e. -y, straight towards B's side.
    for j in range(2):
        np.testing.assert_allclose(unit(nearest.forces[j]), [0.0, -1.0, 0.0], atol=1e-12)
    # All points: the direction of the hand-summed split forces of every point.
    s = np.zeros((2, 3))
    for o in points:
        t = o[0]  # sigma on the x axis from 0 to 1
        p = np.array([t, 0.0, 0.0])
        d = np.linalg.norm(p - o)
        w = v_oracle(d - 0.05) * (p - o) / d
        s[0] += (1 - t) * w
        s[1] += t * w
    away_from_b = unit(np.array([0.0, 0.16, -0.1]))
    for j in range(2):
        np.testing.assert_allclose(unit(allpts.forces[j]), unit(s[j]), atol=1e-12)
        # Many B points pull the direction off the pure -y: it now pushes away from B too.
        assert unit(allpts.forces[j]) @ away_from_b > unit(nearest.forces[j]) @ away_from_b + 0.1
        assert unit(allpts.forces[j])[2] < -0.1  # pushed down, away from raised obstacle B
    # Magnitudes set by O_min alone, identical in both modes.
    v_min = v_oracle(0.12 - 0.05)
    np.testing.assert_allclose(allpts.magnitudes, [0.5 * v_min, 0.5 * v_min], rtol=1e-12)
    np.testing.assert_allclose(nearest.magnitudes, allpts.magnitudes, rtol=1e-12)


def test_fig6_repeating_points_changes_nothing():
    points, _, _ = fig6_scene()
    radii = np.array([0.05])
    for mode in ("all", "nearest"):
        base = joint_forces(points, SEG, radii, mode=mode)
        for dense in (np.repeat(points, 10, axis=0), np.tile(points, (10, 1))):
            res = joint_forces(dense, SEG, radii, mode=mode)
            np.testing.assert_allclose(res.forces, base.forces, rtol=0, atol=1e-12)
            np.testing.assert_allclose(res.magnitudes, base.magnitudes, rtol=1e-12)
    # Repeating only obstacle B's points makes it dominate more, but the magnitude is fixed.
    _, a_pts, b_pts = fig6_scene()
    dense_b = np.vstack([a_pts, np.repeat(b_pts, 10, axis=0)])
    res = joint_forces(dense_b, SEG, radii)
    base = joint_forces(points, SEG, radii)
    np.testing.assert_allclose(res.magnitudes, base.magnitudes, rtol=1e-12)


# --------------------------------------------------------------------------- properties

coords = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    points=hnp.arrays(np.float64, st.tuples(st.integers(0, 30), st.just(3)), elements=coords),
    joints=hnp.arrays(np.float64, st.tuples(st.integers(2, 5), st.just(3)), elements=coords),
    radius=st.floats(0.0, 0.2),
    v_max=st.floats(0.0, 200.0),
    rho=st.floats(0.01, 1.0),
    alpha=st.floats(0.1, 20.0),
    mode=st.sampled_from(["all", "nearest"]),
)
def test_forces_finite_and_bounded(points, joints, radius, v_max, rho, alpha, mode):
    radii = np.full(joints.shape[0] - 1, radius)
    # Put some points exactly on the skeleton to exercise the on-axis fallback.
    points = np.vstack([points, joints[:1], 0.5 * (joints[:1] + joints[1:2])])
    res = joint_forces(points, joints, radii, v_max=v_max, rho=rho, alpha=alpha, mode=mode)
    assert res.forces.shape == (joints.shape[0], 3)
    assert np.isfinite(res.forces).all() and np.isfinite(res.segment_forces).all()
    assert np.all(res.magnitudes <= v_max * (1 + 1e-12))
    assert not res.squeezed[[0, -1]].any()


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((np.zeros((4, 2)), SEG, [0.05]), {}, "points_base"),
        ((np.array([[0.0, np.nan, 0.0]]), SEG, [0.05]), {}, "points_base"),
        ((np.zeros((1, 3)), np.zeros((1, 3)), []), {}, "skeleton_points"),
        ((np.zeros((1, 3)), np.zeros((2, 2)), [0.05]), {}, "skeleton_points"),
        ((np.zeros((1, 3)), SEG, [0.05, 0.05]), {}, "radii"),
        ((np.zeros((1, 3)), SEG, [-0.05]), {}, "radii"),
        ((np.zeros((1, 3)), SEG, [0.05]), {"rho": 0.0}, "rho"),
        ((np.zeros((1, 3)), SEG, [0.05]), {"rho": -1.0}, "rho"),
        ((np.zeros((1, 3)), SEG, [0.05]), {"v_max": -5.0}, "v_max"),
        ((np.zeros((1, 3)), SEG, [0.05]), {"alpha": 0.0}, "alpha"),
        ((np.zeros((1, 3)), SEG, [0.05]), {"mode": "closest"}, "mode.*closest"),
    ],
)
def test_joint_forces_bad_input(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        joint_forces(*args, **kwargs)


def test_result_is_read_only():
    res = joint_forces(np.array([[0.5, 0.1, 0.0]]), SEG, np.array([0.05]))
    with pytest.raises(ValueError):
        res.forces[0, 0] = 1.0
    with pytest.raises(AttributeError):
        res.mode = "nearest"  # frozen dataclass
