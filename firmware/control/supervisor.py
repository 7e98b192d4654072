# Safety supervisor: step 3 of the control cycle (seed Figure 4.22; DESIGN.md "supervisor checks
# (plausibility, cross-check drive position vs hip encoder, torque/angle envelope)").  The hazard
# analysis this implements, and the reasons for every threshold, are in docs/safety.md.
#
# Drivers count and flag; the hardware layer folds their flags into meas[M_SENSOR_FLAGS]
# (firmware/hw.py SF_*); the supervisor turns flags and measurements into
#   * trips    (T_*, latched until the pilot-side reset): the FSM goes to FAULT, at once
#              ("immediate") or at the next static state ("deferred": finish the step),
#   * warnings (W_*, live in .warn, latched in .warn_seen): cues and restrictions, no FAULT,
# and decides the reaction per state group:
#   static states        any trip -> FAULT now: both knees locked, hold the set point with P
#   walking / transition immediate trip -> FAULT now (controlled stop: hold the current
#                        reference with P, knees locked); deferred trip -> stop request, no new
#                        step, FAULT on reaching the next static state (the step is finished)
#   drives lost          torque 0 on that leg (nothing to command), knees locked, cue
#
# Tick side (allocation-free, small ints only): pre(meas, out, fsm) before the FSM step, then
# post(out, ctl_flags, fsm) after the controller.  Background: background(fsm, meas) (the reset),
# note_params(source, slot_reasons).  The thresholds that follow the therapist's parameters
# (walking envelope, knee-lock time) are read from fsm.plan, the running set.  The checks of
# pre() and post() run as one kernel call each (pre_checks / post_checks, below the thresholds:
# viper where the runtime has the native emitter, else the plain twins) on one state array;
# Python keeps only the rare paths (latching a trip and its details, cues, the reset).
#
# Log word (SD record field `faults`, bits 0..29): trips latched since the last reset in bits
# 0..14, warnings seen since the last reset in bits 15..25, the first trip's code (T index + 1)
# in bits 26..29.  The first trip's details stay in .first_* (tick, state, leg, value).
from array import array

from firmware.compat import const
from firmware import params as P
from firmware import kernels
from firmware.control import fsm as F

# ---- trips (bit index = position in the `faults` word) ---------------------------------------
T_HIP_ENC = const(0x0001)      # hip encoder invalid or implausible (range, rate)
T_KNEE_ENC = const(0x0002)     # knee encoder invalid
T_ENC_XCHECK = const(0x0004)   # drive position vs hip encoder disagree (after the learned offset)
T_IMU = const(0x0008)          # IMU stale for long, not initialised, or torso pitch implausible
T_DRIVE_LINK = const(0x0010)   # drive heartbeat lost, bus-off, drive not enabled / stale
T_DRIVE_FAULT = const(0x0020)  # drive EMCY or CiA 402 Fault
T_KNEE_LOCK = const(0x0040)    # lock commanded but not confirmed in time, clutch LOCK_FAULT
T_KNEE_DRV = const(0x0080)     # knee stepper driver: over-temperature shutdown, no response, error
T_KNEE_GUARD = const(0x0100)   # the FSM asked to unlock a knee that carries weight (overridden)
T_TRAJ = const(0x0200)         # discontinuous reference (step per tick beyond the rate limit)
T_TRACKING = const(0x0400)     # |reference - hip| beyond the bound for too long (runaway, blocked)
T_TORQUE = const(0x0800)       # drive torque does not follow the command / saturated too long
T_OVERRUN = const(0x1000)      # tick deadline missed (one tick >= 2 periods or repeated overruns)
T_BATTERY = const(0x2000)      # battery critical, BMS alarm, pack temperature out of range
T_ENVELOPE = const(0x4000)     # measured hip outside the therapist's walking envelope
N_TRIPS = const(15)
TRIP_NAMES = ("hip_enc", "knee_enc", "enc_xcheck", "imu", "drive_link", "drive_fault",
              "knee_lock", "knee_drv", "knee_guard", "traj", "tracking", "torque", "overrun",
              "battery", "envelope")

# Trips that cannot wait for the end of the step: the motion itself is not under control.
IMMEDIATE = const(0x4FF4)      # all but HIP_ENC (see below), KNEE_ENC, IMU, OVERRUN, BATTERY
# T_HIP_ENC is deferred while the drive position can stand in for the encoder, else immediate.

# ---- warnings (bit index + 15 in the `faults` word) -----------------------------------------
W_PILOT = const(0x001)         # pilot (crutch) link lost: buttons released, stop at static state
W_LOW_BATT = const(0x002)      # state of charge below the low threshold: no new walk
W_BATT_LINK = const(0x004)     # smart battery not answering / bad PEC: no new walk
W_LOG = const(0x008)           # SD log: write error, card full, backlog or records lost
W_IMU = const(0x010)           # IMU FIFO overflow / corrupt / misaligned packet / short stale
W_CAN = const(0x020)           # CAN frame missing / send failure (tolerated, counted)
W_OVERRUN = const(0x040)       # one tick over its 1 ms budget
W_PARAMS = const(0x080)        # boot: a parameter slot was damaged, an older set / defaults used
W_ENC = const(0x100)           # encoder SPI parity / error flag / framing, or a held jump sample
W_LINK = const(0x200)          # BLE byte stream errors (CRC, COBS, oversize...)
W_KNEE = const(0x400)          # knee stepper over-temperature pre-warning
N_WARNINGS = const(11)
WARNING_NAMES = ("pilot", "low_batt", "batt_link", "log", "imu", "can", "overrun", "params",
                 "enc", "link", "knee")
WARN_SHIFT = const(15)
FIRST_SHIFT = const(26)

