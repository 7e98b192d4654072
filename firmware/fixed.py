# Fixed-point kernels for the 1 kHz tick.
#
# Every function here is tick-safe: ints only, no allocation, and every intermediate value stays
# inside the small-int range of a 32-bit MicroPython port (|x| < 2**30).  On such a port a value
# that leaves that range silently becomes a heap-allocated big int, which the tick must never do.
# The formats, ranges and the overflow argument for each kernel are in docs/fixed-point.md.
#
# Exceptions to "no allocation": crc32() returns a 32-bit value, which on a 32-bit port is itself
# a big int when it is >= 2**30 (use crc32_update() with a 2-entry array('H') to stay small), and
# isqrt() of an argument >= 2**30 (background use only).
from array import array

from firmware.compat import const

# Largest magnitude the kernels promise to accept / produce (31-bit small ints).
SMALL_MAX = const(0x3FFFFFFF)

Q15_ONE = const(32768)

# CORDIC: atan(2**-i) in units of mdeg/256 (1/256 mdeg keeps the table's rounding error far below
# the 10 mdeg budget), i = 0..17.  Checked against math.atan in tests/firmware/test_fixed.py.
ATAN_TAB = (11520000, 6800653, 3593278, 1824004, 915542, 458217, 229164, 114589, 57295,
             28648, 14324, 7162, 3581, 1790, 895, 448, 224, 112)
_CORDIC_N = const(18)
_ANGLE_FRAC = const(8)  # table units are mdeg << 8
# 2**28 / K where K = prod(sqrt(1 + 2**-2i)) = 1.6467602581 is the CORDIC gain: rotation mode
# started at x = this value ends with a vector of length 2**28 (Q28 sin/cos).
_CORDIC_X0 = const(163008219)
# Vectoring-mode inputs are normalised so that max(|x|, |y|) is in [2**26, 2**27): enough bits for
# sub-mdeg resolution and, after the gain K * sqrt(2) = 2.33, still < 2**29.
_NORM_LO = const(0x4000000)   # 2**26
_NORM_HI = const(0x8000000)   # 2**27


