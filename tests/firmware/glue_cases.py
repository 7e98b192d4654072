# DriverHw.read's every-tick glue (firmware/hw.py drive_fold_plain, read_fold's last step; its
# own kernel went in 10.15) against a reference written the way hw.py
# read it before 10.10 (the CanMaster's public per-drive views, the SF_* names).  Used by
# test_kernels.py (pytest, unix, wasm) and by perf_tick.py kernels (the emulated boards).
#
# The inputs: a CanMaster's whole state array random (int32 words, edge values among them:
# 0, -1, +-2**31 bounds, the ages around STALE_MS and the 2**30 - 1 saturation, every power
# state), leg flags and master flags with each summary mask bit alone and random words, held
# summary words with random SF_* bits.  After each call both sides must agree on the result,
# every word of meas[] and (unchanged) state and held words.
from array import array

from firmware import hw as HW
from firmware.control import loop as L
from firmware.control import supervisor as SV
from firmware.drivers import can_drive as CAN
try:
    from tests.firmware.lcg import Lcg
except ImportError:      # the emulated boards import the case modules from their own folder
    from lcg import Lcg

EDGE = (0, 1, -1, 2147483647, -2147483648, 0x3FFFFFFF, -0x40000000, 5, 6, 4, 8)
AGES = (0, 1, 4, 5, 6, 7, 0x3FFFFFFE, 0x3FFFFFFF)


def _flag_word(rng, masks):
    k = rng.below(4)
    if k == 0:
        return 0
    if k == 1:                                  # one bit of a summary mask alone
        m = masks[rng.below(len(masks))]
        bits = [1 << i for i in range(18) if m & (1 << i)]
        return bits[rng.below(len(bits))]
    if k == 2:                                  # one bit anywhere (in or out of the masks)
        return 1 << rng.below(18)
    return rng.below(0x40000)


def case(rng, st, hs):
    """Fill the state array st and the held words hs with one random case; returns dflags."""
    for i in range(len(st)):
        st[i] = EDGE[rng.below(len(EDGE))] if rng.below(4) == 0 else rng.i32()
    for leg in (0, 1):
        st[CAN.S_LF + leg] = _flag_word(rng, (CAN.SUM_LINK, CAN.SUM_FAULT))
        st[CAN.S_PS + leg] = CAN.PS_OPERATION_ENABLED if rng.below(2) else rng.below(9)
        st[CAN.S_AGE + leg] = AGES[rng.below(len(AGES))]
    sf = (SV.SF_IMU, SV.SF_IMU_EVENT, SV.SF_LOG, SV.SF_PILOT, SV.SF_BATT_LINK, SV.SF_BATT_ALARM)
    for j in range(HW.HS_WORDS):
        w = 0
        for b in sf:
            if rng.below(3) == 0:
                w |= b
        hs[j] = w
    return _flag_word(rng, (CAN.SUM_WARN, CAN.F_BUS_OFF))


def reference(meas, d, hs, dflags):
    """What DriverHw.read computed before drive_fold, through the CanMaster's public views."""
    meas[L.M_HIP_VEL_L] = d.vel[0]
    meas[L.M_HIP_VEL_R] = d.vel[1]
    meas[L.M_DRV_POS_L] = d.pos_mdeg[0]
    meas[L.M_DRV_POS_R] = d.pos_mdeg[1]
    meas[L.M_DRV_TQ_L] = d.torque[0]
    meas[L.M_DRV_TQ_R] = d.torque[1]
    f = hs[HW.HS_IMU] | hs[HW.HS_SLOW]
    if dflags & CAN.F_BUS_OFF:
        f |= SV.SF_BUS_OFF
    if dflags & (CAN.F_SEND_FAIL | CAN.F_TPDO_MISSING | CAN.F_RX_BACKLOG):
        f |= SV.SF_CAN_WARN
    for leg in range(2):
        lf = d.leg_flags[leg]
        if (lf & (CAN.F_HEARTBEAT_LOST | CAN.F_DRIVE_RESET)
                or d.pstate[leg] != CAN.PS_OPERATION_ENABLED or d.age_ms[leg] > CAN.STALE_MS):
            f |= SV.SF_DRIVE_LINK_L << leg
        if lf & (CAN.F_EMCY | CAN.F_DRIVE_FAULT):
            f |= SV.SF_DRIVE_FAULT_L << leg
    return f


class _Bus:
    def send(self, data, id):
        pass

    def recv(self, fifo, lst):
        return lst

    def any(self, fifo):
        return 0