# ---- hardware summary flags (meas[M_SENSOR_FLAGS]; firmware/hw.py sets them) ------------------
SF_HIP_ENC_L = const(0x000001)   # hip encoder has no valid angle (stale, OCF/COF, no diag yet)
SF_HIP_ENC_R = const(0x000002)
SF_KNEE_ENC_L = const(0x000004)
SF_KNEE_ENC_R = const(0x000008)
SF_ENC_EVENT = const(0x000010)   # any encoder: parity / EF / line error this tick, or frozen
SF_IMU = const(0x000020)         # IMU stale or not initialised
SF_IMU_EVENT = const(0x000040)   # IMU FIFO overflow / corrupt / misaligned / resetting
SF_DRIVE_LINK_L = const(0x000080)  # drive: heartbeat lost, not enabled, stale feedback
SF_DRIVE_LINK_R = const(0x000100)
SF_DRIVE_FAULT_L = const(0x000200)  # drive: EMCY active or CiA 402 Fault
SF_DRIVE_FAULT_R = const(0x000400)
SF_BUS_OFF = const(0x000800)     # CAN controller bus-off (both drives unreachable)
SF_CAN_WARN = const(0x001000)    # TPDO missing this SYNC, send failure, RX backlog
SF_KNEE_LOCK_L = const(0x002000)  # clutch driver LOCK_FAULT (stall, timeout, homing failed)
SF_KNEE_LOCK_R = const(0x004000)
SF_KNEE_DRV_L = const(0x008000)  # stepper OT shutdown, no response, driver error, init failed
SF_KNEE_DRV_R = const(0x010000)
SF_KNEE_WARN = const(0x020000)   # stepper over-temperature pre-warning
SF_LOG = const(0x040000)         # SD: write error, full, overflow, records lost, backlog
SF_PILOT = const(0x080000)       # BLE pilot link not ok (no heartbeat for PILOT_TIMEOUT_MS)
SF_LINK_ERR = const(0x100000)    # BLE stream errors since the last tick
SF_BATT_LINK = const(0x200000)   # smart battery stale / not answering / PEC errors
SF_BATT_ALARM = const(0x400000)  # smart battery alarm bits (over-temperature, terminate discharge)

# ---- thresholds (docs/safety.md "Thresholds" gives the reason for each) ----------------------
HIP_MIN_MDEG = const(-45000)     # hard stop -40 deg minus 5 deg compliance: beyond = implausible
HIP_MAX_MDEG = const(135000)     # hard stop +130 deg plus 5 deg
HOLD_MIN_MDEG = const(-38000)    # held references stay inside the hard stops
HOLD_MAX_MDEG = const(128000)
ENC_STEP_MAX_MDEG = const(2000)  # per tick = 2000 deg/s; the drive tops out near 300 deg/s
ENC_JUMPS_TRIP = const(3)        # consecutive implausible samples before the encoder is bad
LEARN_TICKS = const(64)          # drive-vs-encoder offset: mean of the first 64 valid ticks
_LEARN_SHIFT = const(6)
_DIFF_CAP = const(8000000)       # |drive - encoder| beyond 8e6 mdeg (22 turns) is not an offset
XCHECK_MDEG = const(3000)        # bench: < 0.4 deg in walking; harmonic drive + 1 ms latency
XCHECK_MS = const(20)
IMU_TRIP_MS = const(200)         # the driver flags stale after 50 ms; trip after 200 ms more
PITCH_MAX_MDEG = const(60000)    # torso pitch beyond +-60 deg while upright: implausible / falling
PITCH_MS = const(100)
DRIVE_LINK_MS = const(10)        # drive link flag present this many ticks before the trip
REF_STEP_MAX_MDEG = const(800)   # per tick = 800 deg/s; trajectories stay below ~200 deg/s
TRACK_MAX_MDEG = const(45000)    # bench peaks: dynamic <= 14 deg, ideal (a pure damper) 40 deg
TRACK_MS = const(300)            # at the fastest Table 4.2 transition (1 s); walking <= 25 deg
ENVELOPE_MARGIN_MDEG = const(25000)
ENVELOPE_MS = const(20)
TORQUE_FOLLOW_MNM = const(15000)  # drive torque vs command (2..4 ticks earlier)
TORQUE_FOLLOW_MS = const(50)
TORQUE_DRIVE_MAX_MNM = const(167000)  # 152 N*m peak + 10 %: a drive above it ignores its limit
SAT_MS = const(3000)             # torque at the controller's limit this long: blocked / pushing
OVERRUN_US = const(1000)         # the 1 ms budget
MISSED_US = const(2000)          # one tick this long missed a whole period
OVERRUNS_TRIP = const(3)         # overruns within OVERRUN_WINDOW ticks
OVERRUN_WINDOW = const(1000)
BATT_LOW_PCT = const(20)
BATT_CRIT_PCT = const(5)
BATT_TEMP_MAX_DC = const(600)    # 60.0 deg C (Li-ion discharge limit)
BATT_TEMP_MIN_DC = const(-200)   # -20.0 deg C
RESET_HOLD_MS = const(3000)      # pilot-side reset: backward held 3 s in FAULT, nothing live
SPLIT_MDEG = const(10000)        # hips this far apart after a fault: land in static split stance

_KNEE_LOCK_SLACK_MS = const(100)
_TQ_RING = const(8)
_TQ_MASK = const(7)
_MASK30 = const(0x3FFFFFFF)

# Per-state tables (index = FSM state).
#   _UPRIGHT: the pilot stands / walks: torso pitch plausibility applies.
#   _WALK:    the therapist's walking envelope applies to the measured hips.
#   _SWING_UNLOCK: which knee may be commanded unlocked: 1 = the swing-role leg, 3 = both, 0 none
#   (docs/fsm.md "Knee schedule and its safety overrides"; this is an independent cross-check).
#   Static split stance: the back (swing-role) knee, let go before the swing when the pilot
#   walks on (fsm.releasing, docs/fsm.md "Starting from static split stance").
_UPRIGHT = bytes((0, 0, 0, 0, 0, 1, 0, 1, 1, 1, 1, 1, 0))
_WALK = bytes((0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 0, 0))
_SWING_UNLOCK = bytes((0, 0, 0, 0, 0, 0, 3, 1, 1, 1, 1, 0, 0))
_ACTIVE = bytes((0, 1, 0, 1, 1, 0, 1, 1, 0, 1, 1, 1, 0))
_STATIC = bytes((1, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0))

