"""Appendix D angle-defined quartic spline as a linear map from node data to samples (numpy).

Nodes at times t_0..t_n with angles q_0..q_n and the two end velocities v_0, v_n.  Pieces
0..n-2 are quartic, the last piece is cubic; angle, velocity, acceleration and jerk are
continuous at interior nodes (Eq. D.3, written in real time as firmware/control/spline.py does).
Because every constraint is linear, each sample of the angle and its derivatives is a fixed
linear combination of x = [q_0..q_n, v_0, v_n]; `Basis` precomputes those combinations for a
grid of times, so an optimiser evaluates a trajectory with one matrix product.

The firmware has its own solver (firmware/control/spline.py: solve_quartic_angle); the tests
check this one against it, two independent implementations of the same equations.
"""
import numpy as np


def _row(k, s):
    """d^k/ds^k of [1, s, s^2, s^3, s^4] at s (s in seconds from the piece start)."""
    r = np.zeros(5)
    for p in range(k, 5):
        c = 1.0
        for j in range(k):
            c *= p - j
        r[p] = c * s ** (p - k)
    return r


def coefficient_map(t):
    """(5 n, n + 3) matrix C: piece coefficients (real time, per piece [c0..c4]) = C x."""
    t = np.asarray(t, dtype=float)
    n = len(t) - 1
    if n < 1 or np.any(np.diff(t) <= 0):
        raise ValueError("node times must increase")
    d = np.diff(t)
    nx = n + 3
    A = np.zeros((5 * n, 5 * n))
    Bx = np.zeros((5 * n, nx))
    r = 0

    def eq(piece, k, s, rhs_col=None, other=None):
        nonlocal r
        A[r, 5 * piece:5 * piece + 5] = _row(k, s)
        if other is not None:
            op, ok, os_ = other
            A[r, 5 * op:5 * op + 5] -= _row(ok, os_)
        if rhs_col is not None:
            Bx[r, rhs_col] = 1.0
        r += 1

    for i in range(n):
        eq(i, 0, 0.0, rhs_col=i)          # piece starts at q_i
        eq(i, 0, d[i], rhs_col=i + 1)     # and ends at q_{i+1}
    for i in range(n - 1):
        for k in (1, 2, 3):               # C3 at interior node i+1
            eq(i, k, d[i], other=(i + 1, k, 0.0))
    eq(0, 1, 0.0, rhs_col=n + 1)          # v_0
    eq(n - 1, 1, d[n - 1], rhs_col=n + 2)  # v_n
    A[r, 5 * (n - 1) + 4] = 1.0           # last piece cubic
    r += 1
    assert r == 5 * n
    return np.linalg.solve(A, Bx)


class Basis:
    """Samples of a spline with node times `t` at the times `ts`: q = Q x, dq = V x, ddq = A x."""

    def __init__(self, t, ts):
        self.t = np.asarray(t, dtype=float)
        self.ts = np.asarray(ts, dtype=float)
        C = coefficient_map(self.t)
        n = len(self.t) - 1
        piece = np.clip(np.searchsorted(self.t, self.ts, side="right") - 1, 0, n - 1)
        mats = []
        for k in (0, 1, 2):
            M = np.zeros((len(self.ts), C.shape[1]))
            for j, (p, tt) in enumerate(zip(piece, self.ts)):
                M[j] = _row(k, tt - self.t[p]) @ C[5 * p:5 * p + 5]
            mats.append(M)
        self.Q, self.V, self.A = mats
