# The viper kernels (firmware/kernels.py) against their plain twins, bit for bit, and the plain
# twins against references that share no code with them (a popcount; struct.pack with the
# schema's own format string).  On runtimes without the native emitter (WebAssembly, CPython)
# the viper half has nothing to compare and only the plain half runs.
import struct
from array import array

from firmware import kernels as K
from firmware.compat import HAVE_VIPER
from firmware.drivers import as5048a as ENC
from firmware.drivers import sdlog as SD
from firmware.drivers import mpu9250 as IMU
from firmware import fixed as FX


def _popcount(w):
    n = 0
    while w:
        n += w & 1
        w >>= 1
    return n


def test_kernels_present_exactly_where_viper_is():
    assert (K.parity_even is not None) == HAVE_VIPER
    assert (K.pack_record is not None) == HAVE_VIPER
    assert (K.atan2_mdeg is not None) == HAVE_VIPER
    assert (K.angle_word is not None) == HAVE_VIPER
    assert (K.counts_mdeg is not None) == HAVE_VIPER
    assert (ENC.angle_word is K.angle_word) == HAVE_VIPER
    assert (ENC.counts_mdeg is K.counts_mdeg) == HAVE_VIPER
    assert (IMU.atan2_mdeg is K.atan2_mdeg) == HAVE_VIPER
    # the drivers use the kernel where it exists
    assert (ENC.parity_ok is K.parity_even) == HAVE_VIPER
    assert (SD.pack_record is K.pack_record) == HAVE_VIPER


def test_parity_plain_against_popcount():
    w = 0
    while w < 0x10000:
        assert ENC.parity_ok_plain(w) == (_popcount(w) % 2 == 0)
        w += 1


def test_parity_viper_equals_plain_on_every_word():
    if K.parity_even is None:
        return
    w = 0
    while w < 0x10000:
        assert bool(K.parity_even(w)) == ENC.parity_ok_plain(w)
        w += 1


class _Lcg:
    # deterministic pseudo-random int32 values, the same on every runtime (31-bit safe)
    def __init__(self, seed):
        self.s = seed

    def u16(self):
        self.s = (self.s * 1103515245 + 12345) & 0x7FFFFFFF
        return self.s >> 15

    def i32(self):
        v = (self.u16() << 16) | self.u16()
        return v - 0x100000000 if v & 0x80000000 else v


_EDGES = (0, 1, -1, 255, 256, -256, 65535, 65536, -65536, 0x7FFFFFFF, -0x80000000, 70000, -7)


def _records(n):
    rng = _Lcg(12345)
    for i in range(n):
        rec = array("i", [0] * SD.N_FIELDS)
        for k in range(SD.N_FIELDS):
            if i < len(_EDGES):
                rec[k] = _EDGES[(i + k) % len(_EDGES)]
            else:
                rec[k] = rng.i32()
        yield rec


def _reference_bytes(rec):
    # what the schema says the record is: RECORD_FORMAT, tick_us saturated, narrow fields masked
    fmt = SD.RECORD_FORMAT
    vals = []
    for k in range(SD.N_FIELDS):
        v = rec[k]
        code = fmt[1 + k]
        if k == SD.I_TICK_US:
            v = 0 if v < 0 else (65535 if v > 65535 else v)
        elif code == "B":
            v &= 0xFF
        elif code == "H":
            v &= 0xFFFF
        vals.append(v)
    return struct.pack(fmt, *vals)


def test_pack_record_plain_against_schema():
    for rec in _records(300):
        buf = bytearray(SD.RECORD_SIZE + 5)
        SD.pack_record_plain(buf, 3, rec)
        assert bytes(buf[3:3 + SD.RECORD_SIZE]) == _reference_bytes(rec)
        assert buf[0:3] == bytearray(3) and buf[-2:] == bytearray(2)   # nothing outside