# meas / out indices (firmware/control/loop.py; repeated here so the supervisor does not import
# the loop, which imports the supervisor)
_M_HIP_L = const(0)
_M_KNEE_L = const(2)
_M_PITCH = const(4)
_M_DRV_POS_L = const(7)
_M_DRV_TQ_L = const(9)
_M_KNEE_LOCKED = const(11)
_M_SENSOR_FLAGS = const(12)
_M_BATTERY_PCT = const(13)
_M_TICK_US = const(14)
_M_BATT_TEMP = const(15)
_O_TAU_L = const(0)
_O_REF_L = const(2)
_O_KNEE_CMD = const(4)
_O_CUE = const(7)

# feedback cue codes (firmware/drivers/feedback.py; not imported to keep control free of drivers)
_CUE_REJECTED = const(5)
_CUE_LOW_BATTERY = const(6)
_CUE_PILOT_LOST = const(7)
_CUE_FAULT = const(8)

# Trips whose reference can no longer be trusted: FAULT holds the measured angle instead.
_HOLD_MEASURED = const(0x4E04)   # ENC_XCHECK | TRAJ | TRACKING | TORQUE | ENVELOPE


# ---- the tick's check state: one array("i") that one kernel reads and writes ------------------
# Every per-tick check of pre() / post() runs in pre_checks / post_checks (the viper kernels
# kernels.sup_pre / sup_post where the runtime has the native emitter, else the plain twins
# below, which the kernels follow step for step).  They read and write only the words of
# Supervisor._s (layout _S_*) and the constants in _K, and return what Python must still do:
# the rare paths (latching a new trip with its details, cues, the overrun count) stay in the
# Supervisor's methods.  Words 0..31 are inputs, outputs and scalar state, then one block of
# _S_LEGW words per leg, then the commanded-torque ring.
_S_ST = const(0)          # in (pre): FSM state
_S_ENV_LO = const(1)      # in: walking envelope of the running plan, mdeg
_S_ENV_HI = const(2)
_S_LOCK_LIM = const(3)    # in: ms a commanded-locked knee may read unlocked (plan + slack)
_S_TRIPS = const(4)       # in: trips latched before this tick's checks
_S_RAW = const(5)         # out: trip conditions pre() found this tick
_S_LIVE = const(6)        # out: _S_RAW | post's conditions of the last tick (the reset needs 0)
_S_WARN = const(7)        # out: warnings live this tick | _S_NOTE
_S_VLEG = const(8)        # out: leg and value of the last condition found (first-trip details)
_S_VVAL = const(9)
_S_TOFF = const(10)       # out: bit leg: command 0 torque
_S_FAULT = const(11)      # out: the FSM's fault input
_S_STOP = const(12)       # out: finish the step, then stop
_S_BLOCK = const(13)      # out: refuse a new walk
_S_NOTE = const(14)       # in: W_PARAMS from boot (note_params)
_S_SEEN = const(15)       # warnings latched since the last reset (.warn_seen ORs it in)
_S_POST_LIVE = const(16)  # post's trip conditions of the last tick
_S_USE_DRIVE = const(17)  # bit leg: the drive position replaces the hip encoder (latched)
_S_TQ_I = const(18)       # torque ring: next slot, number filled (up to _TQ_RING)
_S_TQ_N = const(19)
_S_IMU_MS = const(20)     # debouncers, ms (saturate at _CNT_MAX)
_S_PITCH_MS = const(21)
_S_KNEE_SEEN = const(22)  # bit leg: the knee read locked at least once
_S_OV_N = const(23)       # overruns in the current window, ticks left in it
_S_OV_T = const(24)
_S_PILOT_OK = const(25)   # the pilot link was up last tick
_S_LOW_WAS = const(26)    # low-battery warning bits of the last tick
_S_PST = const(27)        # in (post): FSM state after its step, and its swing leg
_S_SWING = const(28)
_S_LEG = const(32)        # per leg: _S_LEGW words from _S_LEG + leg * _S_LEGW
_S_LEGW = const(16)
_L_PREV_HIP = const(0)    # last sanitised hip angle, mdeg, and whether there is one
_L_HAVE_PREV = const(1)
_L_JUMPS = const(2)       # consecutive implausible encoder steps
_L_LEARN_N = const(3)     # drive-vs-encoder offset learning: samples, sum of differences
_L_LEARN_SUM = const(4)
_L_LEARNED = const(5)
_L_OFFSET = const(6)      # drive position - hip encoder, mdeg
_L_XC_MS = const(7)       # debouncers, ms
_L_DRV_MS = const(8)
_L_TQF_MS = const(9)
_L_TRACK_MS = const(10)
_L_ENV_MS = const(11)
_L_LOCK_MS = const(12)
_L_PREV_REF = const(13)   # post: last reference and whether it is one
_L_REF_OK = const(14)
_L_SAT_MS = const(15)
_S_TQ = const(64)         # commanded torques, _TQ_RING words per leg
_S_WORDS = const(80)
_CNT_MAX = const(0x3FFFFFFF)   # the IMU / pitch debouncers stop here (were unbounded ints)

# pre_checks' result: what Python still does this tick
_R_NEW = const(1)         # a trip condition not latched yet: _raise()
_R_CUE_LOW = const(2)     # low battery / battery link lost, onset: cue
_R_CUE_PILOT = const(4)   # pilot link lost, onset: cue
_R_OVERRUN = const(8)     # one tick over budget: count it
_R_SYNC = const(16)       # a result changed (live, warn, new warn_seen bits, fault, stop,
#                           block_walk, torque_off, use_drive) or an offset was learned: copy
#                           them into the attributes

