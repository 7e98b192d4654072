# Tests of firmware/control/supervisor.py and its integration in firmware/control/loop.py:
# every check of docs/safety.md (hazard table, column "test") and the reaction per state group.
# Expected values come from the hazard analysis and the seed, not from the code: the seed's
# hard stops (Section 2.3, ~-40 / +130 deg), knee clutch latency (Section 4.8, up to 200 ms),
# the FSM's knee rules (docs/fsm.md: knees locked in static states, only the swing / front knee
# may be unlocked while walking, both in sitting down) and the CiA 402 / SBS semantics.
# Plain asserts, zero-argument tests: pytest, MicroPython unix and WebAssembly ports.
from array import array

from firmware import params as P
from firmware.compat import heap_lock, heap_unlock
from firmware.control import fsm as F
from firmware.control import loop as L
from firmware.control import supervisor as S
from firmware.control.supervisor import Supervisor

SSS = F.STATIC_SPLIT_STANCE


# ---- a minimal FSM stand-in for unit checks of pre()/post() ---------------------------------
def _default_plan():
    from firmware.control import gait
    plan = gait.GaitPlan()
    gait.build(P.defaults(), plan)
    return plan


_PLAN = _default_plan()


class FakeFsm:
    def __init__(self, state=F.STANDING, swing=F.LEFT):
        self.state = state
        self.swing = swing
        self.fault_reason = F.FAULT_NONE
        self.fault_from = state
        self.changed = 0
        self.resets = []
        self.plan = _PLAN

    def fault_landing(self):
        return self.fault_from, 0

    def reset_fault(self, target=-1):
        self.resets.append(target)
        return 1


def new_meas(hip_l=0, hip_r=0, offset_l=0, offset_r=0):
    m = array("i", [0] * L.N_MEAS)
    m[L.M_HIP_L] = hip_l
    m[L.M_HIP_R] = hip_r
    m[L.M_DRV_POS_L] = hip_l + offset_l
    m[L.M_DRV_POS_R] = hip_r + offset_r
    m[L.M_KNEE_LOCKED] = 3
    m[L.M_BATTERY_PCT] = 90
    m[L.M_BATT_TEMP] = 250
    return m


def new_out(knees=3):
    o = array("i", [0] * L.N_OUT)
    o[L.O_KNEE_CMD] = knees
    return o


def feed(sup, fsm, meas, out, n, hip_l=None, drv_l=None, flags=None):
    """n ticks of pre()+post() with fixed inputs (values re-applied each tick: pre() may
    rewrite the hip angles in place)."""
    f = 0
    base_l = meas[L.M_HIP_L] if hip_l is None else hip_l
    base_r = meas[L.M_HIP_R]
    dl = meas[L.M_DRV_POS_L] if drv_l is None else drv_l
    for _ in range(n):
        meas[L.M_HIP_L] = base_l
        meas[L.M_HIP_R] = base_r
        meas[L.M_DRV_POS_L] = dl
        if flags is not None:
            meas[L.M_SENSOR_FLAGS] = flags
        f = sup.pre(meas, out, fsm)
        sup.post(out, 0, fsm)
    return f


def learned_sup(offset=7000, state=F.STANDING):
    sup = Supervisor()
    fsm = FakeFsm(state)
    meas = new_meas(1000, 1000, offset, offset)
    out = new_out()
    out[L.O_REF_L] = 1000
    out[L.O_REF_R] = 1000
    feed(sup, fsm, meas, out, S.LEARN_TICKS)
    return sup, fsm, meas, out


# ---- hips: learned offset, cross-check, substitution, range, rate ----------------------------
def test_drive_offset_is_learned_at_start_up():
    sup, fsm, meas, out = learned_sup(offset=7000)
    assert sup.learned[0] == 1 and sup.learned[1] == 1
    assert sup.offset[0] == 7000 and sup.offset[1] == 7000
    assert sup.trips == 0


def test_cross_check_within_bound_is_quiet():
    sup, fsm, meas, out = learned_sup(offset=7000)
    f = feed(sup, fsm, meas, out, 200, hip_l=1000, drv_l=1000 + 7000 + S.XCHECK_MDEG - 100)
    assert f == 0 and sup.trips == 0


