# DriverHw.read's every-tick glue kernel (firmware/kernels.py drive_fold) against its plain twin
# (firmware/hw.py drive_fold_plain), and the twin against a reference written the way hw.py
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
