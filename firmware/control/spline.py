# Spline trajectories of seed Appendix D: background solvers in float, a quantizer into a
# preallocated int bank, and the allocation-free tick sampler.  Formats and overflow argument:
# docs/gait.md ("Spline bank") and docs/architecture.md (units).
#
# Units everywhere: node times in ms, angles in mdeg, rates in mdeg/s.  A solved piece is a list
# [duration_ms, p0, p1, p2, p3, p4]: the polynomial theta(tau) = sum p_k tau^k of Eq. D.1 in the
# normalised time tau = (t - t_start) / duration of Eq. D.2, coefficients in mdeg.
#
# Chain rule (Eq. D.4-D.7).  The seed prints d2theta/dt2 = (1/dt)(...) and d3theta/dt3 =
# (1/dt)(...) and, in Eq. D.8/D.12, drops the factors 2 and 6 on the left-hand sides.  Applying
# Eq. D.4 twice gives (1/dt)^2 and three times (1/dt)^3, and theta''(0) = 2 p2, theta'''(0) = 6 p3;
# the printed forms only coincide with continuity in real time when all pieces have equal
# durations.  The constraints below are the seed's (D.3, D.11: continuity of angle, velocity,
# acceleration [, jerk] in time) written with the correct powers; see docs/gait.md.
from array import array

try:  # the kernel of firmware/fixed.py (same contract); private twin if it is absent
    from firmware.fixed import mul_q15
except ImportError:  # pragma: no cover - only while fixed.py does not exist
    def mul_q15(a, u):
        """round(a*u / 2**15), half away from zero, |a| < 2**30, 0 <= u <= 32768."""
        m = -a if a < 0 else a
        r = (m >> 15) * u + (((m & 0x7FFF) * u + 16384) >> 15)
        return -r if a < 0 else r

from firmware.compat import const
from firmware import kernels as _K

# --- bank layout --------------------------------------------------------------------------
# One piece = PIECE_WORDS ints:
#   [0] duration D in ms (1 .. MAX_PIECE_MS)
#   [1] inv = round(2**29 / D): u_Q15 = (t*inv + 2**13) >> 14 gives the normalised time without a
#       division in the tick; t*inv <= 2**29 + D/2 < 2**30 for 0 <= t <= D.
#   [2..6] c0..c4: angle coefficients in mdeg for u in [0, 1] (c_k = p_k of Eq. D.1).
#   [7..10] e0..e3: rate coefficients in mdeg/s, e_k = (k+1) c_{k+1} * 1000 / D, so that
#       rate = sum e_k u^k is Eq. D.5 in mdeg/s.
PIECE_WORDS = const(11)
MAX_PIECE_MS = const(600000)
# Every coefficient and every Horner partial sum stays below this (sum of |c_k| bounds each
# partial sum since 0 <= u <= 1): with mul_q15's result <= |acc| + 1 the tick stays < 2**30.
COEF_LIMIT = const(0x1FFFFFFF)  # 2**29 - 1

_W_DUR = const(0)
_W_INV = const(1)
_W_C0 = const(2)
_W_E0 = const(7)
_INV_SHIFT = const(29)
_Q15_ONE = const(32768)


# --- linear algebra (background) ------------------------------------------------------------
def gauss_solve(a, b):
    """Solve a x = b by Gaussian elimination with partial pivoting (plain Python, firmware has
    no numpy).  `a` is a list of row lists, `b` a list; both are copied.  Raises ValueError if
    the matrix is singular to working precision."""
    n = len(b)
    m = [list(a[i]) + [float(b[i])] for i in range(n)]
    for col in range(n):
        piv = col
        best = abs(m[col][col])
        for r in range(col + 1, n):
            v = abs(m[r][col])
            if v > best:
                best = v
                piv = r
        if best < 1e-12:
            raise ValueError("spline system is singular")
        if piv != col:
            m[col], m[piv] = m[piv], m[col]
        pr = m[col]
        for r in range(col + 1, n):
            row = m[r]
            f = row[col] / pr[col]
            if f != 0.0:
                for c in range(col, n + 1):
                    row[c] -= f * pr[c]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        s = m[i][n]
        for c in range(i + 1, n):
            s -= m[i][c] * x[c]
        x[i] = s / m[i][i]
    return x


# Derivative rows.  _deriv_row(k, tau) gives the factors of p0..p4 in d^k theta / d tau^k at tau
# (0 <= k <= 3), i.e. the bracketed terms of Eq. D.5-D.7.
def _deriv_row(k, tau):
    row = [0.0] * 5
    for j in range(k, 5):
        f = 1.0
        for q in range(k):
            f *= j - q
        row[j] = f * tau ** (j - k)
    return row