def test_cross_check_mismatch_trips_and_trusts_the_drive():
    sup, fsm, meas, out = learned_sup(offset=7000)
    # the encoder reads 4 deg less than the drive says (a slipped magnet / stuck sensor)
    f = feed(sup, fsm, meas, out, S.XCHECK_MS, hip_l=1000, drv_l=1000 + 7000 + 4000)
    assert sup.trips == 0, "debounced: no trip before XCHECK_MS"
    f = feed(sup, fsm, meas, out, 2, hip_l=1000, drv_l=1000 + 7000 + 4000)
    assert sup.trips & S.T_ENC_XCHECK
    assert f == 1, "a cross-check failure stops at once"
    assert sup.use_drive & 1
    assert meas[L.M_HIP_L] == 5000, "the drive position (minus the offset) replaces the encoder"
    assert sup.first_code == 3 and sup.first_leg == 0 and sup.first_value == 4000


def test_invalid_encoder_walking_finishes_the_step_on_the_drive_position():
    sup, fsm, meas, out = learned_sup(offset=-3000)
    fsm.state = F.SINGLE_STANCE
    f = feed(sup, fsm, meas, out, 5, hip_l=1000, drv_l=20000 - 3000, flags=S.SF_HIP_ENC_L)
    assert sup.trips & S.T_HIP_ENC
    assert f == 0 and sup.stop == 1, "deferred: finish the step, stop at the next static state"
    assert meas[L.M_HIP_L] == 20000
    assert sup.torque_off == 0
    assert sup.block_walk == 1
    fsm.state = SSS
    f = feed(sup, fsm, meas, out, 1, hip_l=1000, drv_l=20000 - 3000, flags=S.SF_HIP_ENC_L)
    assert f == 1, "FAULT on reaching the static state"


def test_invalid_encoder_without_drive_is_immediate_with_torque_off():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.SINGLE_STANCE
    f = feed(sup, fsm, meas, out, 1, flags=S.SF_HIP_ENC_R | S.SF_DRIVE_LINK_R)
    assert f == 1
    assert sup.torque_off & 2, "no trustworthy angle for the right hip: nothing to command"


def test_one_implausible_sample_is_held_three_trip():
    sup, fsm, meas, out = learned_sup(offset=0)
    f = feed(sup, fsm, meas, out, 1, hip_l=1000 + 5000, drv_l=1000)
    assert sup.trips == 0 and sup.warn & S.W_ENC
    assert meas[L.M_HIP_L] == 1000, "the jump sample is replaced by the last good one"
    feed(sup, fsm, meas, out, 2, hip_l=1000 + 5000, drv_l=1000)
    assert sup.trips & S.T_HIP_ENC


def test_angle_beyond_the_hard_stops_is_implausible():
    # seed Section 2.3: hard stops near 40 deg extension and 130 deg flexion
    sup, fsm, meas, out = learned_sup(offset=0)
    feed(sup, fsm, meas, out, 1, hip_l=-46000, drv_l=1000)
    assert sup.trips & S.T_HIP_ENC
    sup2, fsm2, meas2, out2 = learned_sup(offset=0)
    feed(sup2, fsm2, meas2, out2, 1, hip_l=136000, drv_l=1000)
    assert sup2.trips & S.T_HIP_ENC


def test_knee_encoder_invalid_is_deferred():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.DOUBLE_STANCE
    f = feed(sup, fsm, meas, out, 1, flags=S.SF_KNEE_ENC_L)
    assert sup.trips & S.T_KNEE_ENC and f == 0 and sup.stop


# ---- IMU -------------------------------------------------------------------------------------------
def test_imu_stale_warns_then_trips_after_200_ms():
    sup, fsm, meas, out = learned_sup()
    feed(sup, fsm, meas, out, S.IMU_TRIP_MS, flags=S.SF_IMU)
    assert sup.trips == 0 and sup.warn_seen & S.W_IMU
    f = feed(sup, fsm, meas, out, 1, flags=S.SF_IMU)
    assert sup.trips & S.T_IMU and f == 1, "standing is static: FAULT at once"


def test_imu_fifo_events_only_warn():
    sup, fsm, meas, out = learned_sup()
    feed(sup, fsm, meas, out, 500, flags=S.SF_IMU_EVENT)
    assert sup.trips == 0 and sup.warn_seen & S.W_IMU


def test_implausible_torso_pitch_while_upright():
    sup, fsm, meas, out = learned_sup()
    meas[L.M_PITCH] = 70000
    feed(sup, fsm, meas, out, S.PITCH_MS + 1)
    assert sup.trips & S.T_IMU
    sup2 = Supervisor()
    fsm2 = FakeFsm(F.SEATED)          # seated: the torso leans on the backrest, no check
    feed(sup2, fsm2, meas, new_out(), 500)
    assert sup2.trips == 0


