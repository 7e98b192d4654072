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
try:
    from tests.firmware.lcg import Lcg
except ImportError:      # the emulated boards import the case modules from their own folder
    from lcg import Lcg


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
    assert (K.counts_mdeg is not None) == HAVE_VIPER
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


_EDGES = (0, 1, -1, 255, 256, -256, 65535, 65536, -65536, 0x7FFFFFFF, -0x80000000, 70000, -7)


def _records(n):
    rng = Lcg(12345)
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
    rng = Lcg(777)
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

    rng = Lcg(7)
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


def _round_half_away(n, d):
    q = (abs(n) * 2 + d) // (2 * d)
    return q if n >= 0 else -q


# ---------------------------------------------------------------- CAN master (can_drive.py)
def _can_state(rated, rng):
    # a master's state words (CanMaster._st) with the scaling of a drive of `rated` mN·m, the
    # per-drive words random but in the ranges the tick keeps them in
    from firmware.drivers import can_drive as CAN

    m = CAN.CanMaster(_NoBus(), (5, 6))
    m._set_scaling(rated)
    st = m._st
    for leg in (0, 1):
        st[CAN.S_SW + leg] = rng.u16()
        st[CAN.S_PS + leg] = rng.u16() % 9
        st[CAN.S_LF + leg] = rng.u16() & 0x3FFFF
        st[CAN.S_GOT + leg] = rng.u16() & 3
        st[CAN.S_AGE + leg] = rng.u16() % 8
        st[CAN.S_HBA + leg] = rng.u16() % 200
        st[CAN.S_LOST + leg] = rng.u16()
        st[CAN.S_HBL + leg] = rng.u16() % 5
    return st


class _NoBus:
    def send(self, data, id):
        pass

    def recv(self, fifo, lst):
        return lst

    def any(self, fifo):
        return 0


_RATED = (419, 1, 7, 1000, 32767)


def _can_frames(n, seed):
    # (cob, dlc, data): TPDO1 / TPDO2 / EMCY / heartbeat / SDO / RPDO / SYNC of the two known
    # nodes and of unknown ones, every dlc, edge bytes (sign bits, the top byte's range limits)
    rng = Lcg(seed)
    fns = (0x180, 0x280, 0x180, 0x280, 0x080, 0x700, 0x580, 0x200, 0x000)
    nodes = (5, 6, 5, 6, 7, 0, 0x7F)
    edge = (0x00, 0xFF, 0x80, 0x7F, 0x3F, 0x40, 0xBF, 0xC0, 0x01)
    for i in range(n):
        cob = fns[rng.u16() % len(fns)] | nodes[rng.u16() % len(nodes)]
        dlc = 8 if rng.u16() & 3 else rng.u16() % 9
        d = bytearray(8)
        for j in range(8):
            d[j] = edge[rng.u16() % len(edge)] if rng.u16() & 1 else rng.u16() & 0xFF
        yield cob, dlc, d


def test_can_rx_plain_against_struct():
    # the decode by the frame layouts of FS §5 (struct), the scaling by an independent rounding
    from firmware.drivers import can_drive as CAN

    rng = Lcg(21)
    for rated in _RATED:
        st = _can_state(rated, rng)
        fb_num, fb_den, fb_lim = st[CAN.S_FB_NUM], st[CAN.S_FB_DEN], st[CAN.S_FB_LIM]
        p_num, p_den, p_lim = st[CAN.S_P_NUM], st[CAN.S_P_DEN], st[CAN.S_P_LIM]
        for cob, dlc, d in _can_frames(600, rated):
            before = list(st)
            r = CAN.can_rx_plain(st, d, cob, dlc)
            node = cob & 0x7F
            fn = cob & 0x780
            if node not in (5, 6):
                assert r == 0 and list(st) == before
                continue
            leg = node - 5
            want = list(before)
            if fn == 0x180 and dlc >= 4:
                assert r == 0
                sw, tq = struct.unpack_from("<Hh", d, 0)
                want[CAN.S_SW + leg] = sw
                want[CAN.S_PS + leg] = CAN.power_state(sw)
                want[CAN.S_TQ + leg] = _round_half_away(tq * fb_num, fb_den) if -fb_lim < tq < fb_lim else 0
                if dlc >= 5:
                    want[CAN.S_MODE + leg] = struct.unpack_from("<b", d, 4)[0]
                want[CAN.S_GOT + leg] |= 1
                want[CAN.S_AGE + leg] = 0
            elif fn == 0x280 and dlc >= 8:
                assert r == 0
                for k, raw in enumerate(struct.unpack_from("<ii", d, 0)):
                    if -p_lim <= raw <= p_lim:
                        want[(CAN.S_POS, CAN.S_VEL)[k] + leg] = _round_half_away(raw * p_num, p_den)
                    else:
                        want[CAN.S_LF + leg] |= CAN.F_RANGE
                want[CAN.S_GOT + leg] |= 2
            else:
                assert r == leg + 1
            assert list(st) == want, (rated, hex(cob), dlc, bytes(d))


