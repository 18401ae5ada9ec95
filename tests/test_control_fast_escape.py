"""The QP step's compiled escape (``_escape_kernels.control_step``'s first and steered solves,
taken by ``Controller._control`` where ``QPEscape._escape`` would return them) against
``_escape``'s own sequence, solved in Python step by step (``_fast_escape = False``), on the
same inputs: obstacles inside the dampers' stop distance with the arm held, then a pincer
closing on the forearm, closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask

from control_fixtures import HOME, scripted_frame


def _blobs(panda, t):
    """Until 0.25 s, blobs beside the forearm and in front of the hand, inside the dampers' stop
    distance (the arm held: a pincer to steer out of); then two blobs closing on the forearm
    from both sides and one swinging in front of the hand (closed loop)."""
    home = panda.skeleton_points(HOME)
    mid = 0.5 * (home[1] + home[2])
    rng = np.random.default_rng(0)
    if t < 0.25:
        centres = [mid + [0.0, 0.28, 0.0], home[3] + [0.25, 0.0, 0.0]]
    else:
        gap = max(0.30 - 0.6 * (t - 0.25), 0.20)
        centres = [mid + [0.0, gap, 0.0], mid + [0.0, -gap, 0.0], home[3] + [0.22 + 0.1 * np.cos(3 * t), 0.0, 0.0]]
    return np.vstack([c + 0.02 * rng.normal(size=(25, 3)) for c in centres])


@pytest.mark.parametrize("settings", [{}, {"ssm_speed_cap": False, "approach_prediction": False}],
                         ids=["defaults", "no-cap-no-prediction"])
def test_compiled_escape_gives_the_python_sequences_commands(panda, settings):
    """The defaults (SSM on: the closing rows join the dampers; the speed cap and the closing
    rows ahead: the kernel's answers go through ``_within_separation``, ``_fast_separation``)
    and without those two (the kernel's answers are the commands)."""
    params = ControlParams(avoidance="qp", **settings)
    fast = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow._fast_escape = False
    kernel = fast._escape_kernels.control_step
    seen = {"first": 0, "steered": 0, "separation": 0}
    separation = fast._fast_separation

    def counted(*args):
        seen["separation"] += 1
        return separation(*args)

    fast._fast_separation = counted

    def spy(*args):
        out = kernel(*args)
        seen["first"] += out[6] not in (-1, -3)  # the first solve answered
        seen["steered"] += out[9] == -2 or out[9] >= 0
        return out

    fast._escape_kernels = type("Spy", (), {"control_step": staticmethod(spy)})
    q, t, stamp = HOME.copy(), 0.0, None
    states = set()
    for _ in range(250):
        if stamp is None or t - stamp >= 1.0 / 30.0 - 1e-9:
            stamp = t
            for ctl in (fast, slow):
                ctl.update(scripted_frame(panda, q, _blobs(panda, t), t), t)
        a, b = fast.step(t, q), slow.step(t, q)
        assert a.state == b.state and a.reason == b.reason and a.dampers == b.dampers
        # bit-identical but where proxsuite solves (its answer moves by an ulp with memory layout)
        np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-12)
        assert abs(a.slack - b.slack) <= 1e-12
        assert np.isfinite(a.qd).all()
        states.add(a.state)
        if t >= 0.25:
            q = q + 0.002 * b.qd
        t += 0.002
    assert seen["first"] > 100 and seen["steered"] > 0  # both compiled answers were taken
    assert (seen["separation"] > 50) == (not settings)  # and went through _within_separation
    assert "avoid" in states