# ---- drives -----------------------------------------------------------------------------------------
def test_drive_link_loss_trips_after_debounce_and_cuts_torque():
    sup, fsm, meas, out = learned_sup()
    feed(sup, fsm, meas, out, S.DRIVE_LINK_MS, flags=S.SF_DRIVE_LINK_L)
    assert sup.trips == 0
    f = feed(sup, fsm, meas, out, 1, flags=S.SF_DRIVE_LINK_L)
    assert sup.trips & S.T_DRIVE_LINK and f == 1
    assert sup.torque_off == 1


def test_bus_off_cuts_both_legs():
    sup, fsm, meas, out = learned_sup()
    feed(sup, fsm, meas, out, S.DRIVE_LINK_MS + 1, flags=S.SF_BUS_OFF)
    assert sup.trips & S.T_DRIVE_LINK and sup.torque_off == 3


def test_drive_emcy_is_immediate_even_mid_swing():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.SINGLE_STANCE
    f = feed(sup, fsm, meas, out, 1, flags=S.SF_DRIVE_FAULT_R)
    assert sup.trips & S.T_DRIVE_FAULT and f == 1 and sup.torque_off == 2


def test_drive_torque_must_follow_the_command():
    sup, fsm, meas, out = learned_sup()
    out[L.O_TAU_L] = 40000
    meas[L.M_DRV_TQ_L] = 40000
    feed(sup, fsm, meas, out, 100)
    assert sup.trips == 0
    meas[L.M_DRV_TQ_L] = 0            # the drive stopped applying torque
    feed(sup, fsm, meas, out, S.TORQUE_FOLLOW_MS + 1)
    assert sup.trips & S.T_TORQUE


def test_drive_torque_beyond_peak_rating():
    sup, fsm, meas, out = learned_sup()
    out[L.O_TAU_R] = 160000
    meas[L.M_DRV_TQ_R] = 170000       # 152 N*m peak (seed Section 2.3) + 10 % exceeded
    feed(sup, fsm, meas, out, 1)
    assert sup.trips & S.T_TORQUE


def test_sustained_saturation_trips():
    sup, fsm, meas, out = learned_sup()
    for _ in range(S.SAT_MS + 1):
        sup.pre(meas, out, fsm)
        sup.post(out, 1 << 8, fsm)    # controller F_SATURATED on the right leg
    assert sup.trips & S.T_TORQUE


# ---- knees ------------------------------------------------------------------------------------------
def test_knee_lock_not_confirmed_in_time():
    sup, fsm, meas, out = learned_sup()
    meas[L.M_KNEE_LOCKED] = 2         # left clutch dropped out of "locked" while commanded
    feed(sup, fsm, meas, out, sup.lock_timeout(fsm.plan))
    assert sup.trips == 0
    feed(sup, fsm, meas, out, 1)
    assert sup.trips & S.T_KNEE_LOCK
    # the default timeout covers the seed's 200 ms clutch delay (Section 4.8) with margin
    assert sup.lock_timeout(fsm.plan) > 200


def test_knee_never_locked_since_boot_does_not_trip():
    # at boot the clutches home; the FSM's guards keep the pilot seated until they confirm
    sup = Supervisor()
    fsm = FakeFsm(F.SEATED)
    meas = new_meas()
    meas[L.M_KNEE_LOCKED] = 0
    feed(sup, fsm, meas, new_out(), 2000)
    assert sup.trips == 0


def test_clutch_fault_and_stepper_driver_fault_are_immediate():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.SINGLE_STANCE
    assert feed(sup, fsm, meas, out, 1, flags=S.SF_KNEE_LOCK_R) == 1
    assert sup.trips & S.T_KNEE_LOCK
    sup2, fsm2, meas2, out2 = learned_sup()
    fsm2.state = F.FIRST_STEP
    assert feed(sup2, fsm2, meas2, out2, 1, flags=S.SF_KNEE_DRV_L) == 1
    assert sup2.trips & S.T_KNEE_DRV
    sup3, fsm3, meas3, out3 = learned_sup()
    feed(sup3, fsm3, meas3, out3, 10, flags=S.SF_KNEE_WARN)
    assert sup3.trips == 0 and sup3.warn_seen & S.W_KNEE