def _drain_both(a, b, frames):
    # the same frames into two stub FIFOs, drained by the plain twin (a) and the kernel (b);
    # every return (the frames handed to _dispatch, with their bytes) must agree
    from firmware.drivers import can_drive as CAN
    from hil_bench.stand_ins.chips.stub_cia402 import FakeCAN

    sides = []
    for st in (a, b):
        can = FakeCAN(depth=32)
        d = bytearray(8)
        mv = memoryview(d)
        sides.append((st, can, d, [0, False, 0, mv], (can.any, can.recv, mv)))
    for cob, dlc, data in frames:
        for side in sides:
            side[1].deliver(cob, data, dlc)
    outs = []
    for k in (0, 1):
        st, can, d, rx, io = sides[k]
        drain = CAN.can_drain_plain if k == 0 else K.can_drain
        out = []
        while True:
            st[CAN.S_NRX] = 0
            while True:
                r = drain(st, d, rx, io)
                out.append(r)
                if r <= 0:
                    break
                out.append(bytes(d[:r >> 12]))
            if not can.count:
                break
        outs.append(out)
    return outs


def test_can_drain_plain_runs_the_frames_through_can_rx_plain():
    from firmware.drivers import can_drive as CAN
    from hil_bench.stand_ins.chips.stub_cia402 import FakeCAN

    rng = Lcg(3)
    a = _can_state(419, rng)
    b = _can_state(419, Lcg(3))
    frames = list(_can_frames(20, 5))
    can = FakeCAN(depth=32)
    d = bytearray(8)
    mv = memoryview(d)
    rx = [0, False, 0, mv]
    for cob, dlc, data in frames:
        can.deliver(cob, data, dlc)
    a[CAN.S_NRX] = 0
    seen = 0
    r = CAN.can_drain_plain(a, d, rx, (can.any, can.recv, mv))
    while r > 0:
        r = CAN.can_drain_plain(a, d, rx, (can.any, can.recv, mv))
    assert r == -16 and can.count == 4                 # at most 16 frames a tick
    for cob, dlc, data in frames[:16]:
        leg = CAN.can_rx_plain(b, data, cob, dlc)
        seen += 1
    b[CAN.S_NRX] = 16
    assert list(a) == list(b) and seen == 16


def test_can_drain_viper_equals_plain():
    from firmware.drivers import can_drive as CAN

    if K.can_drain is None:
        return
    assert CAN.can_drain is K.can_drain
    for rated in _RATED:
        a = _can_state(rated, Lcg(rated))
        b = _can_state(rated, Lcg(rated))
        frames = list(_can_frames(1200, rated + 1))
        i = 0
        while i < len(frames):
            k = 1 + (i * 7) % 24                       # 1..24 frames a round: 16 a tick at most
            oa, ob = _drain_both(a, b, frames[i:i + k])
            assert oa == ob, (rated, i)
            assert list(a) == list(b), (rated, i)
            i += k


def _post_cases(st, rng, i):
    from firmware.drivers import can_drive as CAN

    for leg in (0, 1):
        st[CAN.S_GOT + leg] = rng.u16() & 3 if rng.u16() & 1 else 3
        st[CAN.S_PS + leg] = rng.u16() % 9 if rng.u16() & 1 else CAN.PS_OPERATION_ENABLED
        if rng.u16() & 1:
            st[CAN.S_LF + leg] = rng.u16() & 0x3FFFF
        if i % 50 == 0:                                # the counters' saturation
            st[CAN.S_AGE + leg] = 0x3FFFFFFF - (rng.u16() & 1)
            st[CAN.S_HBA + leg] = 0x3FFFFFFF - (rng.u16() & 1)
            st[CAN.S_LOST + leg] = 0x3FFFFFFF - 3 + (rng.u16() & 3)
        elif rng.u16() & 7 == 0:
            st[CAN.S_AGE + leg] = rng.u16() % 8
            st[CAN.S_HBA + leg] = rng.u16() % 200
    return (rng.u16() & 1, (0, 0, 150, 1, rng.u16() % 300)[rng.u16() % 5],
            (0, 1, 1, 1, 2, True)[rng.u16() % 6])