def test_pack_record_viper_equals_plain():
    if K.pack_record is None:
        return
    for rec in _records(2000):
        a = bytearray(b"\xaa" * (SD.RECORD_SIZE + 7))
        b = bytearray(b"\xaa" * (SD.RECORD_SIZE + 7))
        SD.pack_record_plain(a, 5, rec)
        K.pack_record(b, 5, rec)
        assert a == b


def _atan_args(n):
    # edges (axes, quadrant borders, the normalisation bounds, the contract's 2**29) then
    # pseudo-random pairs of every magnitude, both signs
    e = (0, 1, -1, 2, -2, 3, 1000, -1000, 0x3FFFFFF, 0x4000000, -0x4000000, 0x7FFFFFF, 0x8000000,
         -0x8000000, 0x1FFFFFFF, -0x1FFFFFFF, 0x20000000, -0x20000000, 123456789, -98765432)
    for a in e:
        for b in e:
            yield a, b
    rng = _Lcg(777)
    for i in range(n):
        shift = rng.u16() % 30
        y = (rng.i32() >> 2) >> shift
        x = (rng.i32() >> 2) >> (rng.u16() % 30)
        yield y, x


def test_atan2_viper_equals_plain():
    if K.atan2_mdeg is None:
        return
    for y, x in _atan_args(5000):
        assert K.atan2_mdeg(y, x) == FX.atan2_mdeg(y, x), (y, x)


def test_angle_word_plain_against_the_frame_fields():
    # FS §2/§3: bit 15 even parity over the word, bit 14 EF, bits 13..0 the data
    rx = bytearray(2)
    w = 0
    while w < 0x10000:
        rx[0] = w >> 8
        rx[1] = w & 0xFF
        if _popcount(w) % 2:
            want = -1
        elif w & 0x4000:
            want = -2
        else:
            want = w & 0x3FFF
        assert ENC.angle_word_plain(rx) == want
        w += 1


def test_angle_word_viper_equals_plain_on_every_word():
    if K.angle_word is None:
        return
    rx = bytearray(2)
    w = 0
    while w < 0x10000:
        rx[0] = w >> 8
        rx[1] = w & 0xFF
        assert K.angle_word(rx) == ENC.angle_word_plain(rx)
        w += 1


def test_counts_mdeg_plain_against_fixed_and_viper_equals_plain():
    for zero in (0, 1, 5000, 8191, 8192, 16383):
        for sign in (1, -1):
            c = 0
            while c < 16384:
                a = FX.counts_to_mdeg(c, zero)
                if sign < 0 and a != -180000:
                    a = -a
                p = ENC.counts_mdeg_plain(c, zero, sign)
                assert p == a
                if K.counts_mdeg is not None:
                    assert K.counts_mdeg(c, zero, sign) == p
                c += 7 if zero else 1