def test_fsm_knee_timeout_is_recorded():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.FAULT
    fsm.fault_reason = F.FAULT_KNEE_TIMEOUT
    fsm.fault_from = F.SINGLE_STANCE
    feed(sup, fsm, meas, out, 1)
    assert sup.trips & S.T_KNEE_LOCK and sup.first_state == F.SINGLE_STANCE


def _guard(state, swing, kc):
    sup = Supervisor()
    fsm = FakeFsm(state, swing)
    out = new_out(kc)
    sup.pre(new_meas(), out, fsm)
    sup.post(out, 0, fsm)
    return sup, out[L.O_KNEE_CMD]


def test_loaded_knee_unlock_is_overridden():
    # docs/fsm.md: static states lock both knees; walking unlocks only the swing / front knee
    for st in (F.SEATED, F.BENT_FORWARD, F.STANDING, F.STANDING_UP, F.FEET_TOGETHER, F.FAULT):
        for kc in (0, 1, 2):
            sup, got = _guard(st, F.LEFT, kc)
            assert got == 3, (st, kc)
            assert sup.trips & S.T_KNEE_GUARD
    # single stance / first step / double stance, and static split stance (whose back knee
    # goes first when the pilot walks on, fsm.releasing): the stance-role knee stays locked
    for st in (F.FIRST_STEP, F.SINGLE_STANCE, F.DOUBLE_STANCE, SSS):
        sup, got = _guard(st, F.LEFT, 1)          # left = swing locked, right (stance) unlocked
        assert got == 3 and sup.trips & S.T_KNEE_GUARD


def test_seed_unlocks_pass_the_guard():
    for st in (F.FIRST_STEP, F.SINGLE_STANCE, F.DOUBLE_STANCE, SSS):
        sup, got = _guard(st, F.RIGHT, 1)         # right = swing role unlocked: by design
        assert got == 1 and sup.trips == 0
    sup, got = _guard(F.SITTING_DOWN, F.LEFT, 0)  # "The knees are unlocked" (Section 4.5)
    assert got == 0 and sup.trips == 0


# ---- references -----------------------------------------------------------------------------------
def test_reference_discontinuity_in_an_active_state():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.SINGLE_STANCE
    for r in range(1000, 20000, 300):    # 300 deg/s: a fast swing, continuous
        out[L.O_REF_L] = r
        sup.pre(meas, out, fsm)
        sup.post(out, 0, fsm)
    assert sup.trips == 0
    out[L.O_REF_L] = 20000 + 5000     # 5 deg in one tick
    sup.post(out, 0, fsm)
    assert sup.trips & S.T_TRAJ


def test_static_set_point_change_is_not_a_discontinuity():
    # a therapist's new walking angle applies at once in static split stance (docs/fsm.md
    # "Plan swap"): the loose P regulation absorbs it; only active-state trajectories are checked
    sup, fsm, meas, out = learned_sup()
    fsm.state = SSS
    out[L.O_REF_L] = 9000
    sup.post(out, 0, fsm)
    assert sup.trips == 0


def test_tracking_error_bound_in_active_states():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.STANDING_UP
    out[L.O_REF_L] = 1000 + S.TRACK_MAX_MDEG + 1000
    feed(sup, fsm, meas, out, S.TRACK_MS)
    assert not sup.trips & S.T_TRACKING   # (the reference step itself is a T_TRAJ here)
    feed(sup, fsm, meas, out, 1)
    assert sup.trips & S.T_TRACKING


def test_walking_envelope():
    sup, fsm, meas, out = learned_sup(offset=0)
    fsm.state = F.SINGLE_STANCE
    hi = sup.envelope(fsm.plan)[1]
    # default Table 4.2: 35 deg max flexion + 5 deg first-step extra + 25 deg margin
    assert hi == 65000
    for a in range(1000, hi + 2000, 1500):
        out[L.O_REF_L] = a
        feed(sup, fsm, meas, out, 1, hip_l=a, drv_l=a)
    feed(sup, fsm, meas, out, S.ENVELOPE_MS + 1, hip_l=hi + 1000, drv_l=hi + 1000)
    assert sup.trips & S.T_ENVELOPE


