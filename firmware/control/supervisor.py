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
# (walking envelope, knee-lock time) are read from fsm.plan, the running set.
#
# Log word (SD record field `faults`, bits 0..29): trips latched since the last reset in bits
# 0..14, warnings seen since the last reset in bits 15..25, the first trip's code (T index + 1)
# in bits 26..29.  The first trip's details stay in .first_* (tick, state, leg, value).
from array import array

from firmware.compat import const
from firmware import params as P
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
_UPRIGHT = bytes((0, 0, 0, 0, 0, 1, 0, 1, 1, 1, 1, 1, 0))
_WALK = bytes((0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 0, 0))
_SWING_UNLOCK = bytes((0, 0, 0, 0, 0, 0, 3, 1, 0, 1, 1, 0, 0))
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
        self.warn = 0              # live this tick
        self.warn_seen = 0         # latched until reset
        self.live = 0              # trip conditions present this tick (reset needs 0)
        self.fault = 0             # what the FSM gets this tick (0/1)
        self.stop = 0              # walking must stop at the next static state
        self.block_walk = 0        # refuse first_step / single_stance entries
        self.torque_off = 0        # bit leg: command 0 torque (no drive or no measurement)
        self.use_drive = 0         # bit leg: the drive position replaces the hip encoder
        self.cue = 0               # one-shot cue for this tick's actuate()
        self.ticks = 0
        self.first_code = 0        # T index + 1 of the first trip since the last reset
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
        self.params_note = 0       # W_PARAMS from boot (note_params)
        self.hold_ref = array("i", [0, 0])
        # hips
        self._prev_hip = array("i", [0, 0])
        self._have_prev = bytearray(2)
        self._jumps = bytearray(2)
        self._learn_n = array("i", [0, 0])
        self._learn_sum = array("i", [0, 0])
        self.learned = bytearray(2)
        self.offset = array("i", [0, 0])   # drive position - hip encoder, mdeg
        self._xc_ms = array("i", [0, 0])
        self._env_ms = array("i", [0, 0])
        self._track_ms = array("i", [0, 0])
        self._prev_ref = array("i", [0, 0])
        self._ref_ok = bytearray(2)
        self._tq = array("i", [0] * (2 * _TQ_RING))
        self._tq_i = 0
        self._tq_n = 0
        self._tqf_ms = array("i", [0, 0])
        self._sat_ms = array("i", [0, 0])
        # other debouncers
        self._drv_ms = array("i", [0, 0])
        self._imu_ms = 0
        self._pitch_ms = 0
        self._lock_ms = array("i", [0, 0])
        self._knee_seen_locked = 0
        self._ov_n = 0
        self._ov_t = 0
        self._back_ms = 0
        self._post_live = 0
        self._pilot_was_ok = 0
        self._low_was = 0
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
        if bad:
            self.warn_seen |= W_PARAMS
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
        outputs.  Returns the FSM fault input (0/1)."""
        self.ticks = (self.ticks + 1) & _MASK30
        if self._clear_req:
            self._clear()
        sf = meas[_M_SENSOR_FLAGS]
        st = fsm.state
        # The running set's limits, read from the plan the FSM runs (the loop switches the plan
        # and everything derived from its set in one tick: docs/fsm.md).
        plan = fsm.plan
        env_lo = plan.walk_lo_mdeg - ENVELOPE_MARGIN_MDEG
        env_hi = plan.walk_hi_mdeg + ENVELOPE_MARGIN_MDEG
        live = 0
        warn = 0
        vleg = -1
        vval = 0
        toff = 0
        imm = 0

        # --- hips: range, rate, learned offset, cross-check, substitution ---------------------
        # (the per-leg arrays in locals: one attribute lookup per tick instead of one per use)
        prev_hip = self._prev_hip
        jumps = self._jumps
        learn_sum = self._learn_sum
        learn_n = self._learn_n
        xc_ms = self._xc_ms
        drv_ms = self._drv_ms
        tqf_ms = self._tqf_ms
        track_ms = self._track_ms
        env_ms = self._env_ms
        have_prev = self._have_prev
        learned = self.learned
        offset = self.offset
        tq_ring = self._tq
        tq_i = self._tq_i
        tq_full = self._tq_n >= _TQ_RING
        active = _ACTIVE[st]
        walk = _WALK[st]
        for leg in range(2):
            a = meas[_M_HIP_L + leg]
            d = meas[_M_DRV_POS_L + leg]
            enc_bad = sf & (SF_HIP_ENC_L << leg)
            drv_bad = (sf & ((SF_DRIVE_LINK_L | SF_DRIVE_FAULT_L) << leg)) | (sf & SF_BUS_OFF)
            if not enc_bad:
                if a < HIP_MIN_MDEG or a > HIP_MAX_MDEG:
                    enc_bad = 1
                elif have_prev[leg]:
                    step = a - prev_hip[leg]
                    if step > ENC_STEP_MAX_MDEG or step < -ENC_STEP_MAX_MDEG:
                        warn |= W_ENC
                        j = jumps[leg] + 1
                        if j >= ENC_JUMPS_TRIP:
                            j = ENC_JUMPS_TRIP
                            enc_bad = 1
                        else:
                            a = prev_hip[leg]      # hold one implausible sample
                        jumps[leg] = j
                    else:
                        jumps[leg] = 0
            if not learned[leg] and not enc_bad and not drv_bad:
                x = d - a
                if -_DIFF_CAP < x < _DIFF_CAP:
                    learn_sum[leg] += x
                    n = learn_n[leg] + 1
                    learn_n[leg] = n
                    if n >= LEARN_TICKS:
                        offset[leg] = learn_sum[leg] >> _LEARN_SHIFT
                        learned[leg] = 1
            can_sub = learned[leg] and not drv_bad
            if learned[leg] and not enc_bad and not drv_bad:
                x = d - offset[leg] - a
                if x > XCHECK_MDEG or x < -XCHECK_MDEG:
                    n = xc_ms[leg] + 1
                    xc_ms[leg] = n
                    if n > XCHECK_MS:
                        live |= T_ENC_XCHECK
                        self.use_drive |= 1 << leg
                        vleg = leg
                        vval = x
                else:
                    xc_ms[leg] = 0
            if enc_bad:
                live |= T_HIP_ENC
                if vleg < 0:
                    vleg = leg
                    vval = a
                if not can_sub:
                    imm |= T_HIP_ENC
                    toff |= 1 << leg
            if (enc_bad or (self.use_drive >> leg) & 1) and can_sub:
                a = d - offset[leg]
            elif (self.use_drive >> leg) & 1:
                toff |= 1 << leg                      # neither source can be trusted
            meas[_M_HIP_L + leg] = a
            prev_hip[leg] = a
            have_prev[leg] = 1
            # drives: link and fault, per leg
            if sf & (SF_BUS_OFF | (SF_DRIVE_LINK_L << leg)):
                n = drv_ms[leg] + 1
                drv_ms[leg] = n
                if n > DRIVE_LINK_MS:
                    live |= T_DRIVE_LINK
                    toff |= 1 << leg
            else:
                drv_ms[leg] = 0
            if sf & (SF_DRIVE_FAULT_L << leg):
                live |= T_DRIVE_FAULT
                toff |= 1 << leg
            # drive torque follows the command of 2..4 ticks earlier (drive latency)
            if not drv_bad and tq_full:
                tq = meas[_M_DRV_TQ_L + leg]
                if tq > TORQUE_DRIVE_MAX_MNM or tq < -TORQUE_DRIVE_MAX_MNM:
                    live |= T_TORQUE
                    vleg = leg
                    vval = tq
                # the closest of the commands 2, 3 and 4 ticks back (written out: no loop)
                r0 = leg * _TQ_RING
                best = tq - tq_ring[r0 + ((tq_i - 2) & _TQ_MASK)]
                if best < 0:
                    best = -best
                e = tq - tq_ring[r0 + ((tq_i - 3) & _TQ_MASK)]
                if e < 0:
                    e = -e
                if e < best:
                    best = e
                e = tq - tq_ring[r0 + ((tq_i - 4) & _TQ_MASK)]
                if e < 0:
                    e = -e
                if e < best:
                    best = e
                if best > TORQUE_FOLLOW_MNM:
                    n = tqf_ms[leg] + 1
                    tqf_ms[leg] = n
                    if n > TORQUE_FOLLOW_MS:
                        live |= T_TORQUE
                        vleg = leg
                        vval = best
                else:
                    tqf_ms[leg] = 0
            else:
                tqf_ms[leg] = 0
            # tracking (active states) and the walking envelope, against last tick's reference
            a = meas[_M_HIP_L + leg]
            if active and not (toff >> leg) & 1:
                e = out[_O_REF_L + leg] - a
                if e > TRACK_MAX_MDEG or e < -TRACK_MAX_MDEG:
                    n = track_ms[leg] + 1
                    track_ms[leg] = n
                    if n > TRACK_MS:
                        live |= T_TRACKING
                        vleg = leg
                        vval = e
                else:
                    track_ms[leg] = 0
            else:
                track_ms[leg] = 0
            if walk and (a < env_lo or a > env_hi):
                n = env_ms[leg] + 1
                env_ms[leg] = n
                if n > ENVELOPE_MS:
                    live |= T_ENVELOPE
                    vleg = leg
                    vval = a
            else:
                env_ms[leg] = 0

        if sf & (SF_KNEE_ENC_L | SF_KNEE_ENC_R):
            live |= T_KNEE_ENC
        if sf & SF_ENC_EVENT:
            warn |= W_ENC

        # --- IMU: staleness and plausibility ----------------------------------------------------
        if sf & SF_IMU:
            warn |= W_IMU
            self._imu_ms += 1
            if self._imu_ms > IMU_TRIP_MS:
                live |= T_IMU
        else:
            self._imu_ms = 0
        if sf & SF_IMU_EVENT:
            warn |= W_IMU
        p = meas[_M_PITCH]
        if _UPRIGHT[st] and not sf & SF_IMU and (p > PITCH_MAX_MDEG or p < -PITCH_MAX_MDEG):
            self._pitch_ms += 1
            if self._pitch_ms > PITCH_MS:
                live |= T_IMU
        else:
            self._pitch_ms = 0

        # --- knees: lock verification, clutch and stepper faults --------------------------------
        kl = meas[_M_KNEE_LOCKED]
        kc = out[_O_KNEE_CMD]
        self._knee_seen_locked |= kl & 3
        for leg in range(2):
            bit = 1 << leg
            if (kc & bit) and not (kl & bit) and (self._knee_seen_locked & bit):
                n = self._lock_ms[leg] + 1
                self._lock_ms[leg] = n
                if n > plan.lock_timeout_ms + _KNEE_LOCK_SLACK_MS:
                    live |= T_KNEE_LOCK
            else:
                self._lock_ms[leg] = 0
        if sf & (SF_KNEE_LOCK_L | SF_KNEE_LOCK_R):
            live |= T_KNEE_LOCK
        if sf & (SF_KNEE_DRV_L | SF_KNEE_DRV_R):
            live |= T_KNEE_DRV
        if sf & SF_KNEE_WARN:
            warn |= W_KNEE
        if st == F.FAULT and fsm.fault_reason == F.FAULT_KNEE_TIMEOUT and not self.trips:
            self._raise(T_KNEE_LOCK, fsm.fault_from, -1, 0)   # the FSM tripped on its own

        # --- tick time ----------------------------------------------------------------------------
        us = meas[_M_TICK_US]
        if self._ov_t > 0:
            self._ov_t -= 1
            if self._ov_t == 0:
                self._ov_n = 0
        if us > OVERRUN_US:
            warn |= W_OVERRUN
            self.overruns += 1
            if self._ov_n == 0:
                self._ov_t = OVERRUN_WINDOW
            self._ov_n += 1
            if us >= MISSED_US or self._ov_n >= OVERRUNS_TRIP:
                live |= T_OVERRUN
                vval = us

        # --- smart battery ------------------------------------------------------------------------
        pct = meas[_M_BATTERY_PCT]
        if sf & SF_BATT_LINK:
            warn |= W_BATT_LINK
        else:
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
        if low and not self._low_was:
            self.cue = _CUE_LOW_BATTERY
        self._low_was = low

        # --- links and log ------------------------------------------------------------------------
        if sf & SF_PILOT:
            warn |= W_PILOT
            if self._pilot_was_ok:
                self.cue = _CUE_PILOT_LOST
            self._pilot_was_ok = 0
        else:
            self._pilot_was_ok = 1
        if sf & SF_LINK_ERR:
            warn |= W_LINK
        if sf & SF_LOG:
            warn |= W_LOG
        if sf & SF_CAN_WARN:
            warn |= W_CAN

        # --- latch, decide ------------------------------------------------------------------------
        if live & ~self.trips:         # (the test _raise() starts with: no call on quiet ticks)
            self._raise(live, st, vleg, vval)
        live |= self._post_live
        self.live = live
        self.warn = warn | self.params_note
        self.warn_seen |= warn
        self.torque_off = toff
        trips = self.trips
        fault = 0
        stop = 0
        if trips:
            if (trips & IMMEDIATE) or imm or not _ACTIVE[st]:
                fault = 1
            else:
                stop = 1                   # deferred: finish the step, FAULT when static
        if warn & W_PILOT or low:
            stop = 1                       # finish the current step, no continuous walking
        self.stop = stop
        self.block_walk = 1 if (trips or low) else 0
        self.fault = fault
        # --- pilot-side reset: backward held in FAULT -----------------------------------------
        if st == F.FAULT and self.back_held and not self.fwd_held:
            self._back_ms += 1
            if self._back_ms == RESET_HOLD_MS and self._reset_phase == 0:
                self._reset_phase = 1
        else:
            self._back_ms = 0
        return fault

    def _clear(self):
        self._clear_req = 0
        self.trips = 0
        self.warn_seen = 0
        self.first_code = 0
        self.first_tick = -1
        self.first_state = -1
        self.first_leg = -1
        self.first_value = 0
        self.use_drive = 0
        self._post_live = 0
        for leg in range(2):
            self._jumps[leg] = 0
            self._xc_ms[leg] = 0
            self._track_ms[leg] = 0
            self._env_ms[leg] = 0
            self._tqf_ms[leg] = 0
            self._sat_ms[leg] = 0
            self._lock_ms[leg] = 0
            self._ref_ok[leg] = 0
        self._ov_n = 0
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
        knee-unlock cross-check (overrides out[O_KNEE_CMD]) and the one-shot cue."""
        st = fsm.state
        live = 0
        i = self._tq_i
        active = _ACTIVE[st]
        prev_ref = self._prev_ref
        ref_ok = self._ref_ok
        tq = self._tq
        sat_ms = self._sat_ms
        for leg in range(2):
            r = out[_O_REF_L + leg]
            if active and ref_ok[leg]:
                d = r - prev_ref[leg]
                if d > REF_STEP_MAX_MDEG or d < -REF_STEP_MAX_MDEG:
                    live |= T_TRAJ
            prev_ref[leg] = r
            ref_ok[leg] = 1
            tq[leg * _TQ_RING + i] = out[_O_TAU_L + leg]
            if (ctl_flags >> (8 * leg)) & 1:
                n = sat_ms[leg] + 1
                sat_ms[leg] = n
                if n > SAT_MS:
                    live |= T_TORQUE
            else:
                sat_ms[leg] = 0
        self._tq_i = (i + 1) & _TQ_MASK
        if self._tq_n < _TQ_RING:
            self._tq_n += 1
        # a knee may be commanded unlocked only where the seed unlocks it on purpose
        kc = out[_O_KNEE_CMD]
        allow = _SWING_UNLOCK[st]
        if allow == 1:
            allow = 1 << fsm.swing
        bad = (~kc) & 3 & ~allow
        if bad:
            out[_O_KNEE_CMD] = kc | bad
            live |= T_KNEE_GUARD
        if live & ~self.trips:
            self._raise(live, st, -1, 0)
        self._post_live = live
        out[_O_CUE] = self.cue
        self.cue = 0