# Per FSM state: bit 0 upright, bit 1 walk, bit 2 active, bits 3..4 the knees that may be
# commanded unlocked (_SWING_UNLOCK).
_SB_UPRIGHT = const(1)
_SB_WALK = const(2)
_SB_ACTIVE = const(4)
_SB_UNLOCK_SHIFT = const(3)
_STATE_BITS = bytes([_UPRIGHT[i] | (_WALK[i] << 1) | (_ACTIVE[i] << 2) | (_SWING_UNLOCK[i] << 3)
                     for i in range(13)])

# The kernels' constants (the viper source names its thresholds by these indices; the plain
# twins use the consts themselves and test_kernels checks the table against them).
_K_STATE = const(32)      # _STATE_BITS from here
_K = array("i", [
    HIP_MIN_MDEG, HIP_MAX_MDEG, ENC_STEP_MAX_MDEG, ENC_JUMPS_TRIP,        # 0..3
    LEARN_TICKS, _LEARN_SHIFT, _DIFF_CAP, XCHECK_MDEG,                   # 4..7
    XCHECK_MS, IMU_TRIP_MS, PITCH_MAX_MDEG, PITCH_MS,                    # 8..11
    DRIVE_LINK_MS, REF_STEP_MAX_MDEG, TRACK_MAX_MDEG, TRACK_MS,          # 12..15
    ENVELOPE_MS, TORQUE_FOLLOW_MNM, TORQUE_FOLLOW_MS, TORQUE_DRIVE_MAX_MNM,  # 16..19
    SAT_MS, OVERRUN_US, MISSED_US, OVERRUNS_TRIP,                        # 20..23
    OVERRUN_WINDOW, BATT_LOW_PCT, BATT_CRIT_PCT, BATT_TEMP_MAX_DC,       # 24..27
    BATT_TEMP_MIN_DC, 0, 0, 0] + list(_STATE_BITS))                      # 28, 32..44

# FSM constants the tick compares against (firmware/control/fsm.py; test_kernels checks them)
_ST_FAULT = const(12)             # F.FAULT
_FAULT_KNEE_TIMEOUT = const(2)    # F.FAULT_KNEE_TIMEOUT


