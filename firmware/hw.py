# The hardware layer: the real drivers behind the control loop's five calls.
#
#   tick side:       read(meas), actuate(out), pop_event(), log(loop)   (allocation-free)
#   background side: background()                                       (may allocate)
#
# The same class runs on a board (firmware/board.py builds the drivers on `machine` buses) and
# on the bench (hil_bench builds them on bus look-alikes wired to device twins).  It also
# implements the BLE link's app handler (get/set parameters, status) on top of the loop's
# all-or-nothing parameter staging and the A/B parameter store.
from array import array

from firmware.compat import const
from firmware import params as P
from firmware.control import loop as L
from firmware.control.fsm import FAULT, is_active
from firmware.drivers import as5048a as ENC
from firmware.drivers import mpu9250 as IMU
from firmware.drivers import stepper as STP
from firmware.drivers import can_drive as CAN
from firmware.drivers import sdlog as SD
from firmware.drivers import feedback as FB
from firmware.drivers import battery as BAT
from firmware.control import supervisor as SV
from firmware import kernels as _K

# Encoder order in `encoders`.
HIP_L = const(0)
HIP_R = const(1)
KNEE_L = const(2)
KNEE_R = const(3)

# Summary bits in meas[M_SENSOR_FLAGS]: defined with the supervisor that reads them
# (firmware/control/supervisor.py SF_*, per leg where the reaction is per leg); the detail stays
# in each driver's own flags.  Which of them trip, and how, is the supervisor's decision
# (docs/safety.md).  Group masks, for readers of the flags:
SF_HIP_ENC = const(0x000003)     # SF_HIP_ENC_L | SF_HIP_ENC_R
SF_KNEE_ENC = const(0x00000C)
SF_IMU = const(0x000020)
SF_DRIVE = const(0x000F80)       # link L/R, fault L/R, bus-off
SF_KNEE_LOCK = const(0x006000)
TRIP_MASK = const(0x41EFAF)      # the bits that can lead to a trip (docs/safety.md)

_ENC_BAD = const(0x1308)     # F_STALE | F_DIAG_OCF | F_DIAG_COF | F_NO_DIAG
_ENC_EVENT = const(0x0017)   # F_PARITY | F_ERROR_FLAG | F_LINE | F_FROZEN
_IMU_EVENT = const(0x00F0)   # F_OVERFLOW | F_CORRUPT | F_MISALIGNED | F_RESETTING
_DRV_LINK = const(0x0404)    # per leg: CAN.SUM_LINK (the drive's own summary masks)
_DRV_FAULT = const(0x0210)   # per leg: CAN.SUM_FAULT
_CAN_WARN = const(0x2000A)   # CAN.SUM_WARN
_STP_DRV = const(0x0507)     # F_RESET | F_DRIVER_ERROR | F_OT | F_NO_RESPONSE | F_INIT_FAILED
_SD_BAD = const(0x000F)      # F_WRITE_ERROR | F_FULL | F_READ_ERROR | F_OVERFLOW

# The slot schedule of the tick (docs/performance.md §10, tests/firmware/test_slots.py).
# Every tick runs the hip loop: both hip encoders, the drive feedback and the torque RPDOs +
# SYNC (actuate), spline, PD, the log record, and the knee clutches while they move (their lock
# state machine counts move time in polls).  Everything else runs at the rate its physics
# needs, in one slot of a 10-tick frame, and no tick runs more than one slot.  Between its
# slots a group's summary bits (and its meas[] fields) hold their last value.
SLOT_FRAME = const(10)
_HALF_FRAME = const(5)
SLOT_IMU = const(0)          # slots 0, 5: IMU FIFO poll (the DMP writes at 200 Hz)
SLOT_KNEE_ENC_L = const(1)   # slots 1, 6: left knee encoder, 200 Hz
SLOT_KNEE_ENC_R = const(2)   # slots 2, 7: right knee encoder, 200 Hz
SLOT_CLUTCH_L = const(3)     # slot 3: resting left clutch poll, 100 Hz
SLOT_SLOW = const(4)         # slot 4: battery age, SD-log and pilot-link flags, 100 Hz
SLOT_CLUTCH_R = const(8)     # slot 8: resting right clutch poll, 100 Hz
# slot 9: the hip encoders' interleaved DIAG reads (the knees' come in their own slots).  A hip
# encoder is read every tick and its DIAG frame comes every DIAG_PERIOD = 50 reads, a multiple of
# the frame: its stagger fixes the slot it falls in.  With the hips at 0 and 12 (i * 12, before
# 10.13) the left hip's DIAG read fell in slot 0, on the IMU packet: those ticks were the
# session's dearest 1 %.  Hips: slot 9, 10 ticks apart; knees (read in their slots): as before.
_DIAG_STAGGER = (9, 19, 24, 36)
# The table as data (slot -> work), for the test and the docs:
SLOTS = (
    (0, "imu"), (1, "knee_enc_l"), (2, "knee_enc_r"), (3, "clutch_l"), (4, "slow"),
    (5, "imu"), (6, "knee_enc_l"), (7, "knee_enc_r"), (8, "clutch_r"), (9, "hip_diag"),
)