# ---- deadline --------------------------------------------------------------------------------------
def test_single_overrun_only_warns_repeated_or_missed_trips():
    sup, fsm, meas, out = learned_sup()
    meas[L.M_TICK_US] = 1200
    feed(sup, fsm, meas, out, 1)
    meas[L.M_TICK_US] = 300
    feed(sup, fsm, meas, out, 2000)
    assert sup.trips == 0 and sup.warn_seen & S.W_OVERRUN
    for _ in range(3):
        meas[L.M_TICK_US] = 1100
        feed(sup, fsm, meas, out, 1)
        meas[L.M_TICK_US] = 300
        feed(sup, fsm, meas, out, 100)
    assert sup.trips & S.T_OVERRUN
    sup2, fsm2, meas2, out2 = learned_sup()
    fsm2.state = F.SINGLE_STANCE
    meas2[L.M_TICK_US] = 2500         # one whole period missed
    f = feed(sup2, fsm2, meas2, out2, 1)
    assert sup2.trips & S.T_OVERRUN and f == 0 and sup2.stop, "deferred: finish the step"


# ---- battery ---------------------------------------------------------------------------------------
def test_low_battery_refuses_a_new_walk_only():
    sup, fsm, meas, out = learned_sup()
    meas[L.M_BATTERY_PCT] = S.BATT_LOW_PCT - 1
    feed(sup, fsm, meas, out, 1)
    assert sup.trips == 0 and sup.warn & S.W_LOW_BATT and sup.block_walk
    assert out[L.O_CUE] == 6 or sup.cue == 0    # low-battery cue played once
    assert sup.gate_forward(1, F.STANDING) == 0
    assert sup.gate_forward(1, SSS) == 0
    assert sup.gate_forward(1, F.BENT_FORWARD) == 1, "standing up / sitting down stay possible"
    assert sup.gate_forward(1, F.SEATED) == 1
    assert sup.refused_walks == 2
    fsm.state = F.DOUBLE_STANCE
    feed(sup, fsm, meas, out, 1)
    assert sup.stop == 1 and sup.trips == 0, "continuous walking ends at static split stance"


def test_critical_battery_and_alarms_trip_deferred():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.SINGLE_STANCE
    meas[L.M_BATTERY_PCT] = S.BATT_CRIT_PCT - 1
    f = feed(sup, fsm, meas, out, 1)
    assert sup.trips & S.T_BATTERY and f == 0 and sup.stop
    sup2, fsm2, meas2, out2 = learned_sup()
    meas2[L.M_BATT_TEMP] = 650        # 65.0 deg C
    feed(sup2, fsm2, meas2, out2, 1)
    assert sup2.trips & S.T_BATTERY
    sup3, fsm3, meas3, out3 = learned_sup()
    feed(sup3, fsm3, meas3, out3, 1, flags=S.SF_BATT_ALARM)
    assert sup3.trips & S.T_BATTERY


def test_battery_link_lost_warns_and_blocks_walks():
    sup, fsm, meas, out = learned_sup()
    meas[L.M_BATTERY_PCT] = 3         # stale value: not trusted while the link is bad
    feed(sup, fsm, meas, out, 10, flags=S.SF_BATT_LINK)
    assert sup.trips == 0 and sup.warn & S.W_BATT_LINK and sup.block_walk


# ---- pilot link, log ---------------------------------------------------------------------------
def test_pilot_link_lost_stops_walking_and_cues_once():
    sup, fsm, meas, out = learned_sup()
    fsm.state = F.DOUBLE_STANCE
    cues = 0
    for _ in range(50):
        meas[L.M_SENSOR_FLAGS] = S.SF_PILOT
        sup.pre(meas, out, fsm)
        sup.post(out, 0, fsm)
        if out[L.O_CUE] == 7:
            cues += 1
    assert cues == 1
    assert sup.trips == 0 and sup.stop == 1 and sup.warn_seen & S.W_PILOT


def test_log_and_link_problems_only_warn():
    sup, fsm, meas, out = learned_sup()
    feed(sup, fsm, meas, out, 100, flags=S.SF_LOG | S.SF_LINK_ERR | S.SF_CAN_WARN | S.SF_ENC_EVENT)
    assert sup.trips == 0
    w = sup.warn_seen
    assert w & S.W_LOG and w & S.W_LINK and w & S.W_CAN and w & S.W_ENC


# ---- log word, parameters --------------------------------------------------------------------------
def test_faults_word_layout():
    sup, fsm, meas, out = learned_sup()
    feed(sup, fsm, meas, out, 1, flags=S.SF_PILOT)
    feed(sup, fsm, meas, out, S.DRIVE_LINK_MS + 1, flags=S.SF_BUS_OFF | S.SF_PILOT)
    w = sup.faults_word()
    assert w & 0x7FFF == S.T_DRIVE_LINK
    assert (w >> 15) & 0x7FF == S.W_PILOT
    assert (w >> 26) == 5, "T_DRIVE_LINK is trip index 4: code 5"
    assert 0 <= w < (1 << 30)
    assert sup.log_word == w               # the copy the log record takes (10.15)
    # everything set still fits the record's 30 bits
    sup.trips = 0x7FFF
    sup.warn_seen = 0x7FF
    sup.first_code = 15
    assert sup.faults_word() < (1 << 30)