def pre_checks_plain(meas, out, s, k):
    """The plain twin of kernels.sup_pre: every per-tick check of Supervisor.pre() on the words
    of s (_S_*); sanitises the hip angles in meas in place.  k (_K) is the kernel's constant
    table, unused here.  Returns _R_* bits.  Word ranges: every value fits an int32 as long as
    the drive positions stay within +-2**30 mdeg (can_drive's _LIM30 bounds them)."""
    sf = meas[_M_SENSOR_FLAGS]
    sb = _STATE_BITS[s[_S_ST]]
    env_lo = s[_S_ENV_LO]
    env_hi = s[_S_ENV_HI]
    use_drive = s[_S_USE_DRIVE]
    tq_i = s[_S_TQ_I]
    tq_full = s[_S_TQ_N] >= _TQ_RING
    live = 0
    warn = 0
    vleg = -1
    vval = 0
    toff = 0
    imm = 0
    r = 0

    # --- hips: range, rate, learned offset, cross-check, substitution; drives; torque --------
    for leg in range(2):
        b = _S_LEG + leg * _S_LEGW
        bit = 1 << leg
        a = meas[_M_HIP_L + leg]
        d = meas[_M_DRV_POS_L + leg]
        enc_bad = sf & (SF_HIP_ENC_L << leg)
        drv_bad = sf & (((SF_DRIVE_LINK_L | SF_DRIVE_FAULT_L) << leg) | SF_BUS_OFF)
        if not enc_bad:
            if a < HIP_MIN_MDEG or a > HIP_MAX_MDEG:
                enc_bad = 1
            elif s[b + _L_HAVE_PREV]:
                p = s[b + _L_PREV_HIP]
                step = a - p
                if step > ENC_STEP_MAX_MDEG or step < -ENC_STEP_MAX_MDEG:
                    warn |= W_ENC
                    j = s[b + _L_JUMPS] + 1
                    if j >= ENC_JUMPS_TRIP:
                        j = ENC_JUMPS_TRIP
                        enc_bad = 1
                    else:
                        a = p                  # hold one implausible sample
                    s[b + _L_JUMPS] = j
                else:
                    s[b + _L_JUMPS] = 0
        learned = s[b + _L_LEARNED]
        if not learned and not enc_bad and not drv_bad:
            x = d - a
            if -_DIFF_CAP < x < _DIFF_CAP:
                sm = s[b + _L_LEARN_SUM] + x
                s[b + _L_LEARN_SUM] = sm
                n = s[b + _L_LEARN_N] + 1
                s[b + _L_LEARN_N] = n
                if n >= LEARN_TICKS:
                    s[b + _L_OFFSET] = sm >> _LEARN_SHIFT
                    learned = 1
                    s[b + _L_LEARNED] = 1
                    r |= _R_SYNC
        off = s[b + _L_OFFSET]
        can_sub = learned and not drv_bad
        if can_sub and not enc_bad:
            x = d - off - a
            if x > XCHECK_MDEG or x < -XCHECK_MDEG:
                n = s[b + _L_XC_MS] + 1
                s[b + _L_XC_MS] = n
                if n > XCHECK_MS:
                    live |= T_ENC_XCHECK
                    use_drive |= bit
                    vleg = leg
                    vval = x
            else:
                s[b + _L_XC_MS] = 0
        if enc_bad:
            live |= T_HIP_ENC
            if vleg < 0:
                vleg = leg
                vval = a
            if not can_sub:
                imm = 1                        # no substitute: T_HIP_ENC acts at once
                toff |= bit
        if (enc_bad or use_drive & bit) and can_sub:
            a = d - off
        elif use_drive & bit:
            toff |= bit                        # neither source can be trusted
        meas[_M_HIP_L + leg] = a
        s[b + _L_PREV_HIP] = a
        s[b + _L_HAVE_PREV] = 1
        # drives: link and fault, per leg
        if sf & (SF_BUS_OFF | (SF_DRIVE_LINK_L << leg)):
            n = s[b + _L_DRV_MS] + 1
            s[b + _L_DRV_MS] = n
            if n > DRIVE_LINK_MS:
                live |= T_DRIVE_LINK
                toff |= bit
        else:
            s[b + _L_DRV_MS] = 0
        if sf & (SF_DRIVE_FAULT_L << leg):
            live |= T_DRIVE_FAULT
            toff |= bit
        # drive torque follows the command of 2..4 ticks earlier (drive latency)
        if not drv_bad and tq_full:
            tq = meas[_M_DRV_TQ_L + leg]
            if tq > TORQUE_DRIVE_MAX_MNM or tq < -TORQUE_DRIVE_MAX_MNM:
                live |= T_TORQUE
                vleg = leg
                vval = tq
            r0 = _S_TQ + leg * _TQ_RING
            best = tq - s[r0 + ((tq_i - 2) & _TQ_MASK)]
            if best < 0:
                best = -best
            e = tq - s[r0 + ((tq_i - 3) & _TQ_MASK)]
            if e < 0:
                e = -e
            if e < best:
                best = e
            e = tq - s[r0 + ((tq_i - 4) & _TQ_MASK)]
            if e < 0:
                e = -e
            if e < best:
                best = e
            if best > TORQUE_FOLLOW_MNM:
                n = s[b + _L_TQF_MS] + 1
                s[b + _L_TQF_MS] = n
                if n > TORQUE_FOLLOW_MS:
                    live |= T_TORQUE
                    vleg = leg
                    vval = best
            else:
                s[b + _L_TQF_MS] = 0
        else:
            s[b + _L_TQF_MS] = 0
        # tracking (active states) and the walking envelope, against last tick's reference
        if sb & _SB_ACTIVE and not toff & bit:
            e = out[_O_REF_L + leg] - a
            if e > TRACK_MAX_MDEG or e < -TRACK_MAX_MDEG:
                n = s[b + _L_TRACK_MS] + 1
                s[b + _L_TRACK_MS] = n
                if n > TRACK_MS:
                    live |= T_TRACKING
                    vleg = leg
                    vval = e
            else:
                s[b + _L_TRACK_MS] = 0
        else:
            s[b + _L_TRACK_MS] = 0
        if sb & _SB_WALK and (a < env_lo or a > env_hi):
            n = s[b + _L_ENV_MS] + 1
            s[b + _L_ENV_MS] = n
            if n > ENVELOPE_MS:
                live |= T_ENVELOPE
                vleg = leg
                vval = a
        else:
            s[b + _L_ENV_MS] = 0

    if sf & (SF_KNEE_ENC_L | SF_KNEE_ENC_R):
        live |= T_KNEE_ENC
    if sf & SF_ENC_EVENT:
        warn |= W_ENC

    # --- IMU: staleness and plausibility ----------------------------------------------------
    if sf & SF_IMU:
        warn |= W_IMU
        n = s[_S_IMU_MS]
        if n < _CNT_MAX:
            n += 1
        s[_S_IMU_MS] = n
        if n > IMU_TRIP_MS:
            live |= T_IMU
    else:
        s[_S_IMU_MS] = 0
    if sf & SF_IMU_EVENT:
        warn |= W_IMU
    p = meas[_M_PITCH]
    if sb & _SB_UPRIGHT and not sf & SF_IMU and (p > PITCH_MAX_MDEG or p < -PITCH_MAX_MDEG):
        n = s[_S_PITCH_MS]
        if n < _CNT_MAX:
            n += 1
        s[_S_PITCH_MS] = n
        if n > PITCH_MS:
            live |= T_IMU
    else:
        s[_S_PITCH_MS] = 0

    # --- knees: lock verification, clutch and stepper faults --------------------------------
    kl = meas[_M_KNEE_LOCKED]
    kc = out[_O_KNEE_CMD]
    seen = s[_S_KNEE_SEEN] | (kl & 3)
    s[_S_KNEE_SEEN] = seen
    lim = s[_S_LOCK_LIM]
    for leg in range(2):
        bit = 1 << leg
        i = _S_LEG + leg * _S_LEGW + _L_LOCK_MS
        if kc & bit and not kl & bit and seen & bit:
            n = s[i] + 1
            s[i] = n
            if n > lim:
                live |= T_KNEE_LOCK
        else:
            s[i] = 0
    if sf & (SF_KNEE_LOCK_L | SF_KNEE_LOCK_R):
        live |= T_KNEE_LOCK
    if sf & (SF_KNEE_DRV_L | SF_KNEE_DRV_R):
        live |= T_KNEE_DRV
    if sf & SF_KNEE_WARN:
        warn |= W_KNEE

    # --- tick time ----------------------------------------------------------------------------
    us = meas[_M_TICK_US]
    ov_t = s[_S_OV_T]
    ov_n = s[_S_OV_N]
    if ov_t > 0:
        ov_t -= 1
        if ov_t == 0:
            ov_n = 0
    if us > OVERRUN_US:
        warn |= W_OVERRUN
        r |= _R_OVERRUN
        if ov_n == 0:
            ov_t = OVERRUN_WINDOW
        ov_n += 1
        if us >= MISSED_US or ov_n >= OVERRUNS_TRIP:
            live |= T_OVERRUN
            vval = us
    s[_S_OV_T] = ov_t
    s[_S_OV_N] = ov_n

    # --- smart battery ------------------------------------------------------------------------
    if sf & SF_BATT_LINK:
        warn |= W_BATT_LINK
    else:
        pct = meas[_M_BATTERY_PCT]
        if 0 <= pct < BATT_LOW_PCT:
            warn |= W_LOW_BATT
        if 0 <= pct < BATT_CRIT_PCT:
            live |= T_BATTERY
        t = meas[_M_BATT_TEMP]
        if t > BATT_TEMP_MAX_DC or t < BATT_TEMP_MIN_DC:
            live |= T_BATTERY
    if sf & SF_BATT_ALARM:
        live |= T_BATTERY
    low = warn & (W_LOW_BATT | W_BATT_LINK)
    if low and not s[_S_LOW_WAS]:
        r |= _R_CUE_LOW
    s[_S_LOW_WAS] = low

    # --- links and log ------------------------------------------------------------------------
    if sf & SF_PILOT:
        warn |= W_PILOT
        if s[_S_PILOT_OK]:
            r |= _R_CUE_PILOT
        s[_S_PILOT_OK] = 0
    else:
        s[_S_PILOT_OK] = 1
    if sf & SF_LINK_ERR:
        warn |= W_LINK
    if sf & SF_LOG:
        warn |= W_LOG
    if sf & SF_CAN_WARN:
        warn |= W_CAN

    # --- latch (the trips after _raise() are trips | live), decide ---------------------------
    trips = s[_S_TRIPS]
    if live & ~trips:
        r |= _R_NEW
    trips |= live
    fault = 0
    stop = 0
    if trips:
        if (trips & IMMEDIATE) or imm or not sb & _SB_ACTIVE:
            fault = 1
        else:
            stop = 1                   # deferred: finish the step, FAULT when static
    if warn & W_PILOT or low:
        stop = 1                       # finish the current step, no continuous walking
    blk = 1 if (trips or low) else 0
    lv = live | s[_S_POST_LIVE]
    wn = warn | s[_S_NOTE]
    seen = s[_S_SEEN] | warn
    if (lv != s[_S_LIVE] or wn != s[_S_WARN] or seen != s[_S_SEEN] or fault != s[_S_FAULT]
            or stop != s[_S_STOP] or blk != s[_S_BLOCK] or toff != s[_S_TOFF]
            or use_drive != s[_S_USE_DRIVE]):
        r |= _R_SYNC
    s[_S_RAW] = live
    s[_S_LIVE] = lv
    s[_S_WARN] = wn
    s[_S_SEEN] = seen
    s[_S_VLEG] = vleg
    s[_S_VVAL] = vval
    s[_S_TOFF] = toff
    s[_S_USE_DRIVE] = use_drive
    s[_S_FAULT] = fault
    s[_S_STOP] = stop
    s[_S_BLOCK] = blk
    return r


