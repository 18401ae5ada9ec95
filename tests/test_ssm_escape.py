"""Issue 17's "no violation" in the QP escape (mjca.control.ssm.closing_rows): below S_p the
escape closes on no obstacle, even where the dampers trade one side of a pincer for the other."""

from __future__ import annotations

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.ssm import closing_rows
from mjca.distance import skeleton_distance

from control_fixtures import HOME, scripted_frame as _frame


def test_closing_rows_by_hand():
    """d = (0.10, 0.105, 0.14, 0.30), S_p 0.2, tie 0.02, band 0.07, gain 1, opening 0.01:
    d_0 = 0.10; r = (0, 0.005, 0.04, 0.20): rows for the first three, bounds 0, 0 and
    -(0.04 - 0.02) / 0.05 = -0.4 m/s, then the opening rows of the two tied ones; weighted."""
    a = np.arange(8.0).reshape(4, 2)
    rows, bounds = closing_rows(a, np.array([0.10, 0.105, 0.14, 0.30]), 0.2, 0.07, 1.0, 0.01, 0.02,
                                weight=100.0, opening_weight=10.0)
    np.testing.assert_allclose(rows, np.vstack([100 * a[:3], 10 * a[:2]]))
    np.testing.assert_allclose(bounds, [0.0, 0.0, -40.0, 0.1, 0.1], atol=1e-12)
    # above S_p the floor is S_p: d_0 = 0.2, only the 0.30 point is farther than the band
    rows, bounds = closing_rows(a, np.array([0.25, 0.26, 0.30, 0.40]), 0.2, 0.07, 1.0, 0.01, 0.02)
    assert len(rows) == 2 and bounds == pytest.approx(100 * -np.array([0.03, 0.04]) / 0.05)
    assert closing_rows(a, np.ones(4), None, 0.07, 1.0)[0].shape == (0, 2)  # ssm off: none


def test_a_pincer_below_s_p_is_never_closed_on(panda):
    """A small object 4 cm from the forearm's envelope on one side, a board of points 6 cm on
    the other, still (frames at 30 Hz, q integrated exactly): both dampers ask the forearm to
    recede, which no velocity meets. Below S_p no command may move the closest robot point
    toward the obstacles faster than 0.01 m/s (the clearance's rate along the command, by
    finite differences of the brute-force distance); without closing_rows the dampers' slack
    closed on one side at 0.5 m/s."""
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams())
    skeleton = panda.skeleton_points(q)
    mid = 0.5 * (skeleton[1] + skeleton[2])
    axis = (skeleton[2] - skeleton[1]) / np.linalg.norm(skeleton[2] - skeleton[1])
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    r = panda.radii[1]
    grid = np.array([(u, v) for u in np.linspace(-0.15, 0.15, 7) for v in np.linspace(-0.15, 0.15, 7)])
    board = mid - (r + 0.06) * side + grid[:, :1] * axis + grid[:, 1:] * up
    points = np.vstack([mid + (r + 0.04) * side, board])

    def clearance(qq):
        return skeleton_distance(points, panda.skeleton_points(qq), panda.radii).distance

    dt, delta, checked, worst = 0.002, 1e-6, 0, -np.inf
    for i in range(200):
        t = i * dt
        if i % 16 == 0:
            ctl.update(_frame(panda, q, points, t), t)
        cmd = ctl.step(t, q)
        assert cmd.state == "avoid" and np.isfinite(cmd.qd).all()
        c = clearance(q)
        closing = -(clearance(q + cmd.qd * delta) - c) / delta
        if cmd.protective_separation is not None and c < cmd.protective_separation:
            worst = max(worst, closing)
            checked += 1
        q = q + cmd.qd * dt
    assert checked > 150
    assert worst <= 0.01
    assert clearance(q) >= 0.04 - 1e-3  # and it still does not sink in