def test_can_post_plain_examples():
    from firmware.drivers import can_drive as CAN

    st = _can_state(419, Lcg(5))
    for leg in (0, 1):
        st[CAN.S_GOT + leg] = 3
        st[CAN.S_PS + leg] = CAN.PS_OPERATION_ENABLED
        st[CAN.S_LF + leg] = 0
        st[CAN.S_AGE + leg] = 0
        st[CAN.S_HBA + leg] = 0
        st[CAN.S_LOST + leg] = 0
        st[CAN.S_HBL + leg] = 0
    assert CAN.can_post_plain(st, 1, 150, 1) == CAN.EN_BIT
    assert CAN.can_post_plain(st, 0, 0, 0) == 0                      # enabling not requested
    assert st[CAN.S_GOT] == 0 and st[CAN.S_AGE] == 2 and st[CAN.S_HBA + 1] == 1
    st[CAN.S_GOT] = 1                                  # TPDO2 of drive 0 missing
    st[CAN.S_GOT + 1] = 0                              # neither TPDO of drive 1
    assert CAN.can_post_plain(st, 1, 150, 1) == CAN.F_TPDO_MISSING | CAN.EN_BIT   # not a link loss
    assert st[CAN.S_LOST] == 1 and st[CAN.S_LOST + 1] == 2
    st[CAN.S_HBA + 1] = 150
    st[CAN.S_PS] = CAN.PS_FAULT
    f = CAN.can_post_plain(st, 0, 150, 1)
    assert f == CAN.F_TPDO_MISSING | CAN.F_HEARTBEAT_LOST | CAN.F_DRIVE_FAULT
    assert st[CAN.S_HBL + 1] == 1 and st[CAN.S_LF] == CAN.F_TPDO_MISSING | CAN.F_DRIVE_FAULT


def test_can_post_viper_equals_plain():
    from firmware.drivers import can_drive as CAN

    if K.can_post is None:
        return
    assert CAN.can_post is K.can_post
    a = _can_state(419, Lcg(9))
    b = _can_state(419, Lcg(9))
    ra = Lcg(31)
    rb = Lcg(31)
    for i in range(3000):
        sa = _post_cases(a, ra, i)
        sb = _post_cases(b, rb, i)
        assert K.can_post(b, sb[0], sb[1], sb[2]) == CAN.can_post_plain(a, sa[0], sa[1], sa[2]), i
        assert list(a) == list(b), i


_CWS = (0x0000, 0x0002, 0x0006, 0x0007, 0x000F, 0x0080)


def _pack_cases(st, rng, i):
    from firmware.drivers import can_drive as CAN

    for leg in (0, 1):
        st[CAN.S_PS + leg] = rng.u16() % 9 if rng.u16() & 3 == 0 else CAN.PS_OPERATION_ENABLED
        st[CAN.S_FR + leg] = rng.u16() % 3 if rng.u16() & 7 == 0 else 0
        st[CAN.S_CWX + leg] = _CWS[rng.u16() % 6] if rng.u16() & 3 == 0 else CAN.CW_NONE
    st[CAN.S_ENREQ] = (0, 1, 1, 1, 2)[rng.u16() % 5]
    edges = (0, 1, -1, 41900, -41900, 152000, -152000, 152001, -152001, 0x7FFFFFFF, -0x7FFFFFFF,
             4190, -4190, 2095, -2095, 209, -210, 50, -50, 99, 100, 150, -150)
    if i < len(edges) * 2:
        return edges[i % len(edges)], edges[(i * 7) % len(edges)]
    return (rng.i32() >> (rng.u16() % 24), rng.i32() >> (rng.u16() % 24))