def test_spline_sample_viper_equals_plain():
    # banks built by the background code (gait.build on the defaults), sampled at every ms of
    # every trajectory and outside it; the kernel's form (t in io[0]) against sample()
    from firmware.control import gait, spline
    from firmware import params as P

    plan = gait.GaitPlan()
    gait.build(P.defaults(), plan)
    ref = array("i", [0, 0])
    io = array("i", [0, 0])
    kern = K.spline_sample
    checked = 0
    for k in range(len(plan.traj) // 2):
        off = plan.traj[k * 2]
        n = plan.traj[k * 2 + 1]
        if not n:
            continue
        t = -20
        while t < 4000:
            spline.sample(plan.coef, off, n, t, ref)
            io[0] = t
            assert spline.sample_io_plain(plan.coef, off, n, io) == 1
            assert io[0] == ref[0] and io[1] == ref[1]
            if kern is not None:
                io[0] = t
                io[1] = 0
                assert kern(plan.coef, off, n, io) == 1
                assert io[0] == ref[0] and io[1] == ref[1], (k, t)
            checked += 1
            t += 7
    assert checked > 1000


def test_pd_torque_viper_equals_plain():
    # the controller's plain twin (torque_io) against the kernel on random inputs, with the
    # thermal state carried along on both sides (saturation, derating and the clamps included)
    from firmware.control import controller as C

    rng = _Lcg(7)
    io_a = array("i", [0] * C.IO_WORDS)
    io_b = array("i", [0] * C.IO_WORDS)
    st_a = [array("i", [0, 0]), array("i", [C.TORQUE_PEAK_MNM] * 2), array("i", [0, 0])]
    st_b = [array("i", [0, 0]), array("i", [C.TORQUE_PEAK_MNM] * 2), array("i", [0, 0])]
    for io in (io_a, io_b):
        io[C.IO_EXT] = C.HARD_STOP_EXT_MDEG + C.ENVELOPE_MARGIN_MDEG
        io[C.IO_FLEX] = C.HARD_STOP_FLEX_MDEG - C.ENVELOPE_MARGIN_MDEG
    for i in range(6000):
        leg = i & 1
        big = (i >> 4) & 3 == 0          # every 4th block of 16: out-of-range inputs
        vals = (leg,
                rng.i32() % (200000 if big else 20000) - (50000 if big else 0),
                rng.i32() % (200000 if big else 2000) - (50000 if big else 0),
                rng.i32() % 400000 - 150000,
                rng.i32() % 3000000 - 1500000 if big else rng.i32() % 600000 - 300000,
                rng.i32() % 900000 - 450000 if big else rng.i32() % 200000 - 60000,
                rng.i32() % 3000000 - 1500000 if big else rng.i32() % 600000 - 300000)
        for io in (io_a, io_b):
            for j in range(7):
                io[j] = vals[j]
        ta = C.torque_io(io_a, st_a[0], st_a[1], st_a[2])
        if K.pd_torque is None:
            continue
        tb = K.pd_torque(io_b, st_b[0], st_b[1], st_b[2])
        assert ta == tb, (i, vals)
        assert io_a[C.IO_FLAGS] == io_b[C.IO_FLAGS] and io_a[C.IO_TAU] == io_b[C.IO_TAU]
        for x, y in zip(st_a, st_b):
            assert x[0] == y[0] and x[1] == y[1]


def test_gather_viper_equals_plain_and_the_log_maps():
    from firmware import hw as HW

    rng = _Lcg(3)
    src = array("i", [rng.i32() >> 1 for _ in range(16)])
    for pairs, n in ((HW._LOG_FROM_MEAS, HW.N_LOG_FROM_MEAS), (HW._LOG_FROM_OUT, HW.N_LOG_FROM_OUT)):
        assert len(pairs) == 2 * n
        a = array("i", [-1] * SD.N_FIELDS)
        HW.gather_plain(a, src, pairs, n)
        for i in range(n):                       # the map itself, read independently
            assert a[pairs[2 * i]] == src[pairs[2 * i + 1]]
        if K.gather is not None:
            b = array("i", [-1] * SD.N_FIELDS)
            K.gather(b, src, pairs, n)
            assert list(a) == list(b)


def _round_half_away(n, d):
    q = (abs(n) * 2 + d) // (2 * d)
    return q if n >= 0 else -q


def test_tpdo2_plain_against_struct_and_viper_equals_plain():
    from firmware.drivers import can_drive as CAN

    num, den = 360000, CAN.POS_PER_OUTPUT_REV       # reduced by the gcd like _set_scaling does
    g = num
    b_ = den
    while b_:
        g, b_ = b_, g % b_
    num //= g
    den //= g
    lim = 0x3FFFFFFF // num
    rng = _Lcg(11)
    d = bytearray(8)
    edges = (0, 1, -1, lim, -lim, lim + 1, -lim - 1, 0x3FFFFFFF, -0x40000000, 12345678, -7654321)
    for i in range(3000):
        for j in range(2):
            if i < len(edges) * len(edges):
                v = edges[(i // len(edges)) if j == 0 else (i % len(edges))]
            else:
                v = rng.i32() >> (rng.u16() & 15)
            struct.pack_into("<i", d, 4 * j, v)
        for leg in (0, 1):
            k = array("i", [num, den, lim, leg])
            pa = array("i", [-5, -5])
            va = array("i", [-5, -5])
            bad = CAN.tpdo2_mdeg_plain(d, k, pa, va)
            p_raw, v_raw = struct.unpack_from("<ii", d, 0)
            for bit, raw, arr in ((1, p_raw, pa), (2, v_raw, va)):
                if -lim <= raw <= lim:
                    assert not bad & bit and arr[leg] == _round_half_away(raw * num, den)
                else:
                    assert bad & bit and arr[leg] == -5
            if K.tpdo2_mdeg is not None:
                pb = array("i", [-5, -5])
                vb = array("i", [-5, -5])
                assert K.tpdo2_mdeg(d, k, pb, vb) == bad
                assert list(pa) == list(pb) and list(va) == list(vb)


def _dmp_packets(n):
    # 1 + 28 bytes as the FIFO burst leaves them: quaternions across the magnitude window
    # (inside, on and outside its edges), components near the Q14 limit, and random bytes
    rng = _Lcg(29)
    r = bytearray(1 + IMU.PACKET_LEN)
    for i in range(n):
        kind = i % 4
        if kind == 3:
            for j in range(1, len(r)):
                r[j] = rng.u16() & 0xFF
        else:
            v = [(rng.i32() >> 2) for _ in range(4)]
            norm = sum(float(c) * c for c in v) ** 0.5 or 1.0
            # |q| from 0.94 to 1.06: the window is 2**28 +- 2**24 on |q|^2 (~ +-3.1 % on |q|)
            scale = (0.94 + 0.12 * (rng.u16() / 65535.0)) * 1073741824.0 / norm
            if kind == 2:
                v = [16900 << 16, 0, 0, 0] if i & 4 else [0, -(16901 << 16), 0, 0]
                scale = 1.0
            for j in range(4):
                c = int(v[j] * scale)
                c = max(-0x80000000, min(0x7FFFFFFF, c))
                struct.pack_into(">i", r, 1 + 4 * j, c)
            for j in range(17, len(r)):
                r[j] = rng.u16() & 0xFF
        yield r


def test_dmp_quat_viper_equals_plain():
    accepted = 0
    n = 0
    for r in _dmp_packets(6000):
        for mount in (IMU.MOUNT_ALIGNED, IMU.MOUNT_BACK_VERTICAL):
            qa = array("i", [-7, -7, -7, -7])
            na = array("i", [-7, -7])
            ok = IMU.dmp_quat_plain(r, mount, qa, na)
            accepted += ok
            n += 1
            if not ok:
                assert list(qa) == [-7] * 4 and list(na) == [-7, -7]
            if K.dmp_quat is not None:
                qb = array("i", [-7, -7, -7, -7])
                nb = array("i", [-7, -7])
                assert K.dmp_quat(r, mount, qb, nb) == ok, (bytes(r), mount)
                assert list(qa) == list(qb) and list(na) == list(nb), (bytes(r), mount)
    assert 0.2 * n < accepted < 0.9 * n      # both outcomes well covered
    assert (IMU.dmp_quat is K.dmp_quat) == HAVE_VIPER


def test_gather_log_viper_equals_plain_and_the_two_maps():
    # the merged log map (hw._LOG_MAP) writes what the two gathers of the meas / out maps write
    from firmware import hw as HW
    from firmware.control import loop as L

    rng = _Lcg(5)
    for trial in range(50):
        meas = array("i", [rng.i32() >> (trial & 7) for _ in range(L.N_MEAS)])
        out = array("i", [rng.i32() >> (trial & 7) for _ in range(L.N_OUT)])
        ref = array("i", [trial] * SD.N_FIELDS)
        HW.gather_plain(ref, meas, HW._LOG_FROM_MEAS, HW.N_LOG_FROM_MEAS)
        HW.gather_plain(ref, out, HW._LOG_FROM_OUT, HW.N_LOG_FROM_OUT)
        a = array("i", [trial] * SD.N_FIELDS)
        HW.gather_log_plain(a, meas, out, HW._LOG_MAP)
        assert list(a) == list(ref)
        if K.gather_log is not None:
            b = array("i", [trial] * SD.N_FIELDS)
            K.gather_log(b, meas, out, HW._LOG_MAP)
            assert list(b) == list(ref)
def test_supervisor_check_tables():
    # the kernels' constant table and the per-state bits against the named thresholds / tables
    # (MicroPython drops underscore consts from a module: those are checked where they exist)
    import sup_cases
    from firmware.control import supervisor as S
    from firmware.control import fsm as F

    k = S._K
    assert list(k[:29]) == [
        S.HIP_MIN_MDEG, S.HIP_MAX_MDEG, S.ENC_STEP_MAX_MDEG, S.ENC_JUMPS_TRIP, S.LEARN_TICKS,
        6, 8000000, S.XCHECK_MDEG, S.XCHECK_MS, S.IMU_TRIP_MS, S.PITCH_MAX_MDEG,
        S.PITCH_MS, S.DRIVE_LINK_MS, S.REF_STEP_MAX_MDEG, S.TRACK_MAX_MDEG, S.TRACK_MS,
        S.ENVELOPE_MS, S.TORQUE_FOLLOW_MNM, S.TORQUE_FOLLOW_MS, S.TORQUE_DRIVE_MAX_MNM, S.SAT_MS,
        S.OVERRUN_US, S.MISSED_US, S.OVERRUNS_TRIP, S.OVERRUN_WINDOW, S.BATT_LOW_PCT,
        S.BATT_CRIT_PCT, S.BATT_TEMP_MAX_DC, S.BATT_TEMP_MIN_DC]
    assert len(k) == 32 + F.N_STATES
    for st in range(F.N_STATES):
        b = k[32 + st]
        assert b == S._STATE_BITS[st]
        assert b & 1 == S._UPRIGHT[st] and (b >> 1) & 1 == S._WALK[st]
        assert (b >> 2) & 1 == S._ACTIVE[st] and b >> 3 == S._SWING_UNLOCK[st]
    # the bits the viper source writes as numbers
    assert (S.SF_DRIVE_LINK_L | S.SF_DRIVE_FAULT_L) == 0x280 and S.SF_BUS_OFF == 0x800
    assert S.IMMEDIATE == 0x4FF4 and (S.W_LOW_BATT | S.W_BATT_LINK) == 0x006
    if hasattr(S, "_S_WORDS"):                  # CPython: the private consts exist
        assert S._LEARN_SHIFT == 6 and S._DIFF_CAP == 8000000 and S._K_STATE == 32
        assert S._ST_FAULT == F.FAULT and S._FAULT_KNEE_TIMEOUT == F.FAULT_KNEE_TIMEOUT
        assert S._S_LEG + S._L_LOCK_MS == 44 and S._S_TQ == 64
        for name, v in sup_cases.LAYOUT.items():
            assert getattr(S, name) == v, name
    assert (S.pre_checks is K.sup_pre) == HAVE_VIPER
    assert (S.post_checks is K.sup_post) == HAVE_VIPER
    assert (K.sup_pre is not None) == HAVE_VIPER


def test_supervisor_checks_viper_equals_plain():
    # random ticks (sup_cases.py: drifting, jumping and out-of-range hips, drive disagreement,
    # torque not following, sticky sensor flags, overruns, battery, every state, latched trips,
    # the reset's clear), state carried on both sides; without viper the plain twin runs
    # against itself (a smoke test of the generator)
    import sup_cases
    from firmware.control import supervisor as S

    pre_k = K.sup_pre or S.pre_checks_plain
    post_k = K.sup_post or S.post_checks_plain
    union = 0
    for seed in (1, 2, 3):
        n, bad, seen = sup_cases.compare(3000, seed, pre_k, post_k)
        assert bad == 0, (seed, bad)
        union |= seen
    assert union == 0x7FFF, hex(union)   # the inputs reached every trip condition of the checks