def compare(n, seed, fold):
    """n random cases: fold (the kernel, or the twin) against the plain twin, and the twin
    against reference(); returns (cases, mismatches of fold, mismatches of the twin)."""
    rng = Lcg(seed)
    d = CAN.CanMaster(_Bus(), (1, 2))
    st = d._st
    hs = array("i", [0] * HW.HS_WORDS)
    ma = array("i", [0] * L.N_MEAS)
    mb = array("i", [0] * L.N_MEAS)
    mr = array("i", [0] * L.N_MEAS)
    bad = bad_ref = 0
    for i in range(n):
        dflags = case(rng, st, hs)
        for j in range(L.N_MEAS):
            v = rng.i32()
            ma[j] = v
            mb[j] = v
            mr[j] = v
        st0 = list(st)
        hs0 = list(hs)
        a = HW.drive_fold_plain(ma, st, hs, dflags)
        b = fold(mb, st, hs, dflags)
        r = reference(mr, d, hs, dflags)
        if a != b or list(ma) != list(mb) or list(st) != st0 or list(hs) != hs0:
            bad += 1
        if a != r or list(ma) != list(mr):
            bad_ref += 1
    return n, bad, bad_ref


# ---- 10.13: read_fold (the encoders' common path + every summary fold of DriverHw.read) ------
def _enc_cases():
    try:
        from tests.firmware import enc_cases
    except ImportError:      # the emulated boards import the case modules from their own folder
        import enc_cases
    return enc_cases


def read_fold_reference(meas, encs, d, hs, mask, dflags, E):
    """What DriverHw.read did before read_fold (10.12's code), over lists: each encoder of
    mask bits 0..3 read by enc_cases.reference (the AS5048A rules, no shared code); one that
    needs the full path ends the call (-1 - i, -5 - i); then the fold as read() wrote it
    (hip bits and events, the knees' held words kenc_sf / kenc_ev as hs[2] / hs[3]) and
    reference() above for the drives (the CanMaster's views).  encs: (state list, Bus)."""
    from firmware.drivers import as5048a as A

    for i in range(4):
        if mask & (1 << i):
            s, bus = encs[i]
            c, _ = E.reference(s, bus.rx, bus.t)
            if c == A.R_FULL:
                return -1 - i
            if c == A.R_BAD_WORD:
                return -5 - i
    flags = 0
    ev = 0
    for i in (0, 1):
        if mask & (16 << i):
            s = encs[i][0]
            meas[L.M_HIP_L + i] = s[A.S_MDEG]
            ef = s[A.S_FLAGS]
            if ef & (A.F_STALE | A.F_DIAG_OCF | A.F_DIAG_COF | A.F_NO_DIAG):
                flags |= SV.SF_HIP_ENC_L << i
            ev |= ef & (A.F_PARITY | A.F_ERROR_FLAG | A.F_LINE | A.F_FROZEN)
    for leg in (0, 1):
        if mask & (64 << leg):
            s = encs[2 + leg][0]
            meas[L.M_KNEE_L + leg] = s[A.S_MDEG]
            ef = s[A.S_FLAGS]
            bit = SV.SF_KNEE_ENC_L << leg
            f = hs[2] & ~bit
            if ef & (A.F_STALE | A.F_DIAG_OCF | A.F_DIAG_COF | A.F_NO_DIAG):
                f |= bit
            hs[2] = f
            bit = 1 << leg
            f = hs[3] & ~bit
            if ef & (A.F_PARITY | A.F_ERROR_FLAG | A.F_LINE | A.F_FROZEN):
                f |= bit
            hs[3] = f
    if ev or hs[3]:
        flags |= SV.SF_ENC_EVENT
    flags |= hs[2]
    return flags | reference(meas, d, hs, dflags)