def test_rpdo_pack_plain_against_struct():
    # RPDO1 by FS §5 (struct "<Hh"): the controlword, the torque only with Enable operation to
    # an enabled drive, clamped, scaled (independent rounding), clamped to the peak per mille
    from firmware.drivers import can_drive as CAN

    rng = Lcg(41)
    for rated in _RATED:
        st = _can_state(rated, rng)
        for i in range(600):
            t = _pack_cases(st, rng, i)
            before = list(st)
            buf = bytearray(b"\xaa" * 8)
            rest = CAN.rpdo_pack_plain(st, t[0], t[1], buf)
            for leg in (0, 1):
                ps = before[CAN.S_PS + leg]
                cw = before[CAN.S_CWX + leg]
                if cw == CAN.CW_NONE:
                    if (before[CAN.S_ENREQ] and ps == CAN.PS_OPERATION_ENABLED
                            and not before[CAN.S_FR + leg]):
                        cw = CAN.CW_ENABLE_OPERATION
                    else:
                        assert rest & (1 << leg) and buf[4 * leg:4 * leg + 4] == b"\xaa" * 4
                        assert st[CAN.S_CW + leg] == before[CAN.S_CW + leg]
                        continue
                assert not rest & (1 << leg)
                assert st[CAN.S_CWX + leg] == CAN.CW_NONE and st[CAN.S_CW + leg] == cw
                p = 0
                if cw == CAN.CW_ENABLE_OPERATION and ps == CAN.PS_OPERATION_ENABLED:
                    lim = st[CAN.S_CMD_LIM]
                    tq = max(-lim, min(lim, t[leg]))
                    p = _round_half_away(tq * 1000, CAN.GEAR_RATIO * rated)
                    mp = st[CAN.S_MAXP]
                    p = max(-mp, min(mp, p))
                assert struct.unpack_from("<Hh", buf, 4 * leg) == (cw, p), (rated, t, leg)


def test_rpdo_pack_viper_equals_plain():
    from firmware.drivers import can_drive as CAN

    if K.rpdo_pack is None:
        return
    assert CAN.rpdo_pack is K.rpdo_pack
    for rated in _RATED:
        a = _can_state(rated, Lcg(rated))
        b = _can_state(rated, Lcg(rated))
        ra = Lcg(rated + 3)
        rb = Lcg(rated + 3)
        for i in range(1500):
            ta = _pack_cases(a, ra, i)
            tb = _pack_cases(b, rb, i)
            ba = bytearray(b"\xaa" * 8)
            bb = bytearray(b"\xaa" * 8)
            assert K.rpdo_pack(b, tb[0], tb[1], bb) == CAN.rpdo_pack_plain(a, ta[0], ta[1], ba)
            assert ba == bb and list(a) == list(b), (rated, i, ta)


def _dmp_packets(n):
    # 1 + 28 bytes as the FIFO burst leaves them: quaternions across the magnitude window
    # (inside, on and outside its edges), components near the Q14 limit, and random bytes
    rng = Lcg(29)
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


# --- AS5048A common path (enc_read, docs/performance.md 10.9) ------------------------------

def test_enc_read_present_exactly_where_viper_is():
    assert (K.enc_read is not None) == HAVE_VIPER
    assert (ENC.enc_read is K.enc_read) == HAVE_VIPER


def test_enc_read_plain_against_reference_and_viper_equals_plain():
    # enc_cases.py: random and edge states (every flag, busy, not primed, DIAG due, age at the
    # stale limit and the cap, the frozen counter at FROZEN_AFTER - 1 and FROZEN_AFTER, zeros at
    # the wrap, both signs) and MISO words (parity errors, EF, count 0, the +-180 degree wrap);
    # the plain twin against a reference from the driver's rules, the kernel against the twin
    # (return value, every state word, the bus calls, rx); without viper the twin runs against
    # itself and the reference
    import enc_cases

    kern = K.enc_read or ENC.enc_read_plain
    union = 0
    for seed in (1, 2, 3):
        n, bad, seen = enc_cases.compare(4000, seed, kern)
        assert bad == 0, (seed, bad)
        union |= seen
    assert union == 0xFFFF, hex(union)   # every path of the contract was taken


def test_enc_read_every_word():
    # FS §2/§3 on all 65 536 MISO words (bit 15 even parity over the word, bit 14 EF, bits
    # 13..0 the data), the kernel and the twin against the frame fields
    import enc_cases

    n, bad = enc_cases.every_word(K.enc_read or ENC.enc_read_plain)
    assert n == 0x10000 and bad == 0, bad