# Local copies of the other modules' constants used by the tick side: on MicroPython a
# const() is folded into the bytecode, a module attribute costs two dictionary lookups per use
# (docs/performance.md §6).  _check_copies() proves at import that they match their modules.
_BAT_F_ALARM = const(16)
_BAT_F_LINK_BAD = const(9)
_CAN_F_BUS_OFF = const(1)
_CAN_PS_OPERATION_ENABLED = const(4)
_CAN_STALE_MS = const(5)
_ENC_S_FLAGS = const(0)
_ENC_R_FULL = const(-2)
_ENC_R_BAD_WORD = const(-3)
_ENC_S_MDEG = const(2)
_CAN_S_AGE = const(12)
_CAN_S_LF = const(16)
_CAN_S_POS = const(8)
_CAN_S_PS = const(2)
_CAN_S_TQ = const(4)
_CAN_S_VEL = const(10)
_FB_CUE_FAULT = const(8)
_FB_CUE_STATE_ACTIVE = const(3)
_FB_CUE_STATE_STATIC = const(4)
_IMU_F_NOT_READY = const(1)
_IMU_F_STALE = const(8)
_IMU_S_FLAGS = const(0)
_IMU_S_PITCH = const(5)
_L_M_BATTERY_PCT = const(13)
_L_M_BATT_TEMP = const(15)
_L_M_DRV_POS_L = const(7)
_L_M_DRV_POS_R = const(8)
_L_M_DRV_TQ_L = const(9)
_L_M_DRV_TQ_R = const(10)
_L_M_HIP_L = const(0)
_L_M_HIP_R = const(1)
_L_M_HIP_VEL_L = const(5)
_L_M_HIP_VEL_R = const(6)
_L_M_KNEE_L = const(2)
_L_M_KNEE_LOCKED = const(11)
_L_M_KNEE_R = const(3)
_L_M_PITCH = const(4)
_L_M_SENSOR_FLAGS = const(12)
_L_M_TICK_US = const(14)
_L_O_CUE = const(7)
_L_O_KNEE_CMD = const(4)
_L_O_REF_L = const(2)
_L_O_REF_R = const(3)
_L_O_STATE = const(5)
_L_O_SWING = const(6)
_L_O_TAU_L = const(0)
_L_O_TAU_R = const(1)
_SD_I_BUTTONS = const(22)
_SD_I_DRIVE_POS_L = const(15)
_SD_I_DRIVE_POS_R = const(16)
_SD_I_DRIVE_TORQUE_L = const(19)
_SD_I_DRIVE_TORQUE_R = const(20)
_SD_I_DRIVE_VEL_L = const(17)
_SD_I_DRIVE_VEL_R = const(18)
_SD_I_EVENT = const(23)
_SD_I_FAULTS = const(24)
_SD_I_HIP_L = const(6)
_SD_I_HIP_R = const(7)
_SD_I_HIP_REF_L = const(11)
_SD_I_HIP_REF_R = const(12)
_SD_I_KNEE_L = const(8)
_SD_I_KNEE_LOCK_L = const(4)
_SD_I_KNEE_LOCK_R = const(5)
_SD_I_KNEE_R = const(9)
_SD_I_PARAM_SEQ = const(25)
_SD_I_PITCH = const(10)
_SD_I_STATE = const(2)
_SD_I_SWING = const(3)
_SD_I_TICK = const(0)
_SD_I_TICK_US = const(21)
_SD_I_TIME_MS = const(1)
_SD_I_TORQUE_CMD_L = const(13)
_SD_I_TORQUE_CMD_R = const(14)
_STP_F_OTPW = const(8)
_STP_S_LOCK = const(0)
_STP_S_FLAGS = const(1)
_STP_LOCKED = const(2)
_STP_LOCKING = const(1)
_STP_LOCK_FAULT = const(4)
_STP_UNLOCKING = const(3)
_STP_UNLOCKED = const(0)
_SV_SF_BATT_ALARM = const(0x400000)
_SV_SF_BATT_LINK = const(0x200000)
_SV_SF_BUS_OFF = const(0x800)
_SV_SF_CAN_WARN = const(0x1000)
_SV_SF_DRIVE_FAULT_L = const(0x200)
_SV_SF_DRIVE_LINK_L = const(128)
_SV_SF_ENC_EVENT = const(16)
_SV_SF_HIP_ENC_L = const(1)
_SV_SF_IMU = const(32)
_SV_SF_IMU_EVENT = const(64)
_SV_SF_KNEE_DRV_L = const(0x8000)
_SV_SF_KNEE_LOCK_L = const(0x2000)
_SV_SF_KNEE_WARN = const(0x20000)
_SV_SF_LOG = const(0x40000)
_SV_SF_PILOT = const(0x80000)


# The log record's fields copied from meas[] and out[] (record index, source index), as bytes;
# _LOG_MAP below joins them for sdlog.sd_put (DriverHw.log)
_LOG_FROM_MEAS = bytes((
    _SD_I_HIP_L, _L_M_HIP_L, _SD_I_HIP_R, _L_M_HIP_R, _SD_I_KNEE_L, _L_M_KNEE_L,
    _SD_I_KNEE_R, _L_M_KNEE_R, _SD_I_PITCH, _L_M_PITCH,
    _SD_I_DRIVE_POS_L, _L_M_DRV_POS_L, _SD_I_DRIVE_POS_R, _L_M_DRV_POS_R,
    _SD_I_DRIVE_VEL_L, _L_M_HIP_VEL_L, _SD_I_DRIVE_VEL_R, _L_M_HIP_VEL_R,
    _SD_I_DRIVE_TORQUE_L, _L_M_DRV_TQ_L, _SD_I_DRIVE_TORQUE_R, _L_M_DRV_TQ_R))
N_LOG_FROM_MEAS = const(11)
# (state and swing: the loop stores fsm.state / fsm.swing into out[] every tick, the boot path
# included, and nothing in the tick changes them after that store)
_LOG_FROM_OUT = bytes((
    _SD_I_HIP_REF_L, _L_O_REF_L, _SD_I_HIP_REF_R, _L_O_REF_R,
    _SD_I_TORQUE_CMD_L, _L_O_TAU_L, _SD_I_TORQUE_CMD_R, _L_O_TAU_R,
    _SD_I_STATE, _L_O_STATE, _SD_I_SWING, _L_O_SWING))