def compare_read_fold(n, seed, fold):
    """n random cases: fold (the kernel, or the twin) against hw.read_fold_plain, and the twin
    against read_fold_reference.  Each case: four encoder states and MISO words from
    enc_cases (every path of the common read), a random read mask and fold mask, a CanMaster
    state from case(), random held words.  Both sides must agree on the result, every word of
    meas[], of the four encoder states, of the drive state and of hs[], the bus calls and rx.
    Returns (cases, mismatches of fold, mismatches of the twin, results < 0 seen)."""
    from firmware.drivers import as5048a as A

    E = _enc_cases()
    rng = Lcg(seed)
    d = CAN.CanMaster(_Bus(), (1, 2))
    st = d._st
    sides = []
    for k in range(3):
        encs = [(array("i", [0] * A.S_WORDS), E.Bus()) for _ in range(4)]
        sides.append(encs)
    hs = [array("i", [0] * HW.HS_WORDS) for _ in range(2)]
    ms = [array("i", [0] * L.N_MEAS) for _ in range(3)]
    bad = bad_ref = neg = 0
    for i in range(n):
        h0 = array("i", [0] * HW.HS_WORDS)
        dflags = case(rng, st, h0)
        h0[HW.HS_KENC_SF] = rng.below(4) << 2
        h0[HW.HS_KENC_EV] = rng.below(4)
        h0[HW.HS_DFLAGS] = dflags
        words = []
        s0 = array("i", [0] * A.S_WORDS)
        for e in range(4):
            w = E._word(rng, rng.below(16384))
            E._state(rng, s0, w)
            if rng.below(2):
                s0[A.S_BUSY] = 0           # the common path more often than the full one
                s0[A.S_PRIMED] = 1
                if s0[A.S_LEFT] == 0:
                    s0[A.S_LEFT] = 7
            for side in sides:
                for k in range(A.S_WORDS):
                    side[e][0][k] = s0[k]
            words.append(w)
        r = rng.below(4)
        mask = (0x33, 0x77, 0xBB, rng.below(256))[r]
        for side in sides:
            for e in range(4):
                b = side[e][1]
                b.word = words[e]
                b.log = []
                b.rx[0] = 0xA5
                b.rx[1] = 0x5A
        for j in range(L.N_MEAS):
            v = rng.i32()
            for m in ms:
                m[j] = v
        for h in hs:
            for j in range(HW.HS_WORDS):
                h[j] = h0[j]
        st0 = list(st)

        def tab(encs):
            t = []
            for s, b in encs:
                t.append(s)
                t.append(b.t)
            t.append(st)
            return tuple(t)

        a = fold(ms[0], tab(sides[0]), mask, hs[0])
        b = HW.read_fold_plain(ms[1], tab(sides[1]), mask, hs[1])
        ref_encs = [(list(s), bus) for s, bus in sides[2]]
        hr = list(h0)
        rr = read_fold_reference(ms[2], ref_encs, d, hr, mask, dflags, E)
        if b < 0:
            neg += 1
        same = a == b and list(ms[0]) == list(ms[1]) and list(hs[0]) == list(hs[1])
        for e in range(4):
            ea, eb = sides[0][e], sides[1][e]
            same = same and list(ea[0]) == list(eb[0]) and ea[1].log == eb[1].log
            same = same and ea[1].rx == eb[1].rx
        if not same or list(st) != st0:
            bad += 1
        if b < 0:
            # a read left for the full path: only the reads before it count
            okr = rr == b
        else:
            okr = rr == b and list(ms[2]) == list(ms[1]) and hr == list(hs[1])
        for e in range(4):
            okr = okr and ref_encs[e][0] == list(sides[1][e][0])
            okr = okr and sides[2][e][1].log == sides[1][e][1].log
        if not okr:
            bad_ref += 1
    return n, bad, bad_ref, neg


# ---- 10.13: can_tick (CanMaster.tick's drain + post + bus state + pack in one call) ----------
_CWS = (0x0000, 0x0002, 0x0006, 0x0007, 0x000F, 0x0080)
_TQ_EDGES = (0, 1, -1, 41900, -41900, 152000, -152000, 152001, -152001, 2147483647,
             -2147483647, -2147483648, 4190, -4190, 2095, -2095, 209, -210)


def _tick_frames(rng, k):
    # k frames (cob, dlc, data) of the two known nodes (5, 6) and unknown ones: TPDO1 / TPDO2 /
    # EMCY / heartbeat / SDO / RPDO / SYNC, every dlc, edge bytes
    fns = (0x180, 0x280, 0x180, 0x280, 0x080, 0x700, 0x580, 0x200, 0x000)
    nodes = (5, 6, 5, 6, 7, 0, 0x7F)
    edge = (0x00, 0xFF, 0x80, 0x7F, 0x3F, 0x40, 0xBF, 0xC0, 0x01, 0x37, 0x27)
    out = []
    for _ in range(k):
        cob = fns[rng.below(len(fns))] | nodes[rng.below(len(nodes))]
        dlc = 8 if rng.below(4) else rng.below(9)
        d = bytearray(8)
        for j in range(8):
            d[j] = edge[rng.below(len(edge))] if rng.below(2) else rng.below(256)
        out.append((cob, dlc, d))
    return out


class _State:
    def __init__(self):
        self.v = 0

    def get(self):
        return self.v