def test_enc_read_edge_words():
    # hand-picked: each result code, the EF bit with good parity, a parity error on a valid
    # count, count 0, the largest count, and the frozen transition at exactly FROZEN_AFTER
    import enc_cases

    kern = K.enc_read or ENC.enc_read_plain
    for fn in (kern, ENC.enc_read_plain):
        b = enc_cases.Bus()
        s = array("i", [0] * ENC.S_WORDS)
        s[ENC.S_PRIMED] = 1
        s[ENC.S_LEFT] = 10
        s[ENC.S_COUNT] = -1
        s[ENC.S_SIGN] = 1
        b.word = 0x9234                           # 0x1234, even parity (FS §10)
        assert fn(s, b.rx, b.t) == 0x1234
        assert s[ENC.S_MDEG] == 102393 and s[ENC.S_LEFT] == 9
        assert b.log == [0, 2 + 0xFFFF, 1]
        b.word = 0x1234                           # the same count, parity bit cleared
        assert fn(s, b.rx, b.t) == ENC.R_BAD_WORD
        b.word = 0x5234                           # EF with even parity
        assert fn(s, b.rx, b.t) == ENC.R_BAD_WORD
        b.word = 0x0000                           # count 0 (stuck-low check)
        assert fn(s, b.rx, b.t) == ENC.R_BAD_WORD
        b.word = 0x3FFF                           # the largest count (14 ones: PAR 0)
        assert fn(s, b.rx, b.t) == 0x3FFF and s[ENC.S_MDEG] == -22
        s[ENC.S_SAME] = ENC.FROZEN_AFTER - 1
        f0 = s[ENC.S_FROZEN]
        assert fn(s, b.rx, b.t) == 0x3FFF
        assert s[ENC.S_FLAGS] & ENC.F_FROZEN and s[ENC.S_FROZEN] == f0 + 1
        assert fn(s, b.rx, b.t) == 0x3FFF and s[ENC.S_FROZEN] == f0 + 1
        s[ENC.S_FLAGS] |= ENC.F_DIAG_COF | ENC.F_PARITY
        s[ENC.S_AGE] = ENC.STALE_AFTER
        assert fn(s, b.rx, b.t) == ENC.R_FAILED
        assert s[ENC.S_FLAGS] == ENC.F_DIAG_COF | ENC.F_FROZEN | ENC.F_STALE
        s[ENC.S_BUSY] = 1
        n = len(b.log)
        assert fn(s, b.rx, b.t) == ENC.R_FULL and len(b.log) == n   # no frame sent
# ---- i13log: sd_put, the log record's gather + SD ring store (docs/performance.md 10.11) ----
def _log_src(rng, scale):
    from firmware.control import loop as L

    meas = array("i", [rng.i32() >> scale for _ in range(L.N_MEAS)])
    out = array("i", [rng.i32() >> scale for _ in range(L.N_OUT)])
    return meas, out


def test_sd_put_gathers_what_the_two_maps_write():
    # the merged log map (hw._LOG_MAP) writes what the meas / out maps read on their own write,
    # in sd_put (viper and plain twin, nothing stored while _T_GO is 0) and hw.gather_log_plain
    from firmware import hw as HW

    rng = Lcg(5)
    ring = bytearray(2 * S_BLOCK)
    for trial in range(50):
        meas, out = _log_src(rng, trial & 7)
        ref = array("i", [trial] * SD.N_FIELDS)
        for src, pairs, n in ((meas, HW._LOG_FROM_MEAS, HW.N_LOG_FROM_MEAS),
                              (out, HW._LOG_FROM_OUT, HW.N_LOG_FROM_OUT)):
            assert len(pairs) == 2 * n
            for i in range(n):                   # each map read on its own
                ref[pairs[2 * i]] = src[pairs[2 * i + 1]]
        a = array("i", [trial] * SD.N_FIELDS)
        HW.gather_log_plain(a, meas, out, HW._LOG_MAP)
        assert list(a) == list(ref)
        for put in (SD.sd_put_plain, K.sd_put):
            if put is None:
                continue
            t = array("i", [0] * 10)            # _T_GO 0: gather only
            b = array("i", [trial] * SD.N_FIELDS)
            assert put(ring, t, b, (meas, out, HW._LOG_MAP)) == 0
            assert list(b) == list(ref) and list(t) == [0] * 10
    assert not any(ring)
    assert (SD.sd_put is K.sd_put) == HAVE_VIPER and (K.sd_put is not None) == HAVE_VIPER


