"""JointStateBuffer (mjca.io.sync) against a brute-force oracle over all the states given."""

from __future__ import annotations

import numpy as np
import pytest

from mjca.io.sync import JointStateBuffer

AGE = 50_000_000  # ns


def oracle(stamps, qs, vs, t, age=AGE):
    """The state at t by hand: the first state at exactly t, else linear between the newest state
    before t and the oldest after it, both within ``age``; None otherwise."""
    stamps = list(stamps)
    exact = [k for k, s in enumerate(stamps) if s == t]
    if exact:
        k = exact[0]
        return qs[k], vs[k]
    before = [k for k, s in enumerate(stamps) if s < t]
    after = [k for k, s in enumerate(stamps) if s > t]
    if not before or not after:
        return None
    # of states with equal stamps: the one given last before t, the one given first after it
    s0 = max(stamps[k] for k in before)
    s1 = min(stamps[k] for k in after)
    k0 = [k for k in before if stamps[k] == s0][-1]
    k1 = [k for k in after if stamps[k] == s1][0]
    if t - stamps[k0] > age or stamps[k1] - t > age:
        return None
    w = (t - stamps[k0]) / (stamps[k1] - stamps[k0])
    q = (1 - w) * qs[k0] + w * qs[k1]
    v = None if vs[k0] is None or vs[k1] is None else (1 - w) * vs[k0] + w * vs[k1]
    return q, v


def test_interpolation_matches_the_oracle_with_states_out_of_order():
    rng = np.random.default_rng(3)
    base = np.arange(60) * 10_000_000 + int(1.7e18)
    stamps = base + rng.integers(-3_000_000, 3_000_000, size=base.shape)
    stamps[20:24] = stamps[20:24][::-1]  # a few late arrivals
    stamps[40] = stamps[39]  # a repeated stamp
    qs = rng.uniform(-2.0, 2.0, size=(len(stamps), 7))
    vs = [rng.uniform(-1, 1, 7) if k % 7 else None for k in range(len(stamps))]
    buffer = JointStateBuffer(AGE, window_ns=10**12)
    for s, q, v in zip(stamps, qs, vs):
        buffer.add(int(s), q, v)
    queries = list(rng.integers(stamps.min() - 80_000_000, stamps.max() + 80_000_000, size=400)) + list(stamps)
    for t in queries:
        got, want = buffer.at(int(t)), oracle(stamps, qs, vs, int(t))
        if want is None:
            assert got is None, t
            continue
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12)
        if want[1] is None:
            assert got[1] is None
        else:
            np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12)


def test_a_gap_wider_than_the_age_is_no_state():
    buffer = JointStateBuffer(AGE, window_ns=10**12)
    buffer.add(0, np.zeros(2))
    buffer.add(120_000_000, np.ones(2))
    assert buffer.at(60_000_000) is None  # 60 ms from either side
    buffer.add(100_000_000, np.full(2, 0.5))
    assert buffer.at(60_000_000) is None  # 40 ms to the new state, but 60 ms back: still none
    q, qd = buffer.at(110_000_000)
    np.testing.assert_allclose(q, [0.75, 0.75], rtol=0, atol=1e-15)
    assert qd is None


def test_exact_stamp_returns_copies():
    buffer = JointStateBuffer(AGE, window_ns=10**12)
    q = np.array([1.0, 2.0])
    buffer.add(5, q, np.array([0.1, 0.2]))
    got, v = buffer.at(5)
    got[:] = 0.0
    v[:] = 0.0
    np.testing.assert_array_equal(buffer.at(5)[0], [1.0, 2.0])
    np.testing.assert_array_equal(buffer.at(5)[1], [0.1, 0.2])


def test_memory_stays_bounded():
    window = 1_000_000_000
    buffer = JointStateBuffer(AGE, window_ns=window, max_states=1000)
    for k in range(20_000):  # 200 s of states at 100 Hz
        buffer.add(k * 10_000_000, np.zeros(1))
        assert len(buffer) <= 1000
        # everything within the window of the newest state is still there
        assert buffer.at(k * 10_000_000 - min(k, 99) * 10_000_000) is not None
    assert len(buffer) <= window // 10_000_000 + JointStateBuffer.TRIM_BATCH + 1
    assert buffer.newest_ns == 19_999 * 10_000_000


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        JointStateBuffer(-1, 0)
    with pytest.raises(ValueError):
        JointStateBuffer(0, 0, max_states=0)


def test_the_age_limit_is_inclusive_on_both_sides():
    buffer = JointStateBuffer(AGE, window_ns=10**12)
    buffer.add(0, np.zeros(1))
    buffer.add(2 * AGE, np.ones(1))
    np.testing.assert_allclose(buffer.at(AGE)[0], [0.5], rtol=0, atol=1e-15)  # AGE from both
    assert buffer.at(AGE + 1) is None  # AGE + 1 ns after the first
    assert buffer.at(AGE - 1) is None  # AGE + 1 ns before the second


def test_reorder_by_stamp_sorts_within_the_window_and_holds_a_bounded_number():
    from types import SimpleNamespace

    from mjca.io.sync import reorder_by_stamp

    rng = np.random.default_rng(3)
    stamps = np.arange(200) * 10 + rng.integers(-40, 41, 200)  # jitter of up to 40 ns
    frames = [SimpleNamespace(stamp_ns=int(t), index=i) for i, t in enumerate(stamps)]
    ordered = reorder_by_stamp(iter(frames), 81)
    out = []
    for frame in ordered:
        assert ordered.held <= 256
        out.append(frame.stamp_ns)
    assert out == sorted(int(t) for t in stamps)  # a window of twice the jitter puts all in order
    narrow = [f.stamp_ns for f in reorder_by_stamp(iter(frames), 0)]
    assert narrow == [int(t) for t in stamps]  # 0: as they come
    capped = reorder_by_stamp(iter(frames), 10**9, max_frames=5)
    got = []
    for frame in capped:
        assert capped.held <= 6
        got.append(frame.stamp_ns)
    assert sorted(got) == sorted(int(t) for t in stamps)