class _System:
    """Rows of M_c phi = M_x x (Eq. D.9) for a spline of n pieces, 5 unknowns per piece
    (phi_i0..phi_i4 at 5*i..5*i+4)."""

    def __init__(self, n):
        self.n = n
        self.rows = []
        self.rhs = []

    def add(self, terms, rhs):
        # terms: list of (piece, derivative order, tau, scale)
        row = [0.0] * (5 * self.n)
        for piece, k, tau, scale in terms:
            d = _deriv_row(k, tau)
            for j in range(5):
                row[5 * piece + j] += scale * d[j]
        self.rows.append(row)
        self.rhs.append(rhs)

    def solve(self):
        if len(self.rows) != 5 * self.n:
            raise ValueError("spline system has %d rows for %d unknowns"
                             % (len(self.rows), 5 * self.n))
        return gauss_solve(self.rows, self.rhs)


def _durations(t):
    if len(t) < 2:
        raise ValueError("a spline needs at least two nodes")
    d = []
    for i in range(len(t) - 1):
        dt = t[i + 1] - t[i]
        if not dt > 0:
            raise ValueError("node times must increase")
        d.append(dt)
    return d


def _pieces(d, x):
    out = []
    for i in range(len(d)):
        out.append([d[i]] + [x[5 * i + j] for j in range(5)])
    return out


def _continuity(sys_, i, d, orders):
    # Continuity of d^k theta/dt^k between piece i (tau = 1) and piece i+1 (tau = 0):
    # theta_{i+1}^(k)(0) / dt_{i+1}^k - theta_i^(k)(1) / dt_i^k = 0  (Eq. D.8 / D.12, rows k).
    for k in orders:
        sys_.add([(i + 1, k, 0.0, 1.0 / d[i + 1] ** k), (i, k, 1.0, -1.0 / d[i] ** k)], 0.0)


def solve_quartic_angle(t, q, v0, vN):
    """Angle-defined quartic spline (Appendix D, "Angle-Defined Splines"): nodes (t[i] ms,
    q[i] mdeg), start/end rates v0, vN in mdeg/s; C3 at interior nodes (Eq. D.3), last piece
    cubic.  Returns the list of pieces [dur_ms, p0..p4]."""
    d = _durations(t)
    n = len(d)
    if len(q) != n + 1:
        raise ValueError("need one angle per node")
    ds = [x / 1000.0 for x in d]  # seconds: rates are mdeg/s
    s = _System(n)
    # Start node: (1) angle theta_0(0) = q0; (2) velocity theta_0'(0)/dt_0 = v0.
    s.add([(0, 0, 0.0, 1.0)], q[0])
    s.add([(0, 1, 0.0, 1.0 / ds[0])], v0)
    for i in range(n - 1):
        # Interior node i+1: (3) node angle theta_i(1) = q_{i+1}; (4)-(7) Eq. D.3 / D.8:
        # continuity of angle, velocity, acceleration and jerk.
        s.add([(i, 0, 1.0, 1.0)], q[i + 1])
        _continuity(s, i, ds, (0, 1, 2, 3))
    last = n - 1
    # End node: (8) angle theta_last(1) = qN; (9) velocity theta_last'(1)/dt = vN;
    # (10) the last piece is cubic, phi_last,4 = 0 ("constrained to be cubic").
    s.add([(last, 0, 1.0, 1.0)], q[n])
    s.add([(last, 1, 1.0, 1.0 / ds[last])], vN)
    row = [0.0] * (5 * n)
    row[5 * last + 4] = 1.0
    s.rows.append(row)
    s.rhs.append(0.0)
    return _pieces(d, s.solve())


def solve_angle_velocity(t, q, v):
    """Angle- and velocity-defined spline (Appendix D, Eq. D.11/D.12): nodes (t[i] ms, q[i] mdeg,
    v[i] mdeg/s); C2 at interior nodes, last piece cubic.  Returns [dur_ms, p0..p4] pieces."""
    d = _durations(t)
    n = len(d)
    if len(q) != n + 1 or len(v) != n + 1:
        raise ValueError("need one angle and one rate per node")
    ds = [x / 1000.0 for x in d]
    s = _System(n)
    # Start node: (1) angle; (2) velocity.
    s.add([(0, 0, 0.0, 1.0)], q[0])
    s.add([(0, 1, 0.0, 1.0 / ds[0])], v[0])
    for i in range(n - 1):
        # Interior node i+1: (3) node angle theta_i(1) = q; (4) node velocity
        # theta_i'(1)/dt_i = v; (5)-(7) Eq. D.11 / D.12: continuity of angle, velocity and
        # acceleration (the jerk constraint is dropped to free the node velocity).
        s.add([(i, 0, 1.0, 1.0)], q[i + 1])
        s.add([(i, 1, 1.0, 1.0 / ds[i])], v[i + 1])
        _continuity(s, i, ds, (0, 1, 2))
    last = n - 1
    # End node: (8) angle; (9) velocity; (10) last piece cubic.
    s.add([(last, 0, 1.0, 1.0)], q[n])
    s.add([(last, 1, 1.0, 1.0 / ds[last])], v[n])
    row = [0.0] * (5 * n)
    row[5 * last + 4] = 1.0
    s.rows.append(row)
    s.rhs.append(0.0)
    return _pieces(d, s.solve())