S_BLOCK = 512


def test_sd_put_viper_equals_plain_and_append():
    # Three SD logs fed the same records under the same schedule: A through SdLog.append alone
    # (the gather done by hw.gather_log_plain), B through sd_put_plain and C through the viper
    # sd_put, each falling back to append where it returns 0 (as DriverHw.log does).  The
    # schedule drains the ring at random (so it overflows), flushes, fails writes, runs the
    # region to its end (F_FULL), and closes: cards, counters and state words must agree.
    from firmware import hw as HW
    from hil_bench.stand_ins.chips.ramdisk import RamBlockDev

    puts = [None, SD.sd_put_plain]
    if K.sd_put is not None:
        puts.append(K.sd_put)
    for seed in (11, 12, 13):
        rng = Lcg(seed)
        devs = [RamBlockDev(180) for _ in puts]
        logs = [SD.SdLog(d, ring_blocks=4 + seed % 3, max_writes=1 + seed % 2) for d in devs]
        recs = [array("i", [0] * SD.N_FIELDS) for _ in puts]
        kinds = [0, 0, 0]
        for step in range(1500):
            meas, out = _log_src(rng, step & 7)
            w = rng.u16()
            rets = []
            for k in range(len(puts)):
                r = recs[k]
                r[SD.I_TICK] = step
                r[SD.I_TICK_US] = (w * 7) - 20000 if step % 5 == 0 else w
                r[SD.I_FAULTS] = w << 13
                r[SD.I_PARAM_SEQ] = w * 3
                src = (meas, out, HW._LOG_MAP)
                if puts[k] is None:
                    HW.gather_log_plain(r, meas, out, HW._LOG_MAP)
                    rets.append(logs[k].append(r))
                else:
                    got = puts[k](logs[k].ring, logs[k]._t, r, src)
                    kinds[got] += 1
                    rets.append(1 if got else logs[k].append(r))
            assert rets == [rets[0]] * len(rets), (seed, step, rets)
            x = w & 31
            for k in range(len(puts)):
                if x < 14:
                    logs[k].background()
                elif x == 14:
                    logs[k].flush()
                elif x == 15:
                    devs[k].write_budget = 100     # the next write fails part way, and the
                elif x == 16:                      # ones after it until the card is back
                    devs[k].write_budget = -1
            if step % 97 == 0:
                for k in range(len(puts)):
                    assert list(logs[k]._t) == list(logs[0]._t), (seed, step, k)
        for k in range(len(puts)):
            logs[k].close()
            assert bytes(devs[k].data) == bytes(devs[0].data), (seed, k)
            for name in ("lost", "flags", "seq", "stopped", "write_errors", "next_block"):
                assert getattr(logs[k], name) == getattr(logs[0], name), (seed, k, name)
            assert logs[k].accepted() == logs[0].accepted() and list(logs[k]._t) == list(logs[0]._t)
            assert logs[k].pending() == logs[0].pending()
        assert logs[0].lost > 0 and logs[0].flags & SD.F_FULL and logs[0].accepted() > 200
        assert logs[0].flags & SD.F_OVERFLOW and logs[0].flags & SD.F_WRITE_ERROR
        assert kinds[1] > 100 and kinds[2] > 10 and kinds[0] > 10, kinds   # each path taken
# ---- end i13log ------------------------------------------------------------------------------
def test_drive_fold_twin_against_the_views():
    # DriverHw.read's drive feedback copy-out and summary fold (docs/performance.md 10.10):
    # random states with edge words, each summary mask bit alone, every power state, the ages
    # around STALE_MS; the twin against the pre-10.10 code over the CanMaster's views (its own
    # kernel went in 10.15: read_fold has it written out, test_read_fold_* below)
    import glue_cases
    from firmware import hw as HW
    from firmware.drivers import can_drive as CAN

    assert CAN.SUM_LINK == CAN.F_HEARTBEAT_LOST | CAN.F_DRIVE_RESET
    assert CAN.SUM_FAULT == CAN.F_EMCY | CAN.F_DRIVE_FAULT
    assert CAN.SUM_WARN == CAN.F_SEND_FAIL | CAN.F_TPDO_MISSING | CAN.F_RX_BACKLOG
    for seed in (1, 2, 3):
        n, bad, bad_ref = glue_cases.compare(2000, seed, HW.drive_fold_plain)
        assert bad == 0 and bad_ref == 0, (seed, bad, bad_ref)


