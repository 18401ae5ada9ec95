"""The simulator's mesh clearance never reads an edge hit of Open3D's sign ray as a contact."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from mjca.selffilter import envelope_parts
from mjca.selffilter import signed_distance

# A probe of seeded scenario family0_01 (benchmarks/scenario_family.py, seed 0) at t = 2.276 s,
# in panda_link5's frame: one ray through a triangle edge read it 0.201 m *inside* the mesh.
FLIPPED_PROBE_LINK5 = np.array([-0.19149963, -0.15306683, -0.12970044])


def test_a_probe_outside_the_bounding_sphere_is_outside(panda):
    part = next(p for p in envelope_parts(panda) if p.link == "panda_link5")
    # the oracle: farther from the part's bounding-sphere centre than its radius, so outside
    assert np.linalg.norm(FLIPPED_PROBE_LINK5 - part.center_link) > part.radius
    unsigned = part.scene.compute_distance(o3d.core.Tensor(FLIPPED_PROBE_LINK5[None].astype(np.float32))).numpy()
    signed = signed_distance(part.scene, FLIPPED_PROBE_LINK5[None])
    assert signed[0] > 0
    np.testing.assert_allclose(signed, unsigned, rtol=0, atol=1e-7)


def test_signed_distance_keeps_inside_points_inside(panda, rng):
    for part in envelope_parts(panda)[:4]:
        # points well outside (beyond the bounding sphere) and points near the part's centre
        directions = rng.normal(size=(200, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        outside = part.center_link + directions * part.radius * rng.uniform(1.05, 2.0, size=(200, 1))
        signed = signed_distance(part.scene, outside)
        assert (signed > 0).all()
        # a point inside the mesh: the mesh vertices' centroid pushed toward a vertex is not
        # guaranteed inside, so take points Open3D's five-ray vote calls inside and check the
        # one-call helper agrees with it everywhere
        probe = part.center_link + directions * part.radius * rng.uniform(0.0, 1.0, size=(200, 1))
        voted = part.scene.compute_signed_distance(o3d.core.Tensor(probe.astype(np.float32)), nsamples=5).numpy()
        np.testing.assert_array_equal(np.sign(signed_distance(part.scene, probe)), np.sign(voted))