def test_damaged_parameter_slot_is_reported():
    sup = Supervisor()
    assert sup.note_params("slot1", [P.R_BAD_CRC, P.R_OK]) == 1
    assert sup.warn_seen & S.W_PARAMS
    sup2 = Supervisor()
    assert sup2.note_params("slot0", [P.R_OK, P.R_OK]) == 0
    assert sup2.warn_seen == 0
    sup3 = Supervisor()
    assert sup3.note_params("defaults", [P.R_BAD_CRC, P.R_BAD_CRC]) == 1


def test_envelope_follows_the_running_plan():
    # The walking envelope is the running plan's planned extremes widened by the margin: it
    # follows the plan the FSM runs, never parameters that are only staged (issue 11).
    from firmware.control import gait
    v = P.defaults()
    v[P.P_MAX_HIP_FLEXION_DEG] = 25000
    v[P.P_MAX_HIP_EXTENSION_DEG] = 5000
    plan = gait.GaitPlan()
    gait.build(v, plan)
    sup = Supervisor()
    lo, hi = sup.envelope(plan)
    assert hi == 25000 + v[P.P_FIRST_STEP_FLEXION_EXTRA_DEG] + S.ENVELOPE_MARGIN_MDEG
    # max_hip_extension_deg is extension beyond the kinematic heel strike (docs/gait.md
    # "Nodes"): the deepest planned extension is the end of double stance, kinematic point 2
    # minus the 5 deg
    k = gait.kinematics(v)
    want = (min(k["p1"], k["p2"]) - 5.0) * 1000 - S.ENVELOPE_MARGIN_MDEG
    assert abs(lo - want) <= 1
    # the tick uses the same envelope: a hip just inside passes, just outside trips
    fsm = FakeFsm(F.SINGLE_STANCE)
    fsm.plan = plan
    for angle, trips in ((hi - 100, 0), (hi + 100, 1)):
        sup = Supervisor()
        meas = new_meas(angle, 1000, 0, 0)
        out = new_out()
        out[L.O_REF_L] = angle
        out[L.O_REF_R] = 1000
        feed(sup, fsm, meas, out, S.ENVELOPE_MS + 5)
        assert bool(sup.trips & S.T_ENVELOPE) == bool(trips), angle


def test_landing_from_measured_posture():
    sup = Supervisor()
    fsm = FakeFsm(F.FAULT)
    fsm.fault_from = F.STANDING
    meas = new_meas(15000, -5000)     # left in front, right behind: split stance
    t, sw = sup.landing(fsm, meas)
    assert t == SSS and sw == F.RIGHT, "the swing role is the back leg (docs/fsm.md)"
    meas = new_meas(2000, 1000)
    assert sup.landing(fsm, meas)[0] == F.STANDING
    fsm.fault_from = F.SEATED
    assert sup.landing(fsm, new_meas(90000, 90000))[0] == F.SEATED