def test_read_fold_twin_against_the_old_read_and_viper_equals_plain():
    # DriverHw.read's encoders and summary bits in one call (docs/performance.md 10.13): four
    # encoders with enc_cases' states and words (every path of the common read, the full path's
    # early returns), random read / fold masks, a CanMaster state and held words at random; the
    # twin against 10.12's read() code over enc_cases.reference and the CanMaster's views, the
    # kernel against the twin (without viper: the twin against itself)
    import glue_cases

    from firmware import hw as HW

    assert (K.read_fold is not None) == HAVE_VIPER
    fold = K.read_fold or HW.read_fold_plain
    for seed in (1, 2, 3):
        n, bad, bad_ref, neg = glue_cases.compare_read_fold(1500, seed, fold)
        assert bad == 0 and bad_ref == 0, (seed, bad, bad_ref)
        assert 100 < neg < n - 100, neg          # both the early returns and the folds


def test_can_tick_viper_equals_plain():
    # CanMaster.tick's kernel work in one call (docs/performance.md 10.13): random per-drive
    # words, frames (the 16-frame limit and the backlog), phases, bus-off, torques at the edges,
    # the CiA 402 second call; the kernel against can_tick_plain (without viper: the twin
    # against itself; tests/firmware/test_can_drive.py checks tick() against receive() +
    # command() on a scripted bus)
    import glue_cases
    from firmware.drivers import can_drive as CAN

    assert (K.can_tick is not None) == HAVE_VIPER
    assert CAN.can_tick is (K.can_tick or CAN.can_tick_plain)
    kern = K.can_tick or CAN.can_tick_plain
    for seed in (1, 2):
        n, bad, seen = glue_cases.compare_can_tick(1500, seed, kern)
        assert bad == 0, (seed, bad)
        assert seen == 31, seen                 # every kind of result


def test_dmp_pitch_twin_and_viper_equals_plain():
    # the IMU packet's decode and pitch in one call (docs/performance.md 10.13): the twin is
    # dmp_quat_plain then fixed.atan2_mdeg, the kernel equals the twin on the packets of
    # test_dmp_quat_viper_equals_plain (accepted and refused, both mounts)
    from firmware.fixed import atan2_mdeg

    assert (K.dmp_pitch is not None) == HAVE_VIPER
    assert (IMU.dmp_pitch is K.dmp_pitch) == HAVE_VIPER
    bad = 0
    n = 0
    for r in _dmp_packets(6000):
        for mount in (IMU.MOUNT_ALIGNED, IMU.MOUNT_BACK_VERTICAL):
            qa = array("i", [-7, -7, -7, -7])
            na = array("i", [-7, -7])
            ok = IMU.dmp_quat_plain(r, mount, qa, na)
            want = atan2_mdeg(na[0], na[1]) if ok else IMU.PITCH_BAD
            qb = array("i", [-7, -7, -7, -7])
            nb = array("i", [-7, -7])
            assert IMU.dmp_pitch_plain(r, mount, qb, nb) == want
            assert list(qa) == list(qb) and list(na) == list(nb)
            if K.dmp_pitch is not None:
                qc = array("i", [-7, -7, -7, -7])
                nc = array("i", [-7, -7])
                assert K.dmp_pitch(r, mount, qc, nc) == want, (bytes(r), mount)
                assert list(qa) == list(qc) and list(na) == list(nc), (bytes(r), mount)
            n += 1
            bad += not ok
    assert 0.1 * n < bad < 0.8 * n


def test_gate_eval_twin_equals_reference_and_viper_equals_twin():
    # the knee gate's kinematics in one call (docs/performance.md 10.15): the twin against
    # evaluate() as it was, the kernel against the twin (its scratch words are its own)
    from firmware.control import knee_gate as G
    try:
        from tests.firmware import gate_cases
    except ImportError:
        import gate_cases

    assert (K.gate_eval is not None) == HAVE_VIPER
    assert (G.gate_eval is K.gate_eval) == HAVE_VIPER
    n, bad = gate_cases.compare(3000, 11, K.gate_eval)
    assert n == 3000 and bad == 0, bad