def post_checks_plain(out, s, k, ctl_flags):
    """The plain twin of kernels.sup_post: reference continuity, the commanded-torque ring,
    torque saturation and the knee-unlock cross-check (may lock a knee in out[O_KNEE_CMD]), on
    the words of s; k unused.  Returns post's trip conditions (also kept in s[_S_POST_LIVE])."""
    sb = _STATE_BITS[s[_S_PST]]
    live = 0
    i = s[_S_TQ_I]
    for leg in range(2):
        b = _S_LEG + leg * _S_LEGW
        r = out[_O_REF_L + leg]
        if sb & _SB_ACTIVE and s[b + _L_REF_OK]:
            d = r - s[b + _L_PREV_REF]
            if d > REF_STEP_MAX_MDEG or d < -REF_STEP_MAX_MDEG:
                live |= T_TRAJ
        s[b + _L_PREV_REF] = r
        s[b + _L_REF_OK] = 1
        s[_S_TQ + leg * _TQ_RING + i] = out[_O_TAU_L + leg]
        if (ctl_flags >> (8 * leg)) & 1:
            n = s[b + _L_SAT_MS] + 1
            s[b + _L_SAT_MS] = n
            if n > SAT_MS:
                live |= T_TORQUE
        else:
            s[b + _L_SAT_MS] = 0
    s[_S_TQ_I] = (i + 1) & _TQ_MASK
    if s[_S_TQ_N] < _TQ_RING:
        s[_S_TQ_N] += 1
    # a knee may be commanded unlocked only where the seed unlocks it on purpose
    kc = out[_O_KNEE_CMD]
    allow = sb >> _SB_UNLOCK_SHIFT
    if allow == 1:
        allow = 1 << s[_S_SWING]
    bad = (~kc) & 3 & ~allow
    if bad:
        out[_O_KNEE_CMD] = kc | bad
        live |= T_KNEE_GUARD
    s[_S_POST_LIVE] = live
    return live


pre_checks = kernels.sup_pre or pre_checks_plain
post_checks = kernels.sup_post or post_checks_plain


def _bit_index(b):
    i = 0
    while b > 1:
        b >>= 1
        i += 1
    return i


def faults_names(word):
    """Host/background helper: (trip names, warning names, first trip name or None)."""
    trips = [TRIP_NAMES[i] for i in range(N_TRIPS) if word >> i & 1]
    warns = [WARNING_NAMES[i] for i in range(N_WARNINGS) if word >> (WARN_SHIFT + i) & 1]
    code = (word >> FIRST_SHIFT) & 15
    return trips, warns, (TRIP_NAMES[code - 1] if 0 < code <= N_TRIPS else None)