# ---- loop-level: reactions per state group, reset, allocation ----------------------------------
class LoopHw:
    """Loopback plant with fault knobs: hips follow the reference (1/8 per ms), the drive
    reports the hip angle + `drv_offset` and the commanded torque 3 ticks late, knees follow
    the lock command after 150 ms (seed Section 4.8: 100-200 ms)."""

    def __init__(self, start_mdeg):
        self.ready = 1
        self.angle = array("i", [start_mdeg, start_mdeg])
        self.vel = array("i", [0, 0])
        self.drv_offset = 12345
        self.flags = 0
        self.battery = 90
        self.knee_locked = 3
        self.knee_cmd = 3
        self.knee_timer = array("i", [0, 0])
        self.tq = array("i", [0] * 8)
        self.tq_i = 0
        self.ev = bytearray(8)
        self.ev_n = 0
        self.unlocked_loaded = 0
        self.loop = None
        self.max_knee_cmd_unlock_static = 0

    def attach(self, loop):
        self.loop = loop

    def push(self, ev):
        self.ev[self.ev_n] = ev
        self.ev_n += 1

    def pop_event(self):
        if self.ev_n:
            self.ev_n -= 1
            return self.ev[self.ev_n]
        return 0

    def read(self, meas):
        for leg in range(2):
            meas[L.M_HIP_L + leg] = self.angle[leg]
            meas[L.M_HIP_VEL_L + leg] = self.vel[leg]
            meas[L.M_DRV_POS_L + leg] = self.angle[leg] + self.drv_offset
            meas[L.M_DRV_TQ_L + leg] = self.tq[leg * 4 + ((self.tq_i + 1) & 3)]
        meas[L.M_KNEE_LOCKED] = self.knee_locked
        meas[L.M_SENSOR_FLAGS] = self.flags
        meas[L.M_BATTERY_PCT] = self.battery
        meas[L.M_BATT_TEMP] = 250

    def actuate(self, out):
        i = self.tq_i
        for leg in range(2):
            self.tq[leg * 4 + i] = out[L.O_TAU_L + leg]
            d = (out[L.O_REF_L + leg] - self.angle[leg]) >> 3
            self.angle[leg] += d
            self.vel[leg] = d * 1000
            bit = 1 << leg
            want = out[L.O_KNEE_CMD] & bit
            if want != (self.knee_cmd & bit):
                self.knee_cmd ^= bit
                self.knee_timer[leg] = 150
            if self.knee_timer[leg] > 0:
                self.knee_timer[leg] -= 1
                if self.knee_timer[leg] == 0:
                    self.knee_locked = (self.knee_locked & ~bit) | want
        self.tq_i = (i + 1) & 3

    def log(self, loop):
        pass

    def background(self):
        pass


def make_loop():
    v = P.defaults()
    seated = v[P.P_SEATED_ANGLE_DEG]
    hw = LoopHw(seated)
    lp = L.Loop(hw, v)
    hw.attach(lp)
    return lp, hw


def run_until(lp, hw, state, max_ticks):
    n = 0
    while lp.fsm.state != state and n < max_ticks:
        lp.tick()
        lp.background()
        n += 1
    return lp.fsm.state == state


def run_n(lp, n):
    for _ in range(n):
        lp.tick()
        lp.background()


def press(lp, hw, ev_press, ev_release, hold_ms=100):
    hw.push(ev_press)
    run_n(lp, hold_ms)
    hw.push(ev_release)
    run_n(lp, 1)


def stand_up(lp, hw):
    run_n(lp, 300)
    press(lp, hw, L.EV_FWD_PRESS, L.EV_FWD_RELEASE)
    assert run_until(lp, hw, F.BENT_FORWARD, 10000)
    run_n(lp, 300)
    press(lp, hw, L.EV_FWD_PRESS, L.EV_FWD_RELEASE)
    assert run_until(lp, hw, F.STANDING, 10000)
    run_n(lp, 300)


def walk_to_single_stance(lp, hw):
    stand_up(lp, hw)
    press(lp, hw, L.EV_FWD_PRESS, L.EV_FWD_RELEASE)
    assert run_until(lp, hw, SSS, 10000)
    run_n(lp, 300)
    hw.push(L.EV_FWD_PRESS)           # hold forward: continuous walking
    assert run_until(lp, hw, F.SINGLE_STANCE, 10000)


def test_loop_quiet_through_a_walk():
    lp, hw = make_loop()
    walk_to_single_stance(lp, hw)
    run_n(lp, 3000)
    assert lp.sup.trips == 0, S.faults_names(lp.sup.faults_word())
    assert lp.fsm.steps >= 3
    assert lp.sup.learned[0] and lp.sup.offset[0] == 12345


def test_loop_a_walk_on_that_gives_up_is_cued():
    # a walk-on press in static split stance whose back leg never shows unloaded gives up after
    # fsm.START_WAIT_MS (docs/fsm.md "Starting from static split stance"): the pilot gets the
    # "rejected" cue, as for any refused press
    from firmware.drivers.feedback import CUE_REJECTED
    lp, hw = make_loop()
    stand_up(lp, hw)
    press(lp, hw, L.EV_FWD_PRESS, L.EV_FWD_RELEASE)
    assert run_until(lp, hw, SSS, 10000)
    run_n(lp, 300)
    lp.gate.legs_unloaded = lambda meas, plan: 0      # the back leg keeps the weight
    hw.push(L.EV_FWD_PRESS)
    cues = 0
    for _ in range(F.START_WAIT_MS + 50):
        lp.tick()
        lp.background()
        if lp.out[L.O_CUE] == CUE_REJECTED:
            cues += 1
    assert lp.fsm.state == SSS and lp.fsm.start_timeouts == 1
    assert cues == 1


