import numpy as np
import pytest
import trimesh

import mjca
from mjca.distance import project_onto_segments
from mjca.sim.render import robot_meshes_base


def oracle_mesh_clearance(robot, q, points):
    """(N,) m: each point's signed distance to the nearest posed collision mesh, by trimesh."""
    mesh = np.full(len(points), np.inf)
    for part in robot_meshes_base(robot, q):
        closest, dist, _ = trimesh.proximity.closest_point(part, points)
        inside = part.contains(points)
        mesh = np.minimum(mesh, np.where(inside, -dist, dist))
    return mesh


def oracle_clearance(robot, q, points, capsules=True, mesh=None):
    """Each point's distance to the nearest envelope (capsule surface, with ``capsules``, or
    posed mesh), by trimesh; ``mesh``: the meshes' part, when already computed."""
    proj = project_onto_segments(points, robot.skeleton_points(q), robot.radii)
    capsule = proj.envelope_distance.min(axis=1) if capsules else np.full(len(points), np.inf)
    if mesh is None:
        mesh = oracle_mesh_clearance(robot, q, points)
    return np.minimum(capsule, mesh)


@pytest.fixture(scope="module")
def home_cloud(panda):
    """3000 points about the Panda at home and their trimesh mesh clearance: the slow part of
    the oracle, shared by both envelopes' tests."""
    q = panda.home
    center = panda.skeleton_points(q).mean(axis=0)
    points = center + np.random.default_rng(12345).uniform(-0.6, 0.6, (3000, 3))
    return points, oracle_mesh_clearance(panda, q, points)


def test_points_on_the_collision_meshes_are_removed(panda, rng):
    sf = mjca.SelfFilter(panda)
    for _ in range(5):
        q = rng.uniform(panda.lower, panda.upper)
        surface = np.vstack([trimesh.sample.sample_surface(m, 200, seed=1)[0] for m in robot_meshes_base(panda, q)])
        kept, keep = sf(surface, q)
        assert len(kept) == 0 and not keep.any()


@pytest.mark.parametrize("capsules", [False, True])
def test_removal_matches_an_independent_oracle(panda, home_cloud, capsules):
    """Meshes only (the default, SPEC 10.2): removed iff within the padding of a collision mesh;
    with the capsules (the paper's SPEC 3) also within R_k + padding of the skeleton."""
    q = panda.home
    points, mesh = home_cloud
    clearance = oracle_clearance(panda, q, points, capsules, mesh=mesh)
    kept, keep = mjca.remove_robot(points, panda, q, capsules=capsules)
    pad = panda.padding
    clear = np.abs(clearance - pad) > 1e-4  # leave out float32 ties at the boundary
    np.testing.assert_array_equal(keep[clear], clearance[clear] > pad)
    assert (clearance > pad + 0.1).sum() > 1000 and (clearance <= pad).sum() > 50
    np.testing.assert_array_equal(kept, points[keep])


def test_far_points_are_kept_at_random_configurations(panda, rng):
    for _ in range(3):
        q = rng.uniform(panda.lower, panda.upper)
        points = rng.uniform(-1.2, 1.2, (1000, 3)) + [0, 0, 0.5]
        far = oracle_clearance(panda, q, points) >= panda.padding + 0.10
        _, keep = mjca.remove_robot(points[far], panda, q)
        assert keep.all()


def test_padding_argument(panda):
    q = panda.home
    skeleton = panda.skeleton_points(q)
    # a point 5 cm out from the upper arm's capsule, away from any mesh
    a, b = skeleton[0], skeleton[1]
    mid = 0.5 * (a + b)
    side = np.cross(b - a, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    point = (mid + side * (panda.radii[0] + 0.05))[None]
    assert mjca.remove_robot(point, panda, q, padding=0.03, capsules=True)[1].all()
    assert not mjca.remove_robot(point, panda, q, padding=0.06, capsules=True)[1].any()
    assert mjca.remove_robot(point, panda, q, padding=0.06)[1].all()  # meshes only: far from them
    with pytest.raises(ValueError, match="padding"):
        mjca.SelfFilter(panda, padding=-1)