N_LOG_FROM_OUT = const(6)


def gather_log_plain(dst, meas, out, pairs):
    """dst[pairs[i]] = meas[pairs[i + 1]] (out[pairs[i + 1] & 0x7F] where bit 7 is set) for
    each byte pair up to the 0xFF that ends pairs (sdlog.sd_put's first step; the reference of
    its test, and log()'s path for a loop never attach()ed)."""
    i = 0
    while pairs[i] != 0xFF:
        j = pairs[i + 1]
        if j & 0x80:
            dst[pairs[i]] = out[j & 0x7F]
        else:
            dst[pairs[i]] = meas[j]
        i += 2


# Both maps as one (out sources with bit 7 set, 0xFF at the end): one kernel call per record
_LOG_MAP = _LOG_FROM_MEAS + bytes([_LOG_FROM_OUT[i] | (0x80 if i & 1 else 0)
                                   for i in range(len(_LOG_FROM_OUT))]) + b"\xff"


# Summary bits held between their slots (each group's verdict from its last slot), words of
# DriverHw._hs: drive_fold_plain ORs them into the tick's flags together with the drives' bits.
HS_IMU = const(0)            # SF_IMU | SF_IMU_EVENT from the last IMU slot
HS_SLOW = const(1)           # SF_LOG | SF_PILOT | SF_BATT_* from the last slow slot
HS_KENC_SF = const(2)        # SF_KNEE_ENC_L / _R from each knee encoder's last slot
HS_KENC_EV = const(3)        # bit leg: that knee encoder's last read had an event (SF_ENC_EVENT)
HS_DFLAGS = const(4)         # the CAN master's flags, copied in by read() (not held: every tick)
HS_WORDS = const(5)

# read_fold's mask: bits 0..3 the encoders (HIP_L .. KNEE_R) still to read, bits 4..7 the
# encoders read this tick (folded); its results below 0: a read that needs the full path
_RF_HIPS = const(0x33)       # both hips: read and fold
_RF_FOLD = const(4)          # shift from a read bit to its fold bit


def drive_fold_plain(meas, st, hs, dflags):
    """read_fold_plain's last step (kernels.read_fold has it written out; the kernel of its
    own went in 10.15, unused since 10.13), the tick's every-tick glue: the drive
    feedback (CanMaster._st: velocity, position, torque of both drives) into meas[], and the
    summary bits: the held words hs[HS_*], bus-off and the CAN warnings from the master's
    flags `dflags`, and per drive link (CAN.SUM_LINK leg flags, a power state other than
    Operation enabled, a statusword older than STALE_MS) and fault (CAN.SUM_FAULT).  Returns
    the summary bits."""
    meas[_L_M_HIP_VEL_L] = st[_CAN_S_VEL]
    meas[_L_M_HIP_VEL_R] = st[_CAN_S_VEL + 1]
    meas[_L_M_DRV_POS_L] = st[_CAN_S_POS]
    meas[_L_M_DRV_POS_R] = st[_CAN_S_POS + 1]
    meas[_L_M_DRV_TQ_L] = st[_CAN_S_TQ]
    meas[_L_M_DRV_TQ_R] = st[_CAN_S_TQ + 1]
    f = hs[HS_IMU] | hs[HS_SLOW]
    if dflags & _CAN_F_BUS_OFF:
        f |= _SV_SF_BUS_OFF
    if dflags & _CAN_WARN:
        f |= _SV_SF_CAN_WARN
    for leg in range(2):
        lf = st[_CAN_S_LF + leg]
        if (lf & _DRV_LINK or st[_CAN_S_PS + leg] != _CAN_PS_OPERATION_ENABLED
                or st[_CAN_S_AGE + leg] > _CAN_STALE_MS):
            f |= _SV_SF_DRIVE_LINK_L << leg
        if lf & _DRV_FAULT:
            f |= _SV_SF_DRIVE_FAULT_L << leg
    return f


def read_fold_plain(meas, tab, mask, hs):
    """The plain twin of kernels.read_fold: DriverHw.read's encoders and summary bits in one
    call.  tab = (s0, bus0, .. s3, bus3, drive_st): each encoder's AS5048A state array (S_*)
    and bus tuple (AS5048A._bus), in the order HIP_L, HIP_R, KNEE_L, KNEE_R, then
    CanMaster._st.  For each encoder in mask bits 0..3 the common path of its read()
    (as5048a.enc_read_plain); one that needs the driver's full path returns -1 - i (R_FULL)
    or -5 - i (R_BAD_WORD) at once, and the caller finishes it (AS5048A.resume) and calls
    again without the bits <= i.  Then the encoders of mask bits 4..7 folded: the angles into
    meas[M_HIP_L + i], the hips' SF_HIP_ENC_* bits, the knees' held bits hs[HS_KENC_SF] and
    hs[HS_KENC_EV], SF_ENC_EVENT; and drive_fold_plain with the master's flags hs[HS_DFLAGS].
    Returns the summary bits."""
    i = 0
    while i < 4:
        if mask & (1 << i):
            bus = tab[i + i + 1]
            c = ENC.enc_read_plain(tab[i + i], bus[3], bus)
            if c == ENC.R_FULL:
                return -1 - i
            if c == ENC.R_BAD_WORD:
                return -5 - i
        i += 1
    f = 0
    ev = 0
    for i in range(4):
        if mask & (1 << (i + _RF_FOLD)):
            s = tab[i + i]
            meas[_L_M_HIP_L + i] = s[_ENC_S_MDEG]
            ef = s[_ENC_S_FLAGS]
            if i < 2:
                if ef & _ENC_BAD:
                    f |= _SV_SF_HIP_ENC_L << i
                ev |= ef & _ENC_EVENT
            else:
                b = _SV_SF_HIP_ENC_L << i
                k = hs[HS_KENC_SF] & ~b
                if ef & _ENC_BAD:
                    k |= b
                hs[HS_KENC_SF] = k
                b = 1 << (i - KNEE_L)
                k = hs[HS_KENC_EV] & ~b
                if ef & _ENC_EVENT:
                    k |= b
                hs[HS_KENC_EV] = k
    if ev or hs[HS_KENC_EV]:
        f |= _SV_SF_ENC_EVENT
    f |= hs[HS_KENC_SF]
    return f | drive_fold_plain(meas, tab[8], hs, hs[HS_DFLAGS])