def test_loop_deferred_trip_finishes_the_step_then_faults_in_static_split_stance():
    lp, hw = make_loop()
    walk_to_single_stance(lp, hw)
    run_n(lp, 100)                    # mid-swing
    hw.flags = S.SF_KNEE_ENC_R        # a knee encoder dies: the step can still be finished
    seen = 0
    n = 0
    while lp.fsm.state != F.FAULT and n < 5000:
        lp.tick()
        lp.background()
        seen |= 1 << lp.fsm.state
        n += 1
    assert lp.fsm.state == F.FAULT
    assert lp.fsm.fault_from == SSS, "the step ended in static split stance before FAULT"
    assert seen & (1 << F.DOUBLE_STANCE)
    assert not seen & (1 << F.FIRST_STEP)
    assert lp.sup.first_code == 2     # T_KNEE_ENC
    run_n(lp, 10)
    assert lp.out[L.O_KNEE_CMD] == 3


def test_loop_immediate_trip_holds_the_current_reference():
    lp, hw = make_loop()
    walk_to_single_stance(lp, hw)
    run_n(lp, 150)
    ref_before = lp.out[L.O_REF_L]
    ref_before_r = lp.out[L.O_REF_R]
    hw.flags = S.SF_DRIVE_FAULT_L     # left drive EMCY mid-swing
    run_n(lp, 1)
    assert lp.fsm.state == F.FAULT
    assert lp.out[L.O_REF_L] == ref_before and lp.out[L.O_REF_R] == ref_before_r
    assert lp.out[L.O_TAU_L] == 0, "the faulted drive gets no torque"
    run_n(lp, 500)
    assert lp.out[L.O_REF_L] == ref_before, "the reference stays held"
    assert lp.out[L.O_KNEE_CMD] == 3


def test_loop_pilot_reset_needs_a_long_backward_press_and_no_live_fault():
    lp, hw = make_loop()
    stand_up(lp, hw)
    hw.flags = S.SF_IMU
    run_n(lp, S.IMU_TRIP_MS + 5)
    assert lp.fsm.state == F.FAULT
    # a long press while the condition is still live is refused
    hw.push(L.EV_BACK_PRESS)
    run_n(lp, S.RESET_HOLD_MS + 10)
    hw.push(L.EV_BACK_RELEASE)
    run_n(lp, 5)
    assert lp.fsm.state == F.FAULT and lp.sup.reset_refused == 1
    hw.flags = 0
    run_n(lp, 100)
    # a short press does nothing
    press(lp, hw, L.EV_BACK_PRESS, L.EV_BACK_RELEASE, 500)
    run_n(lp, 100)
    assert lp.fsm.state == F.FAULT
    # a 3 s press with nothing live: back to standing (hips together)
    hw.push(L.EV_BACK_PRESS)
    run_n(lp, S.RESET_HOLD_MS + 10)
    hw.push(L.EV_BACK_RELEASE)
    run_n(lp, 50)
    assert lp.fsm.state == F.STANDING, F.STATE_NAMES[lp.fsm.state]
    assert lp.sup.trips == 0 and lp.sup.resets == 1
    # the app channel has no path to this: reset is only via pilot events (see docs/safety.md)


def test_loop_low_battery_refuses_first_step_but_allows_sitting_down():
    lp, hw = make_loop()
    stand_up(lp, hw)
    hw.battery = 10
    run_n(lp, 10)
    press(lp, hw, L.EV_FWD_PRESS, L.EV_FWD_RELEASE)
    run_n(lp, 500)
    assert lp.fsm.state == F.STANDING and lp.sup.refused_walks == 1
    press(lp, hw, L.EV_BACK_PRESS, L.EV_BACK_RELEASE)
    assert run_until(lp, hw, F.SEATED, 10000)
    assert lp.sup.trips == 0


def test_loop_tick_allocates_nothing_through_trips():
    lp, hw = make_loop()
    stand_up(lp, hw)
    heap_lock()
    try:
        for i in range(400):
            if i == 100:
                hw.flags = S.SF_HIP_ENC_L
            if i == 200:
                hw.flags = S.SF_BUS_OFF | S.SF_PILOT | S.SF_LOG
            lp.tick()
    finally:
        heap_unlock()
    assert lp.fsm.state == F.FAULT
