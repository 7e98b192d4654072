# firmware/fixed.py against float / exact references, sampled over each kernel's whole range.
# Runs under CPython (pytest), the MicroPython unix port and the 32-bit WebAssembly port
# (tests/firmware/mp_runner.py).  The denser sweeps live in tests/host/test_fixed_reference.py.
import math

from firmware import fixed as F
from firmware.compat import heap_lock, heap_unlock

LIM = 1 << 30


def _rhaz(n, d):
    # Exact round(n/d), half away from zero, d > 0 (test side: big ints allowed here).
    if n < 0:
        return -((2 * -n + d) // (2 * d))
    return (2 * n + d) // (2 * d)


def _angle_err(a, b):
    e = a - b
    while e > 180000:
        e -= 360000
    while e < -180000:
        e += 360000
    return abs(e)


# --- allocation probe ------------------------------------------------------------------------
# On the 32-bit port an intermediate >= 2**30 silently becomes a heap big int, so an unchanged
# gc.mem_alloc() across the call proves every intermediate stayed a small int.  On the 64-bit
# unix port heap_lock() makes any allocation raise.  CPython has neither: the check is a no-op
# there and tests/host/test_fixed_reference.py instruments the arithmetic instead.
try:
    import gc

    _mem_alloc = gc.mem_alloc
except (ImportError, AttributeError):
    gc = None
    _mem_alloc = None


def _alloc_free(fn, a, b, c, d):
    # fn takes 4 positional args; returns (bytes allocated, result).
    r = fn(a, b, c, d)   # warm-up: the 32-bit port allocates once on a function's first call
    if _mem_alloc is None:
        return 0, r
    gc.collect()
    gc.disable()
    try:
        m0 = _mem_alloc()
        heap_lock()
        try:
            r = fn(a, b, c, d)
        finally:
            heap_unlock()
        m1 = _mem_alloc()
    finally:
        gc.enable()
    return m1 - m0, r


def _k_mul_shift(a, b, s, _):
    return F.mul_shift(a, b, s)


def _k_mul_q15(a, u, _, __):
    return F.mul_q15(a, u)


def _k_div_round(a, b, _, __):
    return F.div_round(a, b)


def _k_mul_milli(k, x, _, __):
    return F.mul_milli(k, x)


def _k_atan2(y, x, _, __):
    return F.atan2_mdeg(y, x)


def _k_sin(a, _, __, ___):
    return F.sin_q15(a)


def _k_cos(a, _, __, ___):
    return F.cos_q15(a)


def _k_isqrt(n, _, __, ___):
    return F.isqrt(n)


def _k_sat(x, lo, hi, _):
    return F.sat(x, lo, hi)


def _k_counts(c, z, _, __):
    return F.counts_to_mdeg(c, z)


def _k_pitch(w, x, y, z):
    return F.pitch_q14_mdeg(w, x, y, z)


def _k_crc16(buf, s, e, _):
    return F.crc16_ccitt(buf, s, e)


def _k_crc32_update(st, buf, s, e):
    return F.crc32_update(st, buf, s, e)


M = LIM - 1   # largest small int on the 32-bit port
WORST = (
    (_k_mul_shift, (32767, 32767, 15, 0)),
    (_k_mul_shift, (-32767, 32767, 1, 0)),
    (_k_mul_shift, (M, 1, 1, 0)),
    (_k_mul_shift, (-M, 1, 29, 0)),
    (_k_mul_q15, (M, 32768, 0, 0)),
    (_k_mul_q15, (-M, 32768, 0, 0)),
    (_k_mul_q15, (M, 32767, 0, 0)),
    (_k_mul_q15, (-M, 16385, 0, 0)),
    (_k_div_round, (M, 1, 0, 0)),
    (_k_div_round, (-M, M, 0, 0)),
    (_k_div_round, (M, -3, 0, 0)),
    (_k_div_round, (M, 0, 0, 0)),
    (_k_mul_milli, (100000, 2000000, 0, 0)),
    (_k_mul_milli, (1000000, -999, 0, 0)),
    (_k_mul_milli, (1000, -M, 0, 0)),
    (_k_atan2, (M, M, 0, 0)),
    (_k_atan2, (-M, -M, 0, 0)),
    (_k_atan2, (M, -M, 0, 0)),
    (_k_atan2, (1, -M, 0, 0)),
    (_k_atan2, (-1, -M, 0, 0)),
    (_k_atan2, (1, 1, 0, 0)),
    (_k_atan2, (0, 0, 0, 0)),
    (_k_sin, (90000, 0, 0, 0)),
    (_k_sin, (-M + 180000, 0, 0, 0)),
    (_k_sin, (M - 180000, 0, 0, 0)),
    (_k_cos, (M - 180000, 0, 0, 0)),
    (_k_cos, (-180000, 0, 0, 0)),
    (_k_isqrt, (M, 0, 0, 0)),
    (_k_sat, (-M, -5, 5, 0)),
    (_k_counts, (16383, 0, 0, 0)),
    (_k_counts, (0, 16383, 0, 0)),
    (_k_counts, (8192, 0, 0, 0)),
    (_k_pitch, (32767, 32767, 32767, -32768)),
    (_k_pitch, (-32768, -32768, -32768, -32768)),
    (_k_pitch, (16135, 0, 2845, 0)),
)


def test_worst_case_inputs_allocate_nothing():
    for fn, args in WORST:
        used, _ = _alloc_free(fn, args[0], args[1], args[2], args[3])
        assert used == 0, (fn, args, used)


def test_crc16_and_crc32_update_allocate_nothing():
    from array import array

    buf = bytearray(b"123456789" * 8)
    used, r = _alloc_free(_k_crc16, buf, 0, len(buf), 0)
    assert used == 0
    st = array("H", [0xFFFF, 0xFFFF])
    used, _ = _alloc_free(_k_crc32_update, st, buf, 0, len(buf))
    assert used == 0


# --- basic kernels ---------------------------------------------------------------------------
def test_sat():
    assert F.sat(5, -3, 3) == 3
    assert F.sat(-5, -3, 3) == -3
    assert F.sat(2, -3, 3) == 2


def test_mul_shift_rounds_half_away_from_zero():
    assert F.mul_shift(3, 1, 1) == 2      # 1.5 -> 2
    assert F.mul_shift(-3, 1, 1) == -2    # -1.5 -> -2
    assert F.mul_shift(5, 1, 2) == 1      # 1.25 -> 1
    assert F.mul_shift(7, 1, 2) == 2      # 1.75 -> 2
    assert F.mul_shift(-7, 1, 2) == -2
    assert F.mul_shift(123, 456, 0) == 123 * 456
    for a in (-32767, -12345, -1, 0, 1, 999, 32767):
        for b in (-32767, -3, 1, 77, 32767):
            for s in (0, 1, 5, 15, 20):
                assert F.mul_shift(a, b, s) == _rhaz(a * b, 1 << s), (a, b, s)


def test_mul_q15_exact_over_range():
    samples = (0, 1, -1, 16383, 16384, -16384, 32767, 32768, 123456789, -123456789,
               LIM - 1, -(LIM - 1), 0x2AAAAAAA, -0x15555555)
    for a in samples:
        for u in (0, 1, 2, 16384, 16385, 32767, 32768, 12345):
            assert F.mul_q15(a, u) == _rhaz(a * u, 32768), (a, u)
    assert F.mul_q15(1, 16384) == 1       # 0.5 -> 1
    assert F.mul_q15(-1, 16384) == -1


def test_div_round():
    assert F.div_round(7, 2) == 4
    assert F.div_round(-7, 2) == -4
    assert F.div_round(7, -2) == -4
    assert F.div_round(5, 3) == 2
    assert F.div_round(4, 3) == 1
    assert F.div_round(1, 0) == 0         # never raises in the tick
    for a in (-1000003, -999, -500, -1, 0, 1, 499, 500, 501, LIM - 1):
        for b in (1, 2, 3, 7, 1000, -1000, 999999, LIM - 1):
            exp = _rhaz(a, b) if b > 0 else -_rhaz(a, -b)
            assert F.div_round(a, b) == exp, (a, b)


def test_mul_milli_matches_exact_rounding():
    for k in (0, 1, 7, 999, 1000, 5000, 100000):
        for x in (0, 1, -1, 499, 500, -500, 999, 1000, 1499, -123456, 360000, -2000000):
            assert F.mul_milli(k, x) == _rhaz(k * x, 1000), (k, x)


# --- angles ----------------------------------------------------------------------------------
def test_atan2_table_matches_math_atan():
    for i in range(len(F.ATAN_TAB)):
        ref = math.degrees(math.atan(2.0 ** -i)) * 1000 * 256
        assert abs(F.ATAN_TAB[i] - ref) <= 0.5, i


def test_atan2_sampled_sweep_under_10_mdeg():
    # 720 directions x 5 radii spanning 1 .. 2**29, every quadrant and the axes.
    worst = 0
    for r in (3.0, 1000.0, 65536.0, 3.0e7, 5.3e8):
        for k in range(720):
            a = math.radians(k * 0.5 + 0.123)
            x = int(r * math.cos(a))
            y = int(r * math.sin(a))
            if x == 0 and y == 0:
                continue
            ref = math.degrees(math.atan2(y, x)) * 1000
            e = _angle_err(F.atan2_mdeg(y, x), ref)
            if e > worst:
                worst = e
    assert worst < 10, worst


def test_atan2_axes_and_range():
    assert F.atan2_mdeg(0, 5) == 0
    assert F.atan2_mdeg(5, 0) == 90000
    assert F.atan2_mdeg(-5, 0) == -90000
    assert F.atan2_mdeg(0, -5) == 180000
    assert F.atan2_mdeg(1, 1) == 45000
    assert F.atan2_mdeg(-1, -1) == -135000
    assert F.atan2_mdeg(-1, -(1 << 29)) in (180000, -179999, 179999)
    assert F.atan2_mdeg(0, 0) == 0


def test_sin_cos_sampled_sweep_within_1_lsb():
    worst = 0.0
    a = -400000
    while a <= 400000:
        rs = 32768 * math.sin(math.radians(a / 1000))
        rc = 32768 * math.cos(math.radians(a / 1000))
        es = abs(F.sin_q15(a) - rs)
        ec = abs(F.cos_q15(a) - rc)
        if es > worst:
            worst = es
        if ec > worst:
            worst = ec
        a += 137
    assert worst <= 1.0, worst
    assert F.sin_q15(90000) == 32768
    assert F.cos_q15(0) == 32768
    assert F.sin_q15(0) == 0
    assert F.sin_q15(-90000) == -32768
    assert F.cos_q15(180000) == -32768
    assert F.sin_q15(30000) == 16384


def test_isqrt():
    for n in (0, 1, 2, 3, 4, 15, 16, 17, 99, 100, 12345678, LIM - 1, (1 << 30) - (1 << 15)):
        r = F.isqrt(n)
        assert r * r <= n < (r + 1) * (r + 1), n
    assert F.isqrt(-4) == 0
    n = 10 ** 12 + 12345   # background use: big ints fine
    r = F.isqrt(n)
    assert r * r <= n < (r + 1) * (r + 1)


def test_wrap_and_encoder_counts():
    assert F.wrap_mdeg(190000) == -170000
    assert F.wrap_mdeg(-180000) == -180000
    assert F.wrap_mdeg(180000) == -180000
    assert F.wrap_mdeg(725000) == 5000
    # architecture.md: angle = (count - zero) * 360000 / 16384, wrapped to +-180000.
    for c in (0, 1, 100, 4096, 8191, 8192, 8193, 12000, 16383):
        for z in (0, 1000, 8192, 16383):
            d = (c - z) * 360000 / 16384
            while d >= 180000:
                d -= 360000
            while d < -180000:
                d += 360000
            assert abs(F.counts_to_mdeg(c, z) - d) <= 0.5, (c, z)
    assert F.counts_to_mdeg(4096, 0) == 90000
    assert F.counts_to_mdeg(0, 4096) == -90000


def test_pitch_from_fact_sheet_packet():
    # mpu9250_dmp.md section 5 worked packet: trunk pitched +20 deg,
    # w = 0x3f071719, y = 0x0b1d0d3f; the Q14 high words are (16135, 0, 2845, 0).
    w = 0x3F07
    y = 0x0B1D
    assert (w, y) == (16135, 2845)
    p = F.pitch_q14_mdeg(w, 0, y, 0)
    assert abs(p - 20000) < 30, p


def test_pitch_matches_float_formula():
    # Section 8 singularity-free form against floats for pitch -60..+110 deg with some roll.
    for pd in (-60, -20, -5, 0, 3, 30, 45, 80, 95, 110):
        for rd in (0, 10, -15):
            hp = math.radians(pd) / 2
            hr = math.radians(rd) / 2
            # q = Ry(pitch) * Rx(roll) (ZYX with yaw 0)
            cw, sw = math.cos(hp), math.sin(hp)
            cr, sr = math.cos(hr), math.sin(hr)
            qw, qx, qy, qz = cw * cr, cw * sr, sw * cr, -sw * sr
            q14 = [int(math.floor(c * (1 << 30))) >> 16 for c in (qw, qx, qy, qz)]
            ref = math.degrees(math.atan2(2 * (qw * qy - qx * qz), 1 - 2 * (qx * qx + qy * qy)))
            got = F.pitch_q14_mdeg(q14[0], q14[1], q14[2], q14[3])
            assert _angle_err(got, ref * 1000) < 30, (pd, rd, got, ref)


# --- CRCs (fact sheet ble_uart.md section 6/7 check values) -----------------------------------
def test_crc32_check_value_and_chaining():
    assert F.crc32(b"123456789") == 0xCBF43926
    assert F.crc32(b"") == 0
    assert F.crc32(b"123456789xyz", 9) == 0xCBF43926
    part = F.crc32(b"12345")
    assert F.crc32(b"6789", None, part) == 0xCBF43926
    # zlib residue property (fact sheet section 6): CRC over payload + little-endian CRC.
    c = F.crc32(b"123456789")
    buf = bytearray(b"123456789") + bytearray([c & 0xFF, (c >> 8) & 0xFF, (c >> 16) & 0xFF,
                                               (c >> 24) & 0xFF])
    assert F.crc32(buf) == 0x2144DF1C


def test_crc32_matches_binascii_when_present():
    try:
        import binascii

        ref = binascii.crc32
    except (ImportError, AttributeError):
        return
    data = bytearray(300)
    x = 12345
    for i in range(300):
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        data[i] = (x >> 16) & 0xFF
    for n in (0, 1, 2, 3, 17, 255, 300):
        assert F.crc32(data, n) == ref(bytes(data[:n])) & 0xFFFFFFFF, n


def test_crc32_update_allocation_free_form():
    from array import array

    st = array("H", [0xFFFF, 0xFFFF])
    F.crc32_update(st, b"1234", 0, 4)
    F.crc32_update(st, memoryview(b"56789"), 0, 5)
    crc = ((st[1] ^ 0xFFFF) << 16) | (st[0] ^ 0xFFFF)
    assert crc == 0xCBF43926


def test_crc16_ccitt_false_check_values():
    assert F.crc16_ccitt(b"123456789", 0, 9) == 0x29B1          # CCITT-FALSE
    assert F.crc16_ccitt(b"123456789", 0, 9, 0) == 0x31C3       # XMODEM
    # Fact sheet example frame: payload 01 02 00 03 -> CRC 0xAC77, big-endian residue 0.
    p = bytes([1, 2, 0, 3])
    assert F.crc16_ccitt(p, 0, 4) == 0xAC77
    assert F.crc16_ccitt(bytes([1, 2, 0, 3, 0xAC, 0x77]), 0, 6) == 0
    assert F.crc16_ccitt(b"xx123456789", 2, 11) == 0x29B1