def _check_copies():
    # read() tests "moving" as lock_state & 1: only LOCKING and UNLOCKING are odd
    for v in (STP.UNLOCKED, STP.LOCKING, STP.LOCKED, STP.UNLOCKING, STP.LOCK_FAULT):
        if (v & 1) != (v == STP.LOCKING or v == STP.UNLOCKING):
            raise ImportError("hw: the stepper's lock states changed parity")
    for copy, orig in (
        (_BAT_F_ALARM, BAT.F_ALARM),
        (_BAT_F_LINK_BAD, BAT.F_LINK_BAD),
        (_CAN_F_BUS_OFF, CAN.F_BUS_OFF),
        (_CAN_PS_OPERATION_ENABLED, CAN.PS_OPERATION_ENABLED),
        (_CAN_STALE_MS, CAN.STALE_MS),
        (_ENC_S_FLAGS, ENC.S_FLAGS),
        (_ENC_R_FULL, ENC.R_FULL),
        (_ENC_R_BAD_WORD, ENC.R_BAD_WORD),
        (_ENC_S_MDEG, ENC.S_MDEG),
        (_CAN_S_AGE, CAN.S_AGE),
        (_CAN_S_LF, CAN.S_LF),
        (_CAN_S_POS, CAN.S_POS),
        (_CAN_S_PS, CAN.S_PS),
        (_CAN_S_TQ, CAN.S_TQ),
        (_CAN_S_VEL, CAN.S_VEL),
        (_DRV_LINK, CAN.SUM_LINK),
        (_DRV_FAULT, CAN.SUM_FAULT),
        (_CAN_WARN, CAN.SUM_WARN),
        (_FB_CUE_FAULT, FB.CUE_FAULT),
        (_FB_CUE_STATE_ACTIVE, FB.CUE_STATE_ACTIVE),
        (_FB_CUE_STATE_STATIC, FB.CUE_STATE_STATIC),
        (_IMU_F_NOT_READY, IMU.F_NOT_READY),
        (_IMU_F_STALE, IMU.F_STALE),
        (_IMU_S_FLAGS, IMU.S_FLAGS),
        (_IMU_S_PITCH, IMU.S_PITCH),
        (_L_M_BATTERY_PCT, L.M_BATTERY_PCT),
        (_L_M_BATT_TEMP, L.M_BATT_TEMP),
        (_L_M_DRV_POS_L, L.M_DRV_POS_L),
        (_L_M_DRV_POS_R, L.M_DRV_POS_R),
        (_L_M_DRV_TQ_L, L.M_DRV_TQ_L),
        (_L_M_DRV_TQ_R, L.M_DRV_TQ_R),
        (_L_M_HIP_L, L.M_HIP_L),
        (_L_M_HIP_R, L.M_HIP_R),
        (_L_M_HIP_VEL_L, L.M_HIP_VEL_L),
        (_L_M_HIP_VEL_R, L.M_HIP_VEL_R),
        (_L_M_KNEE_L, L.M_KNEE_L),
        (_L_M_KNEE_LOCKED, L.M_KNEE_LOCKED),
        (_L_M_KNEE_R, L.M_KNEE_R),
        (_L_M_PITCH, L.M_PITCH),
        (_L_M_SENSOR_FLAGS, L.M_SENSOR_FLAGS),
        (_L_M_TICK_US, L.M_TICK_US),
        (_L_O_CUE, L.O_CUE),
        (_L_O_KNEE_CMD, L.O_KNEE_CMD),
        (_L_O_REF_L, L.O_REF_L),
        (_L_O_REF_R, L.O_REF_R),
        (_L_O_STATE, L.O_STATE),
        (_L_O_SWING, L.O_SWING),
        (_L_O_TAU_L, L.O_TAU_L),
        (_L_O_TAU_R, L.O_TAU_R),
        (_SD_I_BUTTONS, SD.I_BUTTONS),
        (_SD_I_DRIVE_POS_L, SD.I_DRIVE_POS_L),
        (_SD_I_DRIVE_POS_R, SD.I_DRIVE_POS_R),
        (_SD_I_DRIVE_TORQUE_L, SD.I_DRIVE_TORQUE_L),
        (_SD_I_DRIVE_TORQUE_R, SD.I_DRIVE_TORQUE_R),
        (_SD_I_DRIVE_VEL_L, SD.I_DRIVE_VEL_L),
        (_SD_I_DRIVE_VEL_R, SD.I_DRIVE_VEL_R),
        (_SD_I_EVENT, SD.I_EVENT),
        (_SD_I_FAULTS, SD.I_FAULTS),
        (_SD_I_HIP_L, SD.I_HIP_L),
        (_SD_I_HIP_R, SD.I_HIP_R),
        (_SD_I_HIP_REF_L, SD.I_HIP_REF_L),
        (_SD_I_HIP_REF_R, SD.I_HIP_REF_R),
        (_SD_I_KNEE_L, SD.I_KNEE_L),
        (_SD_I_KNEE_LOCK_L, SD.I_KNEE_LOCK_L),
        (_SD_I_KNEE_LOCK_R, SD.I_KNEE_LOCK_R),
        (_SD_I_KNEE_R, SD.I_KNEE_R),
        (_SD_I_PARAM_SEQ, SD.I_PARAM_SEQ),
        (_SD_I_PITCH, SD.I_PITCH),
        (_SD_I_STATE, SD.I_STATE),
        (_SD_I_SWING, SD.I_SWING),
        (_SD_I_TICK, SD.I_TICK),
        (_SD_I_TICK_US, SD.I_TICK_US),
        (_SD_I_TIME_MS, SD.I_TIME_MS),
        (_SD_I_TORQUE_CMD_L, SD.I_TORQUE_CMD_L),
        (_SD_I_TORQUE_CMD_R, SD.I_TORQUE_CMD_R),
        (_STP_F_OTPW, STP.F_OTPW),
        (_STP_S_LOCK, STP.S_LOCK),
        (_STP_S_FLAGS, STP.S_FLAGS),
        (_STP_LOCKED, STP.LOCKED),
        (_STP_LOCKING, STP.LOCKING),
        (_STP_LOCK_FAULT, STP.LOCK_FAULT),
        (_STP_UNLOCKING, STP.UNLOCKING),
        (_STP_UNLOCKED, STP.UNLOCKED),
        (_SV_SF_BATT_ALARM, SV.SF_BATT_ALARM),
        (_SV_SF_BATT_LINK, SV.SF_BATT_LINK),
        (_SV_SF_BUS_OFF, SV.SF_BUS_OFF),
        (_SV_SF_CAN_WARN, SV.SF_CAN_WARN),
        (_SV_SF_DRIVE_FAULT_L, SV.SF_DRIVE_FAULT_L),
        (_SV_SF_DRIVE_LINK_L, SV.SF_DRIVE_LINK_L),
        (_SV_SF_ENC_EVENT, SV.SF_ENC_EVENT),
        (_SV_SF_HIP_ENC_L, SV.SF_HIP_ENC_L),
        (_SV_SF_IMU, SV.SF_IMU),
        (_SV_SF_IMU_EVENT, SV.SF_IMU_EVENT),
        (_SV_SF_KNEE_DRV_L, SV.SF_KNEE_DRV_L),
        (_SV_SF_KNEE_LOCK_L, SV.SF_KNEE_LOCK_L),
        (_SV_SF_KNEE_WARN, SV.SF_KNEE_WARN),
        (_SV_SF_LOG, SV.SF_LOG),
        (_SV_SF_PILOT, SV.SF_PILOT),
    ):
        if copy != orig:
            raise ImportError("hw: a local constant copy is out of date")