def compare_can_tick(n, seed, kern):
    """n rounds of can_tick: kern (the kernel, or the twin) against can_drive.can_tick_plain,
    each side with its own FakeCAN fed the same frames (0..24 a round: the 16-frame limit and
    the backlog test), random per-drive words in the tick's ranges, every phase / sync /
    heartbeat-timeout / enable_req word, torques at the edges and beyond, the bus state
    BUS_OFF at times, and for a result -4 - rest the CiA 402 controlword the caller would set
    (then the second call).  Every result, the bytes of every frame handed back, every state
    word and the RPDO1 buffer must agree.  Returns (rounds, mismatches, a bitmask of the
    results seen: 1 dispatch, 2 idle, 4 bus off, 8 send, 16 rest)."""
    from hil_bench.stand_ins.chips.stub_cia402 import FakeCAN

    rng = Lcg(seed)
    sides = []
    for k in range(2):
        m = CAN.CanMaster(_Bus(), (5, 6))
        can = FakeCAN(depth=32)
        d = bytearray(8)
        mv = memoryview(d)
        bs = _State()
        buf = bytearray(8)
        sides.append((m._st, m, can, d, [0, False, 0, mv], (can.any, can.recv, mv, bs.get, buf),
                      bs, buf))
    bad = 0
    seen = 0
    rated = 419
    for i in range(n):
        if i % 100 == 0:
            rated = (419, 1, 7, 1000, 32767)[(i // 100) % 5]
            for s in sides:
                s[1]._set_scaling(rated)
        w = {}
        for leg in (0, 1):
            w[CAN.S_PS + leg] = rng.below(9) if rng.below(4) == 0 else CAN.PS_OPERATION_ENABLED
            w[CAN.S_LF + leg] = rng.below(0x40000) if rng.below(4) == 0 else 0
            w[CAN.S_GOT + leg] = rng.below(4)
            w[CAN.S_AGE + leg] = (0x3FFFFFFF, 0x3FFFFFFE)[rng.below(2)] if rng.below(30) == 0 \
                else rng.below(8)
            w[CAN.S_HBA + leg] = (0x3FFFFFFF, 0x3FFFFFFE)[rng.below(2)] if rng.below(30) == 0 \
                else rng.below(200)
            w[CAN.S_LOST + leg] = 0x3FFFFFFF - rng.below(4) if rng.below(30) == 0 \
                else rng.below(1000)
            w[CAN.S_HBL + leg] = rng.below(5)
            w[CAN.S_FR + leg] = rng.below(3) if rng.below(8) == 0 else 0
            w[CAN.S_CWX + leg] = _CWS[rng.below(6)] if rng.below(8) == 0 else CAN.CW_NONE
        w[CAN.S_RUN] = 0 if rng.below(6) == 0 else 1
        w[CAN.S_SYNC] = rng.below(2)
        w[CAN.S_HBT] = (0, 150, 150, 1, rng.below(300))[rng.below(5)]
        w[CAN.S_ENREQ] = (0, 1, 1, 1, 2)[rng.below(5)]
        for t in (CAN.S_T0, CAN.S_T1):
            w[t] = _TQ_EDGES[rng.below(len(_TQ_EDGES))] if rng.below(2) else \
                rng.i32() >> rng.below(24)
        w[CAN.S_NRX] = 0 if rng.below(4) else rng.below(17)
        w[CAN.S_STEP] = 0
        frames = _tick_frames(rng, rng.below(25))
        bus = 4 if rng.below(8) == 0 else 0
        cws = (_CWS[rng.below(6)], _CWS[rng.below(6)])
        outs = []
        for st, m, can, d, rx, io, bs, buf in sides:
            for j in w:
                st[j] = w[j]
            for cob, dlc, data in frames:
                can.deliver(cob, data, dlc)
            bs.v = bus
            out = []
            f = kern if len(outs) == 0 else CAN.can_tick_plain
            r = f(st, d, rx, io)
            while r > 0:
                out.append(r)
                out.append(bytes(d[:r >> 12]))
                r = f(st, d, rx, io)
            out.append(r)
            if r <= -4:
                rest = -4 - r
                if rest & 1:
                    st[CAN.S_CWX] = cws[0]
                if rest & 2:
                    st[CAN.S_CWX + 1] = cws[1]
                out.append(f(st, d, rx, io))
            while can.count:                      # the frames beyond 16: not the next round's
                rx[3] = io[2]
                can.recv(0, rx)
            outs.append(out)
        a, b = sides[0], sides[1]
        if outs[0] != outs[1] or list(a[0]) != list(b[0]) or a[7] != b[7]:
            bad += 1
        r = outs[1]
        for x in r:
            if isinstance(x, int):
                seen |= 1 if x > 0 else 2 if x == -1 else 4 if x == -2 else 8 if x == -3 else 16
    return n, bad, seen