def sat(x, lo, hi):
    """Clamp x to [lo, hi]."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def _shift_round(p, s):
    # round(p / 2**s), half away from zero, without ever forming p + 2**(s-1) (which could reach
    # 2**30 when |p| is close to it).
    if s <= 0:
        return p
    if p >= 0:
        return (p >> s) + ((p >> (s - 1)) & 1)
    p = -p
    return -((p >> s) + ((p >> (s - 1)) & 1))


def shift_round(p, s):
    """round(p / 2**s), half away from zero; safe for any |p| < 2**30."""
    return _shift_round(p, s)


def mul_shift(a, b, s):
    """round(a*b / 2**s), half away from zero.  Caller guarantees |a*b| < 2**30."""
    return _shift_round(a * b, s)


def mul_q15(a, u):
    """round(a*u / 2**15), half away from zero, for any |a| < 2**30 and 0 <= u <= 32768.

    Split multiply: |a| = hi*2**15 + lo with hi, lo < 2**15, so hi*u and lo*u are both
    <= 32767*32768 = 2**30 - 2**15, and the result is hi*u + round(lo*u / 2**15) < 2**30.
    """
    if a < 0:
        m = -a
    else:
        m = a
    lo = (m & 0x7FFF) * u
    r = (m >> 15) * u + (lo >> 15) + ((lo >> 14) & 1)
    if a < 0:
        return -r
    return r


def div_round(a, b):
    """round(a / b), half away from zero; 0 when b == 0 (the tick never raises)."""
    if b == 0:
        return 0
    neg = False
    if a < 0:
        a = -a
        neg = True
    if b < 0:
        b = -b
        neg = not neg
    q = a // b
    r = a - q * b
    if r >= b - r:  # r >= b/2 without forming 2*r
        q += 1
    if neg:
        return -q
    return q


def mul_milli(k, x):
    """round(k*x / 1000), half away from zero, for 0 <= k and k*(|x|//1000 + 1) < 2**30.

    The product k*x itself is never formed: x = q*1000 + r, k*x/1000 = k*q + k*r/1000.
    (Gains in mN*m/deg times errors in mdeg, see docs/fixed-point.md.)
    """
    neg = x < 0
    if neg:
        x = -x
    q = x // 1000
    lo = k * (x - q * 1000)
    hi = k * q
    r = lo // 1000
    if lo - r * 1000 >= 500:
        r += 1
    if neg:
        return -(hi + r)
    return hi + r


def wrap_mdeg(a):
    """Wrap an angle in mdeg to [-180000, 180000)."""
    return (a + 180000) % 360000 - 180000


def counts_to_mdeg(count, zero):
    """14-bit encoder count (0..16383) -> mdeg relative to `zero`, wrapped to [-180000, 180000).

    angle = (count - zero) * 360000 / 16384 = (count - zero) * 5625 / 256 (exact ratio);
    |count - zero| <= 16383 so the product is <= 92.2e6 < 2**30.
    """
    d = count - zero
    if d >= 8192:
        d -= 16384
    elif d < -8192:
        d += 16384
    return _shift_round(d * 5625, 8)


def atan2_mdeg(y, x):
    """atan2(y, x) in mdeg, -180000 < result <= 180000; atan2(0, 0) = 0.

    Inputs |y|, |x| < 2**30 (2**29 promised by the contract).  CORDIC vectoring mode, 18
    iterations on operands normalised to [2**26, 2**27): error < 2 mdeg (tests: < 10).
    """
    if x == 0 and y == 0:
        return 0
    # Rotate into the right half plane by +-90 deg (exact).
    z = 0
    if x < 0:
        if y >= 0:
            t = y
            y = -x
            x = t
            z = 90000 << _ANGLE_FRAC
        else:
            t = -y
            y = x
            x = t
            z = -(90000 << _ANGLE_FRAC)
    # Normalise: now x >= 0.
    m = x
    if y > m:
        m = y
    elif -y > m:
        m = -y
    while m >= _NORM_HI:
        m >>= 1
        x >>= 1
        y >>= 1
    while m < _NORM_LO:
        m <<= 1
        x <<= 1
        y <<= 1
    tab = ATAN_TAB
    i = 0
    while i < _CORDIC_N:
        if y > 0:
            t = x + (y >> i)
            y = y - (x >> i)
            z += tab[i]
        else:
            t = x - (y >> i)
            y = y + (x >> i)
            z -= tab[i]
        x = t
        i += 1
    z = _shift_round(z, _ANGLE_FRAC)
    if z <= -180000:  # keep the half-open range (-180000, 180000]
        return 180000
    return z


def _sin_q28(a):
    # a in mdeg, already reduced to [-90000, 90000].  CORDIC rotation mode: start at
    # (2**28/K, 0) and rotate by a; the vector's length grows to 2**28, so |x|, |y| < 2**29.
    z = a << _ANGLE_FRAC     # |z| <= 23.04e6
    x = _CORDIC_X0
    y = 0
    tab = ATAN_TAB
    i = 0
    while i < _CORDIC_N:
        if z >= 0:
            t = x - (y >> i)
            y = y + (x >> i)
            z -= tab[i]
        else:
            t = x + (y >> i)
            y = y - (x >> i)
            z += tab[i]
        x = t
        i += 1
    return y


def sin_q15(mdeg):
    """sin of an angle in mdeg as Q15 (32768 = 1.0); any |mdeg| < 2**30.  Error <= 1 LSB."""
    a = (mdeg + 180000) % 360000 - 180000    # [-180000, 180000)
    if a > 90000:
        a = 180000 - a
    elif a < -90000:
        a = -180000 - a
    return _shift_round(_sin_q28(a), 13)


def cos_q15(mdeg):
    """cos of an angle in mdeg as Q15; cos(a) = sin(90000 - a)."""
    return sin_q15(90000 - ((mdeg + 180000) % 360000 - 180000))


def isqrt(n):
    """floor(sqrt(n)) for n >= 0 (0 for n < 0).  Allocation-free for n < 2**30."""
    if n <= 0:
        return 0
    bit = 1
    while bit <= (n >> 2):
        bit <<= 2
    res = 0
    while bit:
        if n >= res + bit:
            n -= res + bit
            res = (res >> 1) + bit
        else:
            res >>= 1
        bit >>= 2
    return res


def pitch_q14_mdeg(w, x, y, z):
    """Torso pitch in mdeg from a quaternion given as Q14 components (+ = leaning forward).

    The MPU-9250 DMP sends Q30 int32 components (fact sheet mpu9250_dmp.md section 5); their
    high int16 words (struct '>h' at byte offsets 0, 4, 8, 12) are exactly q >> 16, i.e. Q14.
    Singularity-free form of section 8: atan2(2(wy - xz), 1 - 2(x^2 + y^2)), computed in Q26.
    Components are clamped to +-32767 (a '>h' word can be -32768, and (-32768)**2 == 2**30), so
    each product is < 2**30, halved to < 2**29, and every sum stays < 2**30 even for a garbage
    quaternion (the driver's magnitude check rejects those anyway).
    """
    if w < -32767:
        w = -32767
    if x < -32767:
        x = -32767
    if y < -32767:
        y = -32767
    if z < -32767:
        z = -32767
    num = ((w * y) >> 1) - ((x * z) >> 1)
    den = (0x4000000 - ((x * x) >> 1)) - ((y * y) >> 1)
    return atan2_mdeg(num, den)


# --- CRCs (fact sheet ble_uart.md section 6) ----------------------------------------------------
# CRC-32/ISO-HDLC (zlib, binascii.crc32): reflected, poly 0xEDB88320, init/xorout 0xFFFFFFFF.
# The 32-bit register is held as two 16-bit halves so it stays a small int on a 32-bit port.
_CRC32_LO = array("H", [0] * 256)
_CRC32_HI = array("H", [0] * 256)
# CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, xorout 0.
_CRC16_TAB = array("H", [0] * 256)


def _build_crc_tables():
    for n in range(256):
        lo = n
        hi = 0
        for _ in range(8):
            if lo & 1:
                lo = ((lo >> 1) | ((hi & 1) << 15)) ^ 0x8320
                hi = (hi >> 1) ^ 0xEDB8
            else:
                lo = (lo >> 1) | ((hi & 1) << 15)
                hi >>= 1
        _CRC32_LO[n] = lo
        _CRC32_HI[n] = hi
        c = n << 8
        for _ in range(8):
            if c & 0x8000:
                c = ((c << 1) ^ 0x1021) & 0xFFFF
            else:
                c = (c << 1) & 0xFFFF
        _CRC16_TAB[n] = c


_build_crc_tables()


def crc32_update(st, buf, start, end):
    """Fold buf[start:end] into a running CRC-32 held in st = array('H', 2) as [lo, hi] of the
    *inverted* register.  Init with st[0] = st[1] = 0xFFFF; the CRC is ~((hi << 16) | lo).
    Never allocates, on any port."""
    lo = st[0]
    hi = st[1]
    tlo = _CRC32_LO
    thi = _CRC32_HI
    i = start
    while i < end:
        k = (lo ^ buf[i]) & 0xFF
        lo = ((lo >> 8) | ((hi & 0xFF) << 8)) ^ tlo[k]
        hi = (hi >> 8) ^ thi[k]
        i += 1
    st[0] = lo
    st[1] = hi


def crc32(buf, n=None, crc=0):
    """CRC-32 of buf[:n] (all of buf if n is None), continuing from `crc`: equals
    binascii.crc32(buf[:n], crc).  Check value: crc32(b"123456789") == 0xCBF43926."""
    if n is None:
        n = len(buf)
    lo = (crc & 0xFFFF) ^ 0xFFFF
    hi = ((crc >> 16) & 0xFFFF) ^ 0xFFFF
    tlo = _CRC32_LO
    thi = _CRC32_HI
    i = 0
    while i < n:
        k = (lo ^ buf[i]) & 0xFF
        lo = ((lo >> 8) | ((hi & 0xFF) << 8)) ^ tlo[k]
        hi = (hi >> 8) ^ thi[k]
        i += 1
    return ((hi ^ 0xFFFF) << 16) | (lo ^ 0xFFFF)


def crc16_ccitt(buf, start, end, crc=0xFFFF):
    """CRC-16/CCITT-FALSE of buf[start:end] (init 0xFFFF); check value of b"123456789" is
    0x29B1 (= binascii.crc_hqx(data, 0xFFFF)).  Pass crc=0 for CRC-16/XMODEM."""
    tab = _CRC16_TAB
    i = start
    while i < end:
        crc = ((crc << 8) & 0xFF00) ^ tab[((crc >> 8) ^ buf[i]) & 0xFF]
        i += 1
    return crc