class Supervisor:
    def __init__(self):
        self.trips = 0             # latched until reset
        # The check results, copied from _s when one of them changes (_R_SYNC): plain attributes,
        # because a property on the class would make every attribute store of the instance
        # look through the class first (MicroPython's special-accessor path).
        self.warn = 0              # live this tick
        self.warn_seen = 0         # latched until reset
        self.live = 0              # trip conditions present this tick (reset needs 0)
        self.fault = 0             # what the FSM gets this tick (0/1)
        self.stop = 0              # walking must stop at the next static state
        self.block_walk = 0        # refuse first_step / single_stance entries
        self.torque_off = 0        # bit leg: command 0 torque (no drive or no measurement)
        self.use_drive = 0         # bit leg: the drive position replaces the hip encoder
        self.params_note = 0       # W_PARAMS from boot (note_params)
        self.learned = bytearray(2)        # per leg: the drive-vs-encoder offset is learned
        self.offset = array("i", [0, 0])   # drive position - hip encoder, mdeg
        self._plan = None          # the plan whose limits are in _s (see pre())
        self.cue = 0               # one-shot cue for this tick's actuate()
        self.ticks = 0
        self.first_code = 0        # T index + 1 of the first trip since the last reset
        # faults_word(), kept where trips, warn_seen or first_code change (the log record takes
        # it every tick: one attribute instead of three and the shifts)
        self.log_word = 0
        self.first_tick = -1
        self.first_state = -1
        self.first_leg = -1
        self.first_value = 0
        self.trip_count = 0        # trips (bit onsets) since boot
        self.resets = 0
        self.reset_refused = 0
        self.refused_walks = 0
        self.overruns = 0
        self.back_held = 0         # set by the loop from the pilot events
        self.fwd_held = 0
        self.hold_ref = array("i", [0, 0])
        # every per-tick check's state and result (layout _S_*: pre_checks / post_checks)
        self._s = array("i", [0] * _S_WORDS)
        self._back_ms = 0
        # reset handshake (tick <-> background)
        self._reset_phase = 0      # 1 requested by the tick, 2 waiting for the tick to clear
        self._clear_req = 0
        self._cleared = 0

    # ================================================================== background
    def envelope(self, plan):
        """(lo, hi) mdeg: the walking envelope around the planned extremes of `plan` (the plan
        the FSM runs; the tick computes the same two sums inline)."""
        return (plan.walk_lo_mdeg - ENVELOPE_MARGIN_MDEG, plan.walk_hi_mdeg + ENVELOPE_MARGIN_MDEG)

    def lock_timeout(self, plan):
        """ms a commanded-locked knee may read unlocked before T_KNEE_LOCK, under `plan`."""
        return plan.lock_timeout_ms + _KNEE_LOCK_SLACK_MS

    def note_params(self, source, slot_reasons=None, newest_ok=1):
        """Boot: record how the parameter set was obtained (ParamStore.load()).  A damaged slot
        or a fall-back to defaults is a W_PARAMS warning (logged, cue), never a silent use."""
        bad = 0
        if slot_reasons is not None:
            for r in slot_reasons:
                if r != P.R_OK and r != P.R_BAD_VERSION:
                    bad = 1
        if source == "defaults" and slot_reasons is not None:
            bad = 1
        if not newest_ok:
            bad = 1
        self.params_note = W_PARAMS if bad else 0
        self._s[_S_NOTE] = self.params_note
        if bad:
            self.warn_seen |= W_PARAMS
            self.log_word = self.faults_word()
            self.cue = _CUE_REJECTED
        return bad

    def background(self, fsm, meas):
        """The pilot-side reset (docs/safety.md "Reset"): requested by the tick after a 3 s
        backward hold in FAULT; accepted only when no trip condition is live.  Two phases, so the
        FSM sees a clear fault input before reset_fault() (docs/fsm.md row 19)."""
        ph = self._reset_phase
        if ph == 1:
            if fsm.state != F.FAULT or self.live:
                self.reset_refused += 1
                self.cue = _CUE_REJECTED
                self._reset_phase = 0
                return 0
            self._cleared = 0
            self._clear_req = 1
            self._reset_phase = 2
            return 0
        if ph == 2 and self._cleared:
            self._reset_phase = 0
            self._cleared = 0
            if fsm.state != F.FAULT or self.trips:
                return 0
            target, swing = self.landing(fsm, meas)
            fsm.swing = swing
            ok = fsm.reset_fault(target)
            if ok:
                self.resets += 1
            else:
                self.reset_refused += 1
            return ok
        return 0

    def landing(self, fsm, meas):
        """(target state, swing to set before reset_fault) from the measured posture: chair
        states keep the FSM's default; upright, hips >= SPLIT_MDEG apart -> static split stance
        with the back (more extended) leg as the swing role, else standing."""
        s, flip = fsm.fault_landing()
        if s == F.SEATED or s == F.BENT_FORWARD:
            return s, fsm.swing
        a0 = meas[_M_HIP_L]
        a1 = meas[_M_HIP_L + 1]
        if a0 - a1 >= SPLIT_MDEG or a1 - a0 >= SPLIT_MDEG:
            target = F.STATIC_SPLIT_STANCE
            back = 0 if a0 < a1 else 1
        else:
            target = F.STANDING
            back = fsm.swing
        used = flip if target == s else 0
        return target, back ^ used

    def faults_word(self):
        return (self.trips | (self.warn_seen << WARN_SHIFT) | (self.first_code << FIRST_SHIFT))

    # ================================================================== tick
    def _raise(self, live, state, leg, value):
        # Latch new trip bits; the first one since the last reset keeps its details.
        new = live & ~self.trips
        if new:
            if not self.trips:
                self.first_code = _bit_index(new & -new) + 1
                self.first_tick = self.ticks
                self.first_state = state
                self.first_leg = leg
                self.first_value = value
                self.cue = _CUE_FAULT
            self.trips |= live
            self.log_word = self.faults_word()
            self.trip_count += 1

    def gate_forward(self, fwd_edge, state):
        """Refuse a new walk (first_step from standing, single_stance from static split stance)
        while the battery is low or a deferred trip waits.  Returns the edge to pass on."""
        if fwd_edge and self.block_walk and (state == F.STANDING or state == F.STATIC_SPLIT_STANCE):
            self.refused_walks += 1
            self.cue = _CUE_LOW_BATTERY if self.warn & (W_LOW_BATT | W_BATT_LINK) else _CUE_REJECTED
            return 0
        return fwd_edge

    def pre(self, meas, out, fsm):
        """Before the FSM step: check the inputs, sanitise the hip angles (in place), decide the
        fault input, stop request and torque-off.  `out` still holds the previous tick's
        outputs.  Returns the FSM fault input (0/1).  The checks themselves are pre_checks (one
        kernel call); what stays here is their inputs and the rare paths."""
        self.ticks = (self.ticks + 1) & _MASK30
        if self._clear_req:
            self._clear()
        s = self._s
        st = fsm.state
        # The running set's limits, read from the plan the FSM runs (the loop switches the plan
        # and everything derived from its set in one tick: docs/fsm.md).
        # A plan is never rebuilt while it runs (the loop derives into the spare and swaps), so
        # its limits are copied into _s once per plan object.
        plan = fsm.plan
        if plan is not self._plan:
            self._plan = plan
            s[_S_ENV_LO] = plan.walk_lo_mdeg - ENVELOPE_MARGIN_MDEG
            s[_S_ENV_HI] = plan.walk_hi_mdeg + ENVELOPE_MARGIN_MDEG
            s[_S_LOCK_LIM] = plan.lock_timeout_ms + _KNEE_LOCK_SLACK_MS
        s[_S_ST] = st
        if st == _ST_FAULT and not self.trips and fsm.fault_reason == _FAULT_KNEE_TIMEOUT:
            self._raise(T_KNEE_LOCK, fsm.fault_from, -1, 0)   # the FSM tripped on its own
        s[_S_TRIPS] = self.trips
        r = pre_checks(meas, out, s, _K)
        if r:
            self._pre_rare(r, st)
        # --- pilot-side reset: backward held in FAULT -----------------------------------------
        if st == _ST_FAULT and self.back_held and not self.fwd_held:
            self._back_ms += 1
            if self._back_ms == RESET_HOLD_MS and self._reset_phase == 0:
                self._reset_phase = 1
        elif self._back_ms:
            self._back_ms = 0
        return self.fault

    def _pre_rare(self, r, st):
        # pre_checks asked for an overrun count, a cue or a latch (in the order the checks ran:
        # a new first trip's cue wins over the battery and pilot cues)
        if r & _R_OVERRUN:
            self.overruns += 1
        if r & _R_CUE_LOW:
            self.cue = _CUE_LOW_BATTERY
        if r & _R_CUE_PILOT:
            self.cue = _CUE_PILOT_LOST
        s = self._s
        if r & _R_NEW:
            self._raise(s[_S_RAW], st, s[_S_VLEG], s[_S_VVAL])
        if r & _R_SYNC:
            self.live = s[_S_LIVE]
            self.warn = s[_S_WARN]
            self.warn_seen |= s[_S_SEEN]
            self.log_word = self.faults_word()
            self.fault = s[_S_FAULT]
            self.stop = s[_S_STOP]
            self.block_walk = s[_S_BLOCK]
            self.torque_off = s[_S_TOFF]
            self.use_drive = s[_S_USE_DRIVE]
            for leg in range(2):
                b = _S_LEG + leg * _S_LEGW
                self.learned[leg] = s[b + _L_LEARNED]
                self.offset[leg] = s[b + _L_OFFSET]

    def _clear(self):
        self._clear_req = 0
        self.trips = 0
        self.warn_seen = 0
        self.first_code = 0
        self.log_word = 0
        self.first_tick = -1
        self.first_state = -1
        self.first_leg = -1
        self.first_value = 0
        self.use_drive = 0
        s = self._s
        s[_S_SEEN] = 0
        s[_S_USE_DRIVE] = 0
        s[_S_POST_LIVE] = 0
        s[_S_OV_N] = 0
        for leg in range(2):
            b = _S_LEG + leg * _S_LEGW
            s[b + _L_JUMPS] = 0
            s[b + _L_XC_MS] = 0
            s[b + _L_TRACK_MS] = 0
            s[b + _L_ENV_MS] = 0
            s[b + _L_TQF_MS] = 0
            s[b + _L_SAT_MS] = 0
            s[b + _L_LOCK_MS] = 0
            s[b + _L_REF_OK] = 0
        self._cleared = 1

    def capture_hold(self, out, meas):
        """On the tick FAULT is entered (before this tick's references are written): hold the
        last reference, or the measured angle when the reference itself is suspect."""
        for leg in range(2):
            if self.trips & _HOLD_MEASURED:
                h = meas[_M_HIP_L + leg]
            else:
                h = out[_O_REF_L + leg]
            if h < HOLD_MIN_MDEG:
                h = HOLD_MIN_MDEG
            elif h > HOLD_MAX_MDEG:
                h = HOLD_MAX_MDEG
            self.hold_ref[leg] = h

    def trip_knee_guard(self, state, legs):
        """The knee gate (knee_gate.py) gave up waiting for an unloaded leg: T_KNEE_GUARD."""
        self._raise(T_KNEE_GUARD, state, 0 if legs & 1 else 1, 0)

    def post(self, out, ctl_flags, fsm):
        """After the controller, before actuate(): reference continuity, torque saturation, the
        knee-unlock cross-check (overrides out[O_KNEE_CMD]) and the one-shot cue.  The checks
        are post_checks (one kernel call)."""
        s = self._s
        st = fsm.state
        s[_S_PST] = st
        s[_S_SWING] = fsm.swing
        live = post_checks(out, s, _K, ctl_flags)
        if live & ~self.trips:
            self._raise(live, st, -1, 0)
        c = self.cue
        out[_O_CUE] = c
        if c:
            self.cue = 0