def cubic_zero_vel(q0, q1, T):
    """The transition cubic of Sections 4.4/4.5: q0 -> q1 (mdeg) in T ms with zero rate at both
    ends.  theta(tau) = q0 + (q1-q0)(3 tau^2 - 2 tau^3)."""
    if not T > 0:
        raise ValueError("transition duration must be positive")
    dq = q1 - q0
    return [[T, float(q0), 0.0, 3.0 * dq, -2.0 * dq, 0.0]]


def eval_piece(piece, tau):
    """Float angle (mdeg) and rate (mdeg/s) of a solved piece at tau in [0, 1] (background)."""
    p = piece
    ang = p[1] + tau * (p[2] + tau * (p[3] + tau * (p[4] + tau * p[5])))
    dang = p[2] + tau * (2.0 * p[3] + tau * (3.0 * p[4] + tau * 4.0 * p[5]))
    return ang, dang * 1000.0 / p[0]


def eval_pieces(pieces, t_ms):
    """Float angle and rate of a piece list at t_ms, clamped at both ends like sample()."""
    if t_ms < 0:
        t_ms = 0
    for i in range(len(pieces)):
        d = pieces[i][0]
        if t_ms <= d or i == len(pieces) - 1:
            if t_ms > d:
                t_ms = d
            return eval_piece(pieces[i], t_ms / d)
        t_ms -= d
    return 0.0, 0.0


def total_ms(pieces):
    s = 0
    for p in pieces:
        s += int(round(p[0]))
    return s


# --- quantization (background) ----------------------------------------------------------------
def _round(x):
    # half away from zero, identical on every port
    if x >= 0:
        return int(x + 0.5)
    return -int(0.5 - x)


def piece_words(piece):
    """The PIECE_WORDS ints of one piece, or ValueError if the piece cannot be sampled without
    leaving the 31-bit small-int range (never wraps silently)."""
    d = piece[0]
    dur = _round(d)
    if abs(d - dur) > 1e-6:
        raise ValueError("piece duration %r ms is not a whole number of ticks" % (d,))
    if dur < 1 or dur > MAX_PIECE_MS:
        raise ValueError("piece duration %d ms out of range" % dur)
    c = [_round(piece[1 + k]) for k in range(5)]
    e = [_round((k + 1) * piece[2 + k] * 1000.0 / dur) for k in range(4)]
    for vec in (c, e):
        acc = 0
        for x in vec:
            acc += abs(x)
        if acc > COEF_LIMIT:
            raise ValueError("spline coefficients too large for the 31-bit tick (%d)" % acc)
    inv = _round((1 << _INV_SHIFT) / dur)
    return [dur, inv] + c + e


def quantize_into(coef, offset, pieces):
    """Store `pieces` into the int bank `coef` from word `offset`; returns the number of pieces.
    All pieces are checked before anything is written."""
    words = [piece_words(p) for p in pieces]
    if offset < 0 or offset + PIECE_WORDS * len(words) > len(coef):
        raise ValueError("spline bank too small")
    o = offset
    for w in words:
        for x in w:
            coef[o] = x
            o += 1
    return len(words)


def new_bank(npieces):
    return array("i", [0] * (PIECE_WORDS * npieces))


# --- tick -------------------------------------------------------------------------------------
def sample(coef, offset, npieces, t_ms, out):
    """out[0] = angle (mdeg), out[1] = rate (mdeg/s) of the spline stored at `offset` at t_ms
    since its start; clamped to the first/last node outside [0, total].  Allocation-free, every
    intermediate < 2**30.  Returns 0 (and leaves out untouched) if npieces <= 0, else 1."""
    if npieces <= 0:
        return 0
    t = t_ms
    if t < 0:
        t = 0
    base = offset
    i = 1
    while i < npieces:
        d = coef[base]
        if t <= d:
            break
        t -= d
        base += PIECE_WORDS
        i += 1
    d = coef[base]
    if t > d:
        t = d  # after the last node: hold it (rate of the end node)
    u = (t * coef[base + _W_INV] + 8192) >> 14
    if u > _Q15_ONE:
        u = _Q15_ONE
    c = base + _W_C0
    acc = coef[c + 4]
    acc = coef[c + 3] + mul_q15(acc, u)
    acc = coef[c + 2] + mul_q15(acc, u)
    acc = coef[c + 1] + mul_q15(acc, u)
    out[0] = coef[c] + mul_q15(acc, u)
    e = base + _W_E0
    acc = coef[e + 3]
    acc = coef[e + 2] + mul_q15(acc, u)
    acc = coef[e + 1] + mul_q15(acc, u)
    out[1] = coef[e] + mul_q15(acc, u)
    return 1


def sample_io_plain(coef, offset, npieces, io):
    """sample() with t_ms in io[0] on entry and the angle / rate out in io[0], io[1]: the
    4-argument form of the viper kernel (kernels.spline_sample), which the tick calls."""
    if npieces <= 0:
        return 0
    return sample(coef, offset, npieces, io[0], io)


sample_io = _K.spline_sample or sample_io_plain
