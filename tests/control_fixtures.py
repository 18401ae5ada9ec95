"""Scripted inputs for the controller's tests: a home posture, a frame of obstacle points as the
pipeline would hand it, and the dampers' rows recomputed in numpy from the skeleton."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mjca.distance import skeleton_distance

HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])


def scripted_frame(panda, q, points, stamp):
    """A ``FrameResult``-like object of ``points`` (N, 3), base frame, m, seen at q and stamp."""
    skeleton = panda.skeleton_points(q)
    return SimpleNamespace(stamp=stamp, q=q, skeleton=skeleton, obstacles=points,
                           distance=skeleton_distance(points, skeleton, panda.radii),
                           forces=np.zeros((len(skeleton), 3)))


def numpy_damper_rows(panda, ctl, q, t):
    """Per damper point the controller holds: (its row n^T J (nq,), m/rad; its distance aged
    by its segment's approach speed, m; that speed v >= 0, m/s), from the equations."""
    skel, jac = panda.skeleton_points(q), panda.skeleton_jacobians(q)
    out = []
    for o, k in zip(ctl._damper_points, ctl._damper_segments):
        A, B = skel[k], skel[k + 1]
        sigma = np.clip((o - A) @ (B - A) / ((B - A) @ (B - A)), 0, 1)
        P = A + sigma * (B - A)
        n = (P - o) / np.linalg.norm(P - o)
        v = ctl.approach.speeds[k]
        v = max(v, 0.0) if np.isfinite(v) else 0.0
        d = np.linalg.norm(P - o) - panda.radii[k] - v * (t - ctl._frame_stamp)
        out.append((n @ ((1 - sigma) * jac[k] + sigma * jac[k + 1]), d, v))
    return out


def numpy_closing_rows(a, distance, protective, band, gain, opening, tie, weight, opening_weight):
    """``mjca.control.ssm.closing_rows``' law restated in numpy (the oracle of its compiled
    body): with r_j = d_j - min(min d, S_p), a row weight * a_j, bound -weight * gain *
    max(r_j - tie, 0) / (band - tie), for each r_j < band; then opening_weight * a_j, bound
    opening_weight * opening, for each r_j <= tie."""
    a = np.asarray(a, dtype=np.float64)
    if protective is None or len(a) == 0:
        return np.empty((0, a.shape[1] if a.ndim == 2 else 0)), np.empty(0)
    distance = np.asarray(distance, dtype=np.float64)
    r = distance - min(float(distance.min()), float(protective))
    within, tied = r < band, r <= tie
    share = np.maximum(r[within] - tie, 0.0) / (band - tie)
    rows = np.vstack([weight * a[within], opening_weight * a[tied]])
    bounds = np.concatenate([-weight * gain * share, np.full(int(tied.sum()), opening_weight * opening)])
    return rows, bounds


def segment_frame(panda, q):
    """The middle of skeleton segment 1 (joints 1-2) at q, its axis and two normals (one
    horizontal, ``side``; ``up`` the third), unit vectors, base frame: where the pincers' sides
    are put."""
    skeleton = panda.skeleton_points(q)
    mid = 0.5 * (skeleton[1] + skeleton[2])
    axis = (skeleton[2] - skeleton[1]) / np.linalg.norm(skeleton[2] - skeleton[1])
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    return mid, axis, side, np.cross(side, axis)


def lockstep(panda, fast, slow, scene, steps, calls, closed=True):
    """Step two controllers of the same parameters side by side (``fast`` on the compiled
    escape, ``slow`` with ``_fast_escape = False``, the Python sequence) on frames of
    ``scene(panda, t)`` at 30 Hz, 2 ms steps from HOME, q integrated with the slow one's command
    where ``closed``. At every step: the same state, reason and dampers; where no proxsuite
    solve ran (``calls``, a one-element counter of ``EscapeQP._solve_proxsuite``) the same qd
    and slack bit for bit, else qd to 1e-12 (the ulp proxsuite's answer moved with memory
    layout then goes into the command's state: the slow one's is kept in both). Returns the
    count of steps compared bit for bit."""
    q, t, stamp, exact = HOME.copy(), 0.0, None, 0
    for _ in range(steps):
        if stamp is None or t - stamp >= 1.0 / 30.0 - 1e-9:
            stamp = t
            for ctl in (fast, slow):
                ctl.update(scripted_frame(panda, q, scene(panda, t), t), t)
        before = calls[0]
        a, b = fast.step(t, q), slow.step(t, q)
        assert a.state == b.state and a.reason == b.reason and a.dampers == b.dampers
        if calls[0] == before:
            assert np.array_equal(a.qd, b.qd) and a.slack == b.slack
            exact += 1
        else:
            np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-12)
            fast._qd[:], fast._qdd[:], fast._filter._buffer[:] = slow._qd, slow._qdd, slow._filter._buffer
        if closed:
            q = q + 0.002 * b.qd
        t += 0.002
    return exact