_check_copies()


class DriverHw:
    def __init__(self, encoders, imu, knees, drives, sdlog, link=None, cue=None,
                 store=None, ticks_us=None, battery=None, deadline_ticks_us=None):
        self.enc = encoders            # 4 x AS5048A: hip L, hip R, knee L, knee R
        self.imu = imu                 # MPU9250
        self.knees = knees             # 2 x TMC5130 (left, right)
        self.drives = drives           # CanMaster for the two hip drives
        self.sd = sdlog                # SdLog
        self.link = link               # BleLink (may be None on a bench without BLE)
        self.cue = cue                 # Feedback (may be None)
        self.store = store             # ParamStore (may be None: nothing persisted)
        self.battery = battery         # SmartBattery (may be None: reported as 100 %)
        self.loop = None
        self.ready = 0                 # set by background() once the drives are enabled
        self.rec = array("i", [0] * SD.N_FIELDS)
        self._slot = SLOT_FRAME - 1    # slot of the last tick (SLOTS); the first tick is 0
        self._hs = array("i", [0] * HS_WORDS)   # summary bits held between their slots
        self._hs[HS_IMU] = _SV_SF_IMU
        imu.set_poll_ms(_HALF_FRAME)   # the IMU is polled every 5 ms: its ages count ms
        for i in range(4):
            # DIAG frames (every DIAG_PERIOD reads) spread over different ticks, the hips'
            # in the free slot (_DIAG_STAGGER)
            encoders[i].stagger(_DIAG_STAGGER[i])
        self._last_state = -1
        self.last_event = 0            # the last event pop_event() returned (the log record's)
        self._ticks_us = ticks_us
        # The supervisor's deadline check reads the tick time from this clock: the same one as
        # the log on a board; the bench passes its virtual firmware clock, so host noise (GC,
        # a shared CPU) cannot trip the firmware (docs/safety.md "Tick overrun").
        self._deadline_us = deadline_ticks_us if deadline_ticks_us is not None else ticks_us
        self._d_start = 0
        self.deadline_tick_us = 0
        self._t_start = 0
        self.tick_us = 0
        self.param_saved_seq = 0       # param_seq of the last set the store confirmed written
        self.sensor_flags = 0
        self._bg_flags = 0             # set by background() (log backlog, BLE stream errors)
        self._link_errs = 0
        self._sd_lost = 0
        self._sd_params_seq = -1       # running_seq of the last parameter dump queued (-1: none)
        # bound methods stored once: the tick must not create them
        self._drive_tick = drives.tick
        self._sd_append = sdlog.append
        self._pop = None
        self._link_tick = None
        self._ev_src = self            # whose last_event the log record takes (set_link)
        if link is not None:
            self.set_link(link)
        self._bat_tick = battery.tick if battery is not None else None
        # the log record: gathered from meas[] / out[] and stored in the SD ring in one call
        # (sdlog.sd_put: the viper kernel or its plain twin); SdLog.append where it returns 0
        self._sd_put = SD.sd_put
        self._sd_ring = sdlog.ring
        self._sd_t = sdlog._t
        self._log_src = None           # (meas, out, _LOG_MAP) of the loop, at attach()
        self._drv_st = drives._st      # the CAN master's state array (never replaced)
        # the encoders' reads and every summary fold of read() in one call (read_fold): the
        # encoders' state arrays and bus tuples and the drives' state array, made once
        t = []
        for e in encoders:
            t.append(e._s)
            t.append(e._bus)
        t.append(drives._st)
        self._rf_tab = tuple(t)
        self._read_fold = _K.read_fold or read_fold_plain
        # the clutches' poll kernel and its arguments (state array, reply buffer, bus tuple,
        # quiet replies) per clutch, made once: read() calls the kernel itself
        t = []
        for k in knees:
            t += [k._s, k._r, k._bus, k._q]
        self._kn = tuple(t)
        self._stp_poll = STP.stp_poll
        # the same for the IMU's poll (mpu9250.imu_poll)
        self._ik = (imu._s, imu._r3, imu._bus, imu._rp)
        self._imu_k = IMU.imu_poll

    def set_link(self, link):
        """The BLE link (a BleLink: the pilot's events, its tick, the app handler's link).
        Call before the Loop is built: the loop then takes the link's pop_event() itself (an
        instance attribute shadows the method below: one Python call a tick fewer), and the
        log record takes the event from the link's last_event."""
        self.link = link
        self._pop = link.pop_event
        self._link_tick = link.tick
        if hasattr(link, "last_event"):
            self.pop_event = link.pop_event
            self._ev_src = link

    def attach(self, loop):
        self.loop = loop
        self._log_src = (loop.meas, loop.out, _LOG_MAP)

    # ------------------------------------------------------------------ tick side
    def pop_event(self):
        # (without set_link(), or for a link poked into _pop: the event is recorded here)
        if self._pop is None:
            return 0
        ev = self._pop()
        if ev:
            self.last_event = ev
        return ev

    def read(self, meas):
        if self._ticks_us is not None:
            self._t_start = self._ticks_us()
        if self._deadline_us is not None:
            self._d_start = self._deadline_us()
        if self._link_tick is not None:
            self._link_tick()
        slot = self._slot + 1
        if slot >= SLOT_FRAME:
            slot = 0
        self._slot = slot
        half = slot - _HALF_FRAME if slot >= _HALF_FRAME else slot    # the 200 Hz slots
        flags = self._bg_flags
        if flags:
            self._bg_flags = 0     # (the tick preempts background(), never the other way)
        hs = self._hs
        # --- the one slot of this tick (SLOTS); the knee encoders' reads are read_fold's ---
        mask = _RF_HIPS
        if half == SLOT_IMU:
            # the IMU's poll kernel (mpu9250.imu_poll: its poll() without the method call);
            # below 0 it asks for the FIFO reset's writes, which poll_reset() does
            ik = self._ik
            ims = ik[0]
            r = self._imu_k(ims, ik[1], ik[2], ik[3])
            if r < 0:
                self.imu.poll_reset(r)
            meas[_L_M_PITCH] = ims[_IMU_S_PITCH]
            imf = ims[_IMU_S_FLAGS]
            f = 0
            if imf & (_IMU_F_STALE | _IMU_F_NOT_READY):
                f = _SV_SF_IMU
            if imf & _IMU_EVENT:
                f |= _SV_SF_IMU_EVENT
            hs[HS_IMU] = f
        elif half == SLOT_KNEE_ENC_L:
            mask = _RF_HIPS | 0x44     # + the left knee encoder: read and fold
        elif half == SLOT_KNEE_ENC_R:
            mask = _RF_HIPS | 0x88
        elif slot == SLOT_SLOW:
            f = 0
            sd = self.sd
            if sd.flags & _SD_BAD or sd.lost != self._sd_lost:
                f = _SV_SF_LOG
                self._sd_lost = sd.lost
            link = self.link
            if link is not None and not link.pilot_ok:
                f |= _SV_SF_PILOT
            bat = self.battery
            if bat is not None:
                self._bat_tick(SLOT_FRAME)
                meas[_L_M_BATTERY_PCT] = bat.soc_pct
                meas[_L_M_BATT_TEMP] = bat.temp_dC
                bf = bat.flags
                if bf & _BAT_F_LINK_BAD:
                    f |= _SV_SF_BATT_LINK
                if bf & _BAT_F_ALARM:
                    f |= _SV_SF_BATT_ALARM
            else:
                meas[_L_M_BATTERY_PCT] = 100
                meas[_L_M_BATT_TEMP] = 250
            hs[HS_SLOW] = f
        # (SLOT_CLUTCH_L / _R: below, with the clutches that move)
        # --- every tick: the hip encoders (and this slot's knee encoder), each encoder's
        # angle and summary bits, the drive feedback (the CAN master drained it in the last
        # actuate) and the held summary bits: one kernel call (read_fold); a read that needs
        # its driver's full path (priming, DIAG, recovery) comes back here and goes on after
        hs[HS_DFLAGS] = self.drives.flags
        r = self._read_fold(meas, self._rf_tab, mask, hs)
        while r < 0:
            j = -1 - r
            i = j & 3
            self.enc[i].resume(_ENC_R_BAD_WORD if j & 4 else _ENC_R_FULL)
            mask &= ~((2 << i) - 1) | 0xF0
            r = self._read_fold(meas, self._rf_tab, mask, hs)
        flags |= r
        # --- knee clutches: every tick while one moves (its lock state machine counts move
        # time in polls), at rest once per frame in its own slot; the lock state every tick ---
        # (the two legs written out: no loop, the per-leg bits folded into constants; the
        # moving states are the odd ones, LOCKING 1 and UNLOCKING 3 (_check_copies); the poll
        # kernel (stepper.stp_poll, the driver's poll() without its method call) returns the
        # new lock state, or < 0 for the homing writes, which poll() does; the lock state and
        # flags are words of the driver's state array; a clutch's flags are 0 unless something
        # is wrong)
        kn = self._kn
        locked = 0
        ks = kn[0]
        st = ks[_STP_S_LOCK]
        if st & 1 or slot == SLOT_CLUTCH_L:
            st = self._stp_poll(ks, kn[1], kn[2], kn[3])
            if st < 0:
                st = self.knees[0].poll()      # (re-referencing after homing: writes)
        if st == _STP_LOCKED:
            locked = 1
        elif st == _STP_LOCK_FAULT:
            flags |= _SV_SF_KNEE_LOCK_L
        kf = ks[_STP_S_FLAGS]
        if kf:
            if kf & _STP_DRV:
                flags |= _SV_SF_KNEE_DRV_L
            if kf & _STP_F_OTPW:
                flags |= _SV_SF_KNEE_WARN
        ks = kn[4]
        st = ks[_STP_S_LOCK]
        if st & 1 or slot == SLOT_CLUTCH_R:
            st = self._stp_poll(ks, kn[5], kn[6], kn[7])
            if st < 0:
                st = self.knees[1].poll()
        if st == _STP_LOCKED:
            locked |= 2
        elif st == _STP_LOCK_FAULT:
            flags |= _SV_SF_KNEE_LOCK_L << 1
        kf = ks[_STP_S_FLAGS]
        if kf:
            if kf & _STP_DRV:
                flags |= _SV_SF_KNEE_DRV_L << 1
            if kf & _STP_F_OTPW:
                flags |= _SV_SF_KNEE_WARN
        meas[_L_M_KNEE_LOCKED] = locked
        meas[_L_M_TICK_US] = self.deadline_tick_us
        self.sensor_flags = flags
        meas[_L_M_SENSOR_FLAGS] = flags

    def actuate(self, out):
        self._drive_tick(out[_L_O_TAU_L], out[_L_O_TAU_R])
        # Knee clutches, level-triggered: the wanted state is requested every tick (lock() and
        # unlock() do nothing when the clutch is already there or on its way), so a request
        # made while the driver was busy (homing at boot) is not lost and a clutch still
        # travelling the other way is retargeted at once.  LOCK_FAULT is left to the
        # supervisor: no blind retry.
        # (the same test lock()/unlock() start with, here to save two calls a tick; the two
        # legs written out.)  The lock state after the command goes into the log record here:
        # log() comes next in every tick (loop.py), so it does not read both clutches again.
        kc = out[_L_O_KNEE_CMD]
        kn = self._kn
        r = self.rec
        ks = kn[0]
        st = ks[_STP_S_LOCK]
        if kc & 1:
            if st == _STP_UNLOCKED or st == _STP_UNLOCKING:
                self.knees[0].lock()
                st = ks[_STP_S_LOCK]
        elif st == _STP_LOCKED or st == _STP_LOCKING:
            self.knees[0].unlock()
            st = ks[_STP_S_LOCK]
        r[_SD_I_KNEE_LOCK_L] = st
        ks = kn[4]
        st = ks[_STP_S_LOCK]
        if kc & 2:
            if st == _STP_UNLOCKED or st == _STP_UNLOCKING:
                self.knees[1].lock()
                st = ks[_STP_S_LOCK]
        elif st == _STP_LOCKED or st == _STP_LOCKING:
            self.knees[1].unlock()
            st = ks[_STP_S_LOCK]
        r[_SD_I_KNEE_LOCK_R] = st
        cue = self.cue
        if cue is not None:
            st = out[_L_O_STATE]
            if st != self._last_state:
                if self._last_state == FAULT:
                    cue.stop()      # the fault alarm repeats until the pilot-side reset
                if st == FAULT:
                    cue.cue(_FB_CUE_FAULT)
                elif is_active(st):
                    cue.cue(_FB_CUE_STATE_ACTIVE)
                else:
                    cue.cue(_FB_CUE_STATE_STATIC)
                self._last_state = st
            c = out[_L_O_CUE]
            if c:
                cue.cue(c)          # supervisor cue (low battery, pilot lost, refused, fault)
            if cue.current:
                cue.tick()          # (tick() does nothing while no pattern plays: no call)

    def log(self, loop):
        r = self.rec
        r[_SD_I_TICK] = loop.ticks
        r[_SD_I_TIME_MS] = loop.fsm.t_ms
        # (the two clutches' lock states: stored by actuate(), which runs just before)
        r[_SD_I_TICK_US] = self.tick_us
        link = self.link
        r[_SD_I_BUTTONS] = link.held if link is not None else 0
        es = self._ev_src
        e = es.last_event
        r[_SD_I_EVENT] = e
        if e:
            es.last_event = 0
        # supervisor faults_word() (docs/safety.md "Log word"), which it keeps in log_word
        r[_SD_I_FAULTS] = loop.sup.log_word
        r[_SD_I_PARAM_SEQ] = loop.running_seq
        # the 17 measurement and output fields gathered from meas[] / out[] and the record
        # stored in the SD ring (its block opened and closed there): one kernel call.  0: a
        # flush request, a stopped log or a loss to record: SdLog.append's Python path.
        src = self._log_src
        if src is None:                # a loop that was never attach()ed: no tuple made here
            gather_log_plain(r, loop.meas, loop.out, _LOG_MAP)
            self._sd_append(r)
        elif not self._sd_put(self._sd_ring, self._sd_t, r, src):
            self._sd_append(r)
        if self._ticks_us is not None:
            # duration of this tick up to here (the scheduler measures the whole tick itself)
            d = self._ticks_us() - self._t_start
            self.tick_us = d if 0 <= d < 65535 else 65535
        if self._deadline_us is not None:
            d = (self._deadline_us() - self._d_start) & 0x3FFFFFFF   # ticks wrap at 2**30
            self.deadline_tick_us = d if d < 65535 else 65535

    # ------------------------------------------------------------------ background side
    def background(self):
        sd = self.sd
        self._log_running_params(sd)
        sd.background()
        if sd.pending() * 16 >= sd.ring_blocks * 15:
            # the card has stalled longer than the ring is sized for (docs/drivers/sdlog.md:
            # 250 ms stalls are normal): 15/16 of the RAM ring waiting, records about to be lost
            self._bg_flags |= SV.SF_LOG
        if self.battery is not None:
            self.battery.background()
        if self.link is not None:
            self.link.poll()
            n = self._link_error_count()
            if n != self._link_errs:
                self._link_errs = n
                self._bg_flags |= SV.SF_LINK_ERR
            if self.link.telemetry_due():
                self.link.send_telemetry(self.rec)
        d = self.drives
        if d.phase != CAN.PH_RUNNING and d.phase != CAN.PH_FAILED:
            d.start()
        elif d.phase == CAN.PH_RUNNING and not d.enable_req:
            d.enable()
        if not self.ready and d.enabled:
            self.ready = 1

    def _log_running_params(self, sd):
        # The running parameter set goes on the card (docs/card-layout.md "Parameter dump"):
        # one dump block at boot and one whenever the tick switched to another set (the loop
        # commits inside the tick; the records' param_seq marks the exact tick).  The three
        # running_* are read between two reads of the seq, so a commit landing in between
        # (the tick preempts the background) is caught and the dump retried next call, as it
        # is while an earlier dump still waits for the card.
        loop = self.loop
        if loop is None:
            return
        seq = loop.running_seq
        if seq == self._sd_params_seq:
            return
        crc = loop.running_crc
        values = loop.running_values
        tick = loop.ticks
        if loop.running_seq == seq and sd.log_params(seq, crc, values, tick):
            self._sd_params_seq = seq

    def _link_error_count(self):
        # background: BLE byte-stream errors seen by the parser and the link (docs/protocol.md)
        n = 0
        for df in (self.link.deframer, getattr(self.link, "pilot_deframer", None)):
            if df is None:
                continue          # one-module board: no second UART
            for name in ("crc_errors", "cobs_errors", "escape_errors", "oversize", "runts",
                         "length_errors", "status_errors"):
                n += getattr(df, name, 0)
        for name in ("unknown_types", "version_errors", "length_errors", "bad_button"):
            n += getattr(self.link, name, 0)
        return n

    def start(self, max_calls=5000, dmp_image=None):
        """Background bring-up before the timer starts: encoder diagnostics, IMU init, knee
        steppers, CAN drives.  Returns a list of (device, problem) strings; empty = all up."""
        problems = []
        for i in range(4):
            if self.enc[i].diagnose() < 0:
                problems.append(("encoder %d" % i, "no diagnostics"))
        if dmp_image is not None:
            rc = self.imu.init(dmp_image)
            if rc != IMU.E_OK:
                problems.append(("imu", "init error %d" % rc))
        for leg in range(2):
            self.knees[leg].init()
        return problems

    # ------------------------------------------------------------------ BLE app handler
    def on_get_params(self):
        return (self.loop.staged_seq, self.loop.values)

    def on_set_params(self, pairs):
        from firmware.drivers.ble import merge_pairs

        candidate = merge_pairs(self.loop.values, pairs)
        bad = self.loop.stage_params(candidate)
        if bad:
            return bad
        if self.store is not None:
            try:
                self.store.save(candidate)   # raises unless the read-back matches
                self.param_saved_seq = self.loop.staged_seq
            except (OSError, ValueError):
                pass                         # accepted but not persisted: status tells the host
        if self.cue is not None:
            self.cue.cue(FB.CUE_PARAMS_APPLIED)
        return []

    def on_get_status(self):
        """The STATUS reply, by name (protocol.STATUS_FIELDS; protocol.pack_status checks that
        the names are exactly those)."""
        loop = self.loop
        fsm = loop.fsm
        link = self.link
        bat = self.battery
        pct = bat.soc_pct if bat is not None else 100
        return {
            "state": fsm.state, "swing": fsm.swing,
            "knee_l": self.knees[0].lock_state, "knee_r": self.knees[1].lock_state,
            "faults": loop.sup.faults_word(), "param_seq": loop.staged_seq,
            "battery_pct": pct if 0 <= pct <= 100 else 255,
            "pilot_ok": link.pilot_ok if link else 0, "held": link.held if link else 0,
            "pilot_age_ms": min(link.pilot_age_ms, 65535) if link else 65535,
            "log_lost": self.sd.lost, "log_flags": self.sd.flags & 0xFF,
            "uptime_s": loop.ticks // 1000, "param_saved_seq": self.param_saved_seq,
            "running_seq": loop.running_seq, "running_crc": loop.running_crc,
            "commit_states": loop.commit_states,
        }
