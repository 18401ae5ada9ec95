"""The generated family's draws (benchmarks/scenario_family.py): none aims where no escape can
clear (an immovable part of the arm), and redrawing one leaves the others as they were."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import scenario_family as family  # noqa: E402
import scenario_paths as paths  # noqa: E402


def test_the_fixed_clearance_is_the_distance_to_the_shoulder_sphere():
    """Hand-worked: the Panda's only immovable skeleton point is the shoulder J_0 (on the first
    two joints' axes), a sphere of the upper arm's radius; a sphere obstacle's clearance to it
    is |c - J_0| - r - R_0."""
    q = np.array(paths.HOME)
    joints = paths.r.skeleton_points(q)
    radius = float(paths.r.radii[0])
    centre = joints[0] + np.array([0.0, -0.3, 0.1])
    got = family.fixed_clearance("sphere", {"radius": 0.05}, centre, q)
    assert got == pytest.approx(math.hypot(0.3, 0.1) - 0.05 - radius, abs=1e-6)
    # the arm moves every other skeleton point: one far from the shoulder counts nothing
    assert family.fixed_clearance("sphere", {"radius": 0.05}, joints[-1], q) > 0.3


def test_a_draw_at_the_shoulder_is_drawn_again():
    """Seed 0's index 2 (family0_02 before: a sphere onto the upper arm beside the shoulder,
    14 mm at best) is redrawn, and seed 0's index 3 is the first draw of its own stream,
    unchanged."""
    redrawn = family.draw(2, 0)
    assert redrawn["redrawn"] >= 1
    kept = family.draw(3, 0)
    assert kept["redrawn"] == 0 and kept["segment"] == "hand" and kept["posture"] == "A"
    assert abs(kept["speed_mps"] - 0.69) < 0.005  # as listed in benchmarks/RESULTS.md
