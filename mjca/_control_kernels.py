"""Compiled pieces of one control step (numba, cached on disk like ``mjca._kernels``).

Each equals a numpy expression of ``mjca.control`` (tests hold them together); compiled, a
step's small-matrix work costs about a microsecond apiece instead of numpy's per-call
overhead of several.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["solve_spd", "damped_pinv", "limit_velocity"]


@njit(cache=True, nogil=True)
def solve_spd(a, b):
    """x with a x = b, a (n, n) symmetric positive definite (Cholesky, no pivoting)."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if s <= 0.0:
            return np.full(n, np.nan)  # not positive definite: the caller stops
        low[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            low[i, j] = s / low[j, j]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= low[i, k] * y[k]
        y[i] = s / low[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= low[k, i] * x[k]
        x[i] = s / low[i, i]
    return x


@njit(cache=True, nogil=True)
def damped_pinv(jac, mu2):
    """(n, 3) J^T (J J^T + mu2 I)^-1 of a (3, n) Jacobian, by the 3 x 3 adjugate."""
    a = jac @ jac.T
    for i in range(3):
        a[i, i] += mu2
    inv = np.empty((3, 3))
    inv[0, 0] = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    inv[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    inv[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    inv[1, 0] = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    inv[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    inv[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    inv[2, 0] = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    inv[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    inv[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = a[0, 0] * inv[0, 0] + a[0, 1] * inv[1, 0] + a[0, 2] * inv[2, 0]
    return jac.T @ (inv / det)


@njit(cache=True, nogil=True)
def limit_velocity(qd, q, lower, upper, vmax, margin, dt):
    """``mjca.control.limit_joint_velocity``, compiled: (n,) rad/s."""
    n = qd.shape[0]
    ratio = 0.0
    for i in range(n):
        ratio = max(ratio, abs(qd[i]) / vmax[i])
    out = np.empty(n)
    for i in range(n):
        v = qd[i] / ratio if ratio > 1.0 else qd[i]
        up = max(upper[i] - q[i], 0.0)
        down = max(q[i] - lower[i], 0.0)
        cap_up = min(vmax[i] * min(up / margin, 1.0), up / dt)
        cap_down = min(vmax[i] * min(down / margin, 1.0), down / dt)
        out[i] = max(min(v, cap_up), -cap_down)
    return out
