# The one parameter table of the Phoenix firmware: ids, names, units, ranges, defaults, the
# validation rules, the serialized form and its persistence in two alternating block-device slots.
#
# Everything here runs in background() (it may allocate); the tick only reads ParamSet.values
# and the pids below.  docs/parameters.md is generated from TABLE by tools/gen_param_doc.py and
# explains every entry with its seed citation.
#
# Stored values are ints: stored = round(value * scale), rounding half away from zero.  Angles
# are stored in mdeg, times in ms, lengths in mm, mass in 0.1 kg, percentages in 0.01 %, gains in
# mN*m/deg and mN*m*s/deg: the firmware units of docs/architecture.md.
#
# Ids are stable: pid == index into a value array, new parameters are only ever appended, and
# TABLE_ID (below) fingerprints names/units/scales so a stored set written by a firmware with a
# different table is refused instead of misread.
import struct
from array import array

from firmware.compat import const

try:
    from binascii import crc32 as _crc32  # IEEE CRC-32; present on CPython, unix and wasm ports
except ImportError:  # a board build without binascii.crc32: same function, table driven
    from firmware.fixed import crc32 as _crc32

# --- reason codes (docs/architecture.md) -----------------------------------------------------
R_OK = const(0)
R_UNKNOWN = const(1)       # unknown parameter, or a value that is not an int
R_BELOW_MIN = const(2)
R_ABOVE_MAX = const(3)
R_INCONSISTENT = const(4)  # in range on its own, but violates a cross-parameter rule
R_BAD_LENGTH = const(5)    # wrong number of values / truncated buffer (pid -1)
R_BAD_CRC = const(6)
R_BAD_VERSION = const(7)   # wrong magic, format version or table fingerprint

REASON_NAMES = ("ok", "unknown", "below_min", "above_max", "inconsistent", "bad_length",
                "bad_crc", "bad_version")

# --- parameter ids (pid == index into a value array) -----------------------------------------
# Therapist parameters, seed Table 4.2, in the table's order.
P_MAX_HIP_EXTENSION_DEG = const(0)
P_MAX_HIP_FLEXION_DEG = const(1)
P_STANCE_START_DEG = const(2)
P_STEP_TIME_S = const(3)
P_DOUBLE_STANCE_PCT = const(4)
P_TIME_TO_MAX_FLEXION_PCT = const(5)
P_WALKING_ANGLE_DEG = const(6)
P_STANDING_ANGLE_DEG = const(7)
P_SEATED_ANGLE_DEG = const(8)
P_BENT_FORWARD_ANGLE_DEG = const(9)
# Pilot (seed Appendix A) and gait construction (seed Sections 4.5, 4.6, 4.8).
P_PILOT_HEIGHT_M = const(10)
P_PILOT_MASS_KG = const(11)
P_THIGH_LENGTH_M = const(12)
P_SHANK_LENGTH_M = const(13)
P_FOOT_LENGTH_M = const(14)
P_STEP_LENGTH_M = const(15)
P_FRONT_ANKLE_FLEXION_DEG = const(16)
P_TORSO_ANGLE_DEG = const(17)
P_KNEE_LOCK_LEAD_MS = const(18)
P_KNEE_UNLOCK_LEAD_MS = const(19)
P_KNEE_LOCK_TIMEOUT_MS = const(20)
P_FIRST_STEP_FLEXION_EXTRA_DEG = const(21)
P_TRANSITION_TIME_S = const(22)
# Controller gains.  Kp of state s (FSM order, firmware/control/fsm.py) and role r (0 = swing /
# hip 1, 1 = stance / hip 2) is pid P_KP_BASE + 2*s + r; Kd exists for the 8 active states
# (P_KD_BASE on, in state order) and, appended later, for the two static states the pilot stands
# in (standing, static split stance); look it up in KD_PID[2*s + r] (-1: seated and bent
# forward, which run P only, seed Section 4.4).
P_KP_BASE = const(23)
P_KP_SEATED_SWING_NM_PER_DEG = const(23)
P_KP_SEATED_STANCE_NM_PER_DEG = const(24)
P_KP_SEATED_TO_BENT_SWING_NM_PER_DEG = const(25)
P_KP_SEATED_TO_BENT_STANCE_NM_PER_DEG = const(26)
P_KP_BENT_FORWARD_SWING_NM_PER_DEG = const(27)
P_KP_BENT_FORWARD_STANCE_NM_PER_DEG = const(28)
P_KP_BENT_TO_SEATED_SWING_NM_PER_DEG = const(29)
P_KP_BENT_TO_SEATED_STANCE_NM_PER_DEG = const(30)
P_KP_STANDING_UP_SWING_NM_PER_DEG = const(31)
P_KP_STANDING_UP_STANCE_NM_PER_DEG = const(32)
P_KP_STANDING_SWING_NM_PER_DEG = const(33)
P_KP_STANDING_STANCE_NM_PER_DEG = const(34)
P_KP_SITTING_DOWN_SWING_NM_PER_DEG = const(35)
P_KP_SITTING_DOWN_STANCE_NM_PER_DEG = const(36)
P_KP_FIRST_STEP_SWING_NM_PER_DEG = const(37)
P_KP_FIRST_STEP_STANCE_NM_PER_DEG = const(38)
P_KP_STATIC_SPLIT_STANCE_SWING_NM_PER_DEG = const(39)
P_KP_STATIC_SPLIT_STANCE_STANCE_NM_PER_DEG = const(40)
P_KP_SINGLE_STANCE_SWING_NM_PER_DEG = const(41)
P_KP_SINGLE_STANCE_STANCE_NM_PER_DEG = const(42)
P_KP_DOUBLE_STANCE_SWING_NM_PER_DEG = const(43)
P_KP_DOUBLE_STANCE_STANCE_NM_PER_DEG = const(44)
P_KP_FEET_TOGETHER_SWING_NM_PER_DEG = const(45)
P_KP_FEET_TOGETHER_STANCE_NM_PER_DEG = const(46)
P_KD_BASE = const(47)
P_KD_SEATED_TO_BENT_SWING_NMS_PER_DEG = const(47)
P_KD_SEATED_TO_BENT_STANCE_NMS_PER_DEG = const(48)
P_KD_BENT_TO_SEATED_SWING_NMS_PER_DEG = const(49)
P_KD_BENT_TO_SEATED_STANCE_NMS_PER_DEG = const(50)
P_KD_STANDING_UP_SWING_NMS_PER_DEG = const(51)
P_KD_STANDING_UP_STANCE_NMS_PER_DEG = const(52)
P_KD_SITTING_DOWN_SWING_NMS_PER_DEG = const(53)
P_KD_SITTING_DOWN_STANCE_NMS_PER_DEG = const(54)
P_KD_FIRST_STEP_SWING_NMS_PER_DEG = const(55)
P_KD_FIRST_STEP_STANCE_NMS_PER_DEG = const(56)
P_KD_SINGLE_STANCE_SWING_NMS_PER_DEG = const(57)
P_KD_SINGLE_STANCE_STANCE_NMS_PER_DEG = const(58)
P_KD_DOUBLE_STANCE_SWING_NMS_PER_DEG = const(59)
P_KD_DOUBLE_STANCE_STANCE_NMS_PER_DEG = const(60)
P_KD_FEET_TOGETHER_SWING_NMS_PER_DEG = const(61)
P_KD_FEET_TOGETHER_STANCE_NMS_PER_DEG = const(62)
# appended in the eighth session (issue 14 item 6): damping for the two standing static states
P_KD_STANDING_SWING_NMS_PER_DEG = const(63)
P_KD_STANDING_STANCE_NMS_PER_DEG = const(64)
P_KD_STATIC_SPLIT_STANCE_SWING_NMS_PER_DEG = const(65)
P_KD_STATIC_SPLIT_STANCE_STANCE_NMS_PER_DEG = const(66)
N_PARAMS = const(67)

# The controller's overflow argument (docs/fixed-point.md) rests on these maxima: every Kp row's
# hi is <= KP_MAX_STORED (20 N*m/deg) and every Kd row's hi <= KD_MAX_STORED (2 N*m*s/deg), far
# inside the controller's own clamp GAIN_MAX = 100 N*m/deg (margin to 2**30 > 40x).  20 N*m/deg is
# what holding the bent-forward torso needs (docs/bench.md "Gains").
KP_MAX_STORED = const(20000)
KD_MAX_STORED = const(2000)

# The 12 FSM states that carry gains, in firmware/control/fsm.py order (FAULT has none), and
# which of them are active (tracked with PD, seed Sections 4.3-4.6) rather than static (P).
GAIN_STATES = ("seated", "seated_to_bent", "bent_forward", "bent_to_seated", "standing_up",
               "standing", "sitting_down", "first_step", "static_split_stance",
               "single_stance", "double_stance", "feet_together")
ACTIVE_STATES = (1, 3, 4, 6, 7, 9, 10, 11)
ROLES = ("swing", "stance")

# Appendix A, Table A.1: segment length = proportion x height.  Per mille, so derived lengths in
# mm are height_mm * proportion / 1000 exactly in ints.
THIGH_PER_MILLE = const(245)
SHANK_PER_MILLE = const(285)
FOOT_PER_MILLE = const(130)

# Parameters whose stored value 0 means "derive it" (segment lengths from height per Appendix A,
# step length from Eq. 4.2/4.3); any other value must lie in the row's [lo, hi].
DERIVED_IF_ZERO = (P_THIGH_LENGTH_M, P_SHANK_LENGTH_M, P_FOOT_LENGTH_M, P_STEP_LENGTH_M)

# --- the table --------------------------------------------------------------------------------
# (pid, name, unit, scale, lo, hi, default, meaning); lo/hi/default are stored ints.
# One literal tuple of constants (no row is computed at import): the compiler folds it into a
# single constant object, which frozen bytecode keeps in flash, so the table costs the board no
# heap (docs/performance.md §9.2).  tests/firmware/test_params.py checks the gain rows against
# the rule they follow (pid = P_KP_BASE + 2*s + r, names, the two maxima).
TABLE = (
    # seed Table 4.2 (ranges exactly as printed)
    (P_MAX_HIP_EXTENSION_DEG, "max_hip_extension_deg", "deg", 1000, 0, 10000, 0,
     "Stance hip extension beyond the kinematic heel-strike angle (Table 4.1 point 1 = Sec. 4.6 "
     "kinematics minus this); Table 4.2 range, see docs/gait.md"),
    (P_MAX_HIP_FLEXION_DEG, "max_hip_flexion_deg", "deg", 1000, 20000, 40000, 35000,
     "Swing hip peak flexion, the exaggerated mid-swing node (Table 4.1 point 3)"),
    (P_STANCE_START_DEG, "stance_start_deg", "deg", 1000, 0, 20000, 17816,
     "Not used by the gait since issue 14 (point 5 is derived, docs/gait.md s.13); kept, "
     "validated and stored so that files and the ICD do not change. Was: Table 4.1 point 5, the "
     "Sec. 4.6 kinematics with the 6 deg ankle allowance (17.82 deg; the seed's 14.29 omits it)"),
    (P_STEP_TIME_S, "step_time_s", "s", 1000, 900, 1500, 1200,
     "Duration of one step: single stance plus double stance; default 1.2 s so that double "
     "stance (20 %) outlasts the clutch's unlock + relock, Ch. 3 footnote (docs/bench.md)"),
    (P_DOUBLE_STANCE_PCT, "double_stance_pct", "%", 100, 500, 2000, 2000,
     "Percent of the step time spent in double stance (literature: about 20 %, Sec. 4.7)"),
    (P_TIME_TO_MAX_FLEXION_PCT, "time_to_max_flexion_pct", "%", 100, 3500, 6000, 4000,
     "Percent of the single-stance (swing) time from swing start to peak hip flexion; default "
     "40 (the foot clears 2 cm on nearly every step, docs/bench.md s.8)"),
    (P_WALKING_ANGLE_DEG, "walking_angle_deg", "deg", 1000, 0, 10000, 5000,
     "Set point held in static split stance (Table 4.3)"),
    (P_STANDING_ANGLE_DEG, "standing_angle_deg", "deg", 1000, -5000, 20000, 0,
     "Hip set point held in standing (Table 4.3)"),
    (P_SEATED_ANGLE_DEG, "seated_angle_deg", "deg", 1000, 85000, 105000, 90000,
     "Hip set point held in seated (Table 4.3)"),
    (P_BENT_FORWARD_ANGLE_DEG, "bent_forward_angle_deg", "deg", 1000, 110000, 135000, 120000,
     "Hip set point held in bent forward, before standing up (Table 4.3)"),
    # pilot, seed Appendix A and Section 2.3
    (P_PILOT_HEIGHT_M, "pilot_height_m", "m", 1000, 1400, 2050, 1750,
     "Pilot height; segment lengths derive from it (Appendix A: 1.75 m)"),
    (P_PILOT_MASS_KG, "pilot_mass_kg", "kg", 10, 400, 1300, 807,
     "Pilot mass; segment masses derive from it (Appendix A: 80.7 kg)"),
    (P_THIGH_LENGTH_M, "thigh_length_m", "m", 1000, 323, 508, 0,
     "Measured thigh length; 0 = 0.245 x height (Table A.1); range = brace femur 12.7-20.0 in"),
    (P_SHANK_LENGTH_M, "shank_length_m", "m", 1000, 345, 549, 0,
     "Measured shank length; 0 = 0.285 x height (Table A.1); range = brace tibia 13.6-21.6 in"),
    (P_FOOT_LENGTH_M, "foot_length_m", "m", 1000, 150, 320, 0,
     "Measured foot length; 0 = 0.13 x height (Table A.1)"),
    # gait construction, seed Sections 4.5, 4.6, 4.8
    (P_STEP_LENGTH_M, "step_length_m", "m", 1000, 200, 800, 0,
     "Step length for the double-stance kinematics; 0 = from Eq. 4.2/4.3 (30.68 cm, Sec. 4.6)"),
    (P_FRONT_ANKLE_FLEXION_DEG, "front_ankle_flexion_deg", "deg", 1000, 0, 15000, 6000,
     "Front ankle flexion allowed at the end of double stance phase 1 (Sec. 4.6: 6 deg)"),
    (P_TORSO_ANGLE_DEG, "torso_angle_deg", "deg", 1000, 0, 20000, 6000,
     "Torso lean used by the double-stance kinematics, Eq. C.3 (Sec. 4.6: 6 deg)"),
    (P_KNEE_LOCK_LEAD_MS, "knee_lock_lead_ms", "ms", 1, 100, 250, 150,
     "Knee lock is commanded this long before it is needed (clutch 100-200 ms, Sec. 2.4/4.8)"),
    (P_KNEE_UNLOCK_LEAD_MS, "knee_unlock_lead_ms", "ms", 1, 100, 250, 150,
     "Knee unlock is commanded this long before it is needed (up to 200 ms, Sec. 4.8)"),
    (P_KNEE_LOCK_TIMEOUT_MS, "knee_lock_timeout_ms", "ms", 1, 200, 1000, 500,
     "A knee not confirmed in its commanded clutch state after this long is a fault"),
    (P_FIRST_STEP_FLEXION_EXTRA_DEG, "first_step_flexion_extra_deg", "deg", 1000, 0, 15000, 5000,
     "Extra peak hip flexion of the first step's exaggerated swing (Sec. 4.5, toe clearance)"),
    (P_TRANSITION_TIME_S, "transition_time_s", "s", 1000, 1000, 5000, 2000,
     "Duration of the cubic transitions: seated/bent, standing up, sitting down, feet together"),
    # Controller gains: Kp for the 12 gain states x (swing, stance) in fsm.py order, then Kd for
    # the 8 active states.  Defaults (both roles, Kp mN*m/deg, Kd mN*m*s/deg) tuned on the
    # bench's dynamic plant (docs/bench.md "Gains", seed Ch. 6: "These controller gains were
    # tuned experimentally by looking at tracking error").  The seated states carry the torso
    # against gravity (~140 N*m at 30 deg of lean, shared with the pilot's crutches), so bent
    # forward needs a stiff hold although it is a static state; standing and static split stance
    # stay loose ("not tuned to forcefully hold the pilot", Sec. 4.4); the walking states track
    # (Ch. 6: "Tight tracking of the locomotion state trajectories").  Per state (Kp, Kd): seated
    # (2000, 0): the chair carries the pelvis, the hips hold the trunk loosely; seated_to_bent
    # and bent_to_seated (20000, 1000); bent_forward (20000, P); standing_up and sitting_down
    # (8000, 800): stiff enough to rise, compliant enough to let the knees lead; standing
    # (5000, 500): above the trunk's gravity stiffness per hip (2.5 N*m/deg for the default
    # pilot, 4.6 for 2.05 m / 130 kg; the seed's loose 2 let it swing, docs/fsm.md "Static
    # holds"); first_step, single_stance and double_stance (12000, 600); static_split_stance
    # (4000, 500); feet_together (8000, 500).
    (P_KP_SEATED_SWING_NM_PER_DEG, "kp_seated_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 2000,
     "P gain of the swing-role hip in seated (static state: P hold, Sec. 4.4)"),
    (P_KP_SEATED_STANCE_NM_PER_DEG, "kp_seated_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 2000,
     "P gain of the stance-role hip in seated (static state: P hold, Sec. 4.4)"),
    (P_KP_SEATED_TO_BENT_SWING_NM_PER_DEG, "kp_seated_to_bent_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 20000,
     "P gain of the swing-role hip in seated_to_bent (active state: tracking PD)"),
    (P_KP_SEATED_TO_BENT_STANCE_NM_PER_DEG, "kp_seated_to_bent_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 20000,
     "P gain of the stance-role hip in seated_to_bent (active state: tracking PD)"),
    (P_KP_BENT_FORWARD_SWING_NM_PER_DEG, "kp_bent_forward_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 20000,
     "P gain of the swing-role hip in bent_forward (static state: P hold, Sec. 4.4)"),
    (P_KP_BENT_FORWARD_STANCE_NM_PER_DEG, "kp_bent_forward_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 20000,
     "P gain of the stance-role hip in bent_forward (static state: P hold, Sec. 4.4)"),
    (P_KP_BENT_TO_SEATED_SWING_NM_PER_DEG, "kp_bent_to_seated_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 20000,
     "P gain of the swing-role hip in bent_to_seated (active state: tracking PD)"),
    (P_KP_BENT_TO_SEATED_STANCE_NM_PER_DEG, "kp_bent_to_seated_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 20000,
     "P gain of the stance-role hip in bent_to_seated (active state: tracking PD)"),
    (P_KP_STANDING_UP_SWING_NM_PER_DEG, "kp_standing_up_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 8000,
     "P gain of the swing-role hip in standing_up (active state: tracking PD)"),
    (P_KP_STANDING_UP_STANCE_NM_PER_DEG, "kp_standing_up_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 8000,
     "P gain of the stance-role hip in standing_up (active state: tracking PD)"),
    (P_KP_STANDING_SWING_NM_PER_DEG, "kp_standing_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 5000,
     "P gain of the swing-role hip in standing (static state: P hold, Sec. 4.4; above the trunk's "
     "gravity stiffness, docs/fsm.md)"),
    (P_KP_STANDING_STANCE_NM_PER_DEG, "kp_standing_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 5000,
     "P gain of the stance-role hip in standing (static state: P hold, Sec. 4.4; above the trunk's "
     "gravity stiffness, docs/fsm.md)"),
    (P_KP_SITTING_DOWN_SWING_NM_PER_DEG, "kp_sitting_down_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 8000,
     "P gain of the swing-role hip in sitting_down (active state: tracking PD)"),
    (P_KP_SITTING_DOWN_STANCE_NM_PER_DEG, "kp_sitting_down_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 8000,
     "P gain of the stance-role hip in sitting_down (active state: tracking PD)"),
    (P_KP_FIRST_STEP_SWING_NM_PER_DEG, "kp_first_step_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 12000,
     "P gain of the swing-role hip in first_step (active state: tracking PD)"),
    (P_KP_FIRST_STEP_STANCE_NM_PER_DEG, "kp_first_step_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 12000,
     "P gain of the stance-role hip in first_step (active state: tracking PD)"),
    (P_KP_STATIC_SPLIT_STANCE_SWING_NM_PER_DEG, "kp_static_split_stance_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 4000,
     "P gain of the swing-role hip in static_split_stance (static state: P hold, Sec. 4.4)"),
    (P_KP_STATIC_SPLIT_STANCE_STANCE_NM_PER_DEG, "kp_static_split_stance_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 4000,
     "P gain of the stance-role hip in static_split_stance (static state: P hold, Sec. 4.4)"),
    (P_KP_SINGLE_STANCE_SWING_NM_PER_DEG, "kp_single_stance_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 12000,
     "P gain of the swing-role hip in single_stance (active state: tracking PD)"),
    (P_KP_SINGLE_STANCE_STANCE_NM_PER_DEG, "kp_single_stance_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 12000,
     "P gain of the stance-role hip in single_stance (active state: tracking PD)"),
    (P_KP_DOUBLE_STANCE_SWING_NM_PER_DEG, "kp_double_stance_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 12000,
     "P gain of the swing-role hip in double_stance (active state: tracking PD)"),
    (P_KP_DOUBLE_STANCE_STANCE_NM_PER_DEG, "kp_double_stance_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 12000,
     "P gain of the stance-role hip in double_stance (active state: tracking PD)"),
    (P_KP_FEET_TOGETHER_SWING_NM_PER_DEG, "kp_feet_together_swing_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 8000,
     "P gain of the swing-role hip in feet_together (active state: tracking PD)"),
    (P_KP_FEET_TOGETHER_STANCE_NM_PER_DEG, "kp_feet_together_stance_nm_per_deg",
     "N*m/deg", 1000, 0, KP_MAX_STORED, 8000,
     "P gain of the stance-role hip in feet_together (active state: tracking PD)"),
    (P_KD_SEATED_TO_BENT_SWING_NMS_PER_DEG, "kd_seated_to_bent_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 1000,
     "D gain of the swing-role hip in seated_to_bent (active state, tracking PD)"),
    (P_KD_SEATED_TO_BENT_STANCE_NMS_PER_DEG, "kd_seated_to_bent_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 1000,
     "D gain of the stance-role hip in seated_to_bent (active state, tracking PD)"),
    (P_KD_BENT_TO_SEATED_SWING_NMS_PER_DEG, "kd_bent_to_seated_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 1000,
     "D gain of the swing-role hip in bent_to_seated (active state, tracking PD)"),
    (P_KD_BENT_TO_SEATED_STANCE_NMS_PER_DEG, "kd_bent_to_seated_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 1000,
     "D gain of the stance-role hip in bent_to_seated (active state, tracking PD)"),
    (P_KD_STANDING_UP_SWING_NMS_PER_DEG, "kd_standing_up_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 800,
     "D gain of the swing-role hip in standing_up (active state, tracking PD)"),
    (P_KD_STANDING_UP_STANCE_NMS_PER_DEG, "kd_standing_up_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 800,
     "D gain of the stance-role hip in standing_up (active state, tracking PD)"),
    (P_KD_SITTING_DOWN_SWING_NMS_PER_DEG, "kd_sitting_down_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 800,
     "D gain of the swing-role hip in sitting_down (active state, tracking PD)"),
    (P_KD_SITTING_DOWN_STANCE_NMS_PER_DEG, "kd_sitting_down_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 800,
     "D gain of the stance-role hip in sitting_down (active state, tracking PD)"),
    (P_KD_FIRST_STEP_SWING_NMS_PER_DEG, "kd_first_step_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 600,
     "D gain of the swing-role hip in first_step (active state, tracking PD)"),
    (P_KD_FIRST_STEP_STANCE_NMS_PER_DEG, "kd_first_step_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 600,
     "D gain of the stance-role hip in first_step (active state, tracking PD)"),
    (P_KD_SINGLE_STANCE_SWING_NMS_PER_DEG, "kd_single_stance_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 600,
     "D gain of the swing-role hip in single_stance (active state, tracking PD)"),
    (P_KD_SINGLE_STANCE_STANCE_NMS_PER_DEG, "kd_single_stance_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 600,
     "D gain of the stance-role hip in single_stance (active state, tracking PD)"),
    (P_KD_DOUBLE_STANCE_SWING_NMS_PER_DEG, "kd_double_stance_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 600,
     "D gain of the swing-role hip in double_stance (active state, tracking PD)"),
    (P_KD_DOUBLE_STANCE_STANCE_NMS_PER_DEG, "kd_double_stance_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 600,
     "D gain of the stance-role hip in double_stance (active state, tracking PD)"),
    (P_KD_FEET_TOGETHER_SWING_NMS_PER_DEG, "kd_feet_together_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 500,
     "D gain of the swing-role hip in feet_together (active state, tracking PD)"),
    (P_KD_FEET_TOGETHER_STANCE_NMS_PER_DEG, "kd_feet_together_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 500,
     "D gain of the stance-role hip in feet_together (active state, tracking PD)"),
    # Damping of the two standing static states (issue 14 item 6, docs/fsm.md "Static holds").
    # The seed holds them with P only (Sec. 4.4); on the dynamic plant that P hold swings the
    # trunk between the pilot's own limits (+-5..10 deg at ~0.6 Hz): the set point is still, so
    # D only damps motion and does not stiffen the hold.
    (P_KD_STANDING_SWING_NMS_PER_DEG, "kd_standing_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 500,
     "D gain of the swing-role hip in standing (static state: damping of the P hold)"),
    (P_KD_STANDING_STANCE_NMS_PER_DEG, "kd_standing_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 500,
     "D gain of the stance-role hip in standing (static state: damping of the P hold)"),
    (P_KD_STATIC_SPLIT_STANCE_SWING_NMS_PER_DEG, "kd_static_split_stance_swing_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 500,
     "D gain of the swing-role hip in static_split_stance (static state: damping of the P hold)"),
    (P_KD_STATIC_SPLIT_STANCE_STANCE_NMS_PER_DEG, "kd_static_split_stance_stance_nms_per_deg",
     "N*m*s/deg", 1000, 0, KD_MAX_STORED, 500,
     "D gain of the stance-role hip in static_split_stance (static state: damping of the P hold)"),
)
# pid of Kp / Kd for FSM state s and role r, indexed [2*s + r] (tick-safe tuple lookups; -1:
# no Kd: seated, bent forward).
KP_PID = (23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44,
          45, 46)
KD_PID = (-1, -1, 47, 48, -1, -1, 49, 50, 51, 52, 63, 64, 53, 54, 55, 56, 65, 66, 57, 58, 59, 60,
          61, 62)

# --- conversions --------------------------------------------------------------------------------


def defaults():
    """A fresh array('i') holding every parameter's default."""
    return array("i", [row[6] for row in TABLE])


def by_name(name):
    """pid of the parameter called `name`, or -1 (never raises).  A scan of the table instead of
    a dict made at import: background only, one string compare per row."""
    for row in TABLE:
        if row[1] == name:
            return row[0]
    return -1


def to_value(pid, stored):
    """Stored int -> value in the row's unit (float)."""
    return stored / TABLE[pid][3]


def from_value(pid, x):
    """Value in the row's unit -> stored int, rounding half away from zero (the same on every
    port, unlike round(), whose float behaviour differs with float precision).  Raises
    ValueError/OverflowError for NaN/inf; does not range-check (validate does)."""
    y = x * TABLE[pid][3]
    if y >= 0:
        return int(y + 0.5)
    return -int(0.5 - y)


def segment_length_mm(values, pid):
    """Thigh/shank/foot length in mm the gait should use: the measured value, or, when it is 0,
    Appendix A's proportion of the pilot height."""
    v = values[pid]
    if v != 0:
        return v
    return (values[P_PILOT_HEIGHT_M] * _per_mille(pid) + 500) // 1000


def _per_mille(pid):
    # Appendix A proportion of a derived segment (a function, not a dict made at import)
    if pid == P_THIGH_LENGTH_M:
        return THIGH_PER_MILLE
    if pid == P_SHANK_LENGTH_M:
        return SHANK_PER_MILLE
    return FOOT_PER_MILLE

# --- validation ---------------------------------------------------------------------------------


def validate(values):
    """Check a whole candidate set.  Returns a list of (pid, reason), sorted by pid, at most one
    per parameter; empty means valid.  Never raises, whatever `values` is: a wrong length (or
    something without a length) gives [(-1, R_BAD_LENGTH)], a non-int element R_UNKNOWN."""
    try:
        n = len(values)
    except Exception:
        return [(-1, R_BAD_LENGTH)]
    if n != N_PARAMS:
        return [(-1, R_BAD_LENGTH)]
    errs = []
    bad = bytearray(N_PARAMS)
    vals = [0] * N_PARAMS
    for row in TABLE:
        pid = row[0]
        try:
            v = values[pid]
        except Exception:
            v = None
        # bool is an int subclass on every runtime; a flag is not a parameter value.
        if type(v) is not int:
            errs.append((pid, R_UNKNOWN))
            bad[pid] = 1
            continue
        vals[pid] = v
        if v == 0 and pid in DERIVED_IF_ZERO:
            continue
        if v < row[4]:
            errs.append((pid, R_BELOW_MIN))
            bad[pid] = 1
        elif v > row[5]:
            errs.append((pid, R_ABOVE_MAX))
            bad[pid] = 1
    _cross_checks(vals, bad, errs)
    errs.sort()
    return errs


def _violate(bad, errs, pids):
    # A rule is only judged when all its inputs are individually valid; each violating input is
    # reported once.
    for p in pids:
        if not bad[p]:
            bad[p] = 1
            errs.append((p, R_INCONSISTENT))


def _all_ok(flags, pids):
    for p in pids:
        if flags[p]:
            return False
    return True


def _cross_checks(v, bad, errs):
    # Rules are judged against the range results only (ok), so one rule's verdict does not
    # hide another's; `bad` then keeps the report at one reason per parameter.
    ok = bytes(bad)
    # 1. The front knee unlocks at heel strike and must be locked again by the end of double
    #    stance phase 1 (seed Sec. 4.6), and the clutch needs 100-200 ms to change (Sec. 2.4,
    #    4.8).  Seed Ch. 3 footnote: the clutch delay "is acceptable as long as the double stance
    #    period is greater than that".  So double stance must last at least the lock lead:
    #    step_ms * pct/100 >= lead, with pct stored x100.  A knee not relocked before single
    #    stance loads it buckles: a fall.
    rule = (P_STEP_TIME_S, P_DOUBLE_STANCE_PCT, P_KNEE_LOCK_LEAD_MS)
    if _all_ok(ok, rule):
        if v[P_STEP_TIME_S] * v[P_DOUBLE_STANCE_PCT] < v[P_KNEE_LOCK_LEAD_MS] * 10000:
            _violate(bad, errs, rule)
    # 2. The knee-state timeout must outlast the time the schedule allows the clutch to change,
    #    or every normal lock/unlock would be reported as a fault.
    rule = (P_KNEE_LOCK_TIMEOUT_MS, P_KNEE_LOCK_LEAD_MS, P_KNEE_UNLOCK_LEAD_MS)
    if _all_ok(ok, rule):
        t = v[P_KNEE_LOCK_TIMEOUT_MS]
        if t <= v[P_KNEE_LOCK_LEAD_MS] or t <= v[P_KNEE_UNLOCK_LEAD_MS]:
            _violate(bad, errs, rule)
    # 3. A segment length derived from the height (stored 0) must still be one the braces can be
    #    adjusted to (seed Sec. 2.3: femur 12.7-20.0 in, tibia 13.6-21.6 in), i.e. inside the
    #    measured range of the same row; otherwise the therapist must enter the measured length.
    for pid in (P_THIGH_LENGTH_M, P_SHANK_LENGTH_M, P_FOOT_LENGTH_M):
        if v[pid] == 0 and _all_ok(ok, (pid, P_PILOT_HEIGHT_M)):
            d = v[P_PILOT_HEIGHT_M] * _per_mille(pid)  # mm x 1000, exact
            row = TABLE[pid]
            if d < row[4] * 1000 or d > row[5] * 1000:
                _violate(bad, errs, (pid, P_PILOT_HEIGHT_M))


class ParamSet:
    """The active parameter set.  `values` always refers to a complete, valid array('i'):
    stage() fills the spare buffer and then swaps the reference in one store, so a tick that
    reads `pset.values[pid]` never sees a half-applied set.  Read `pset.values` afresh (do not
    keep the array across stage() calls: the previous buffer is reused by the next stage)."""

    def __init__(self):
        self._bufs = (defaults(), defaults())
        self._active = 0
        self.values = self._bufs[0]
        self.generation = 0  # bumped on each applied set: background rebuilds plans on change

    def stage(self, values):
        """Validate `values` and apply them all, or apply nothing.  Returns validate()'s list
        (empty = applied)."""
        errs = validate(values)
        if errs:
            return errs
        spare = 1 - self._active
        buf = self._bufs[spare]
        for i in range(N_PARAMS):
            buf[i] = values[i]
        self._active = spare
        self.values = buf
        self.generation += 1
        return errs


# --- serialized form ----------------------------------------------------------------------------
# Little endian:  magic b"PXPR" | version u16 | count u16 | table_id u32 | count x int32 |
#                 crc32 u32 (IEEE, over every preceding byte)
MAGIC = b"PXPR"
FORMAT_VERSION = const(1)
_HDR = "<4sHHI"
_HDR_LEN = const(12)
SERIALIZED_LEN = _HDR_LEN + 4 * N_PARAMS + 4


def _table_id():
    # Fingerprint of what a stored value means (name, unit, scale per pid).  Ranges and defaults
    # are deliberately left out: a stored set is re-validated against the current ranges anyway.
    text = ";".join(["%d %s %s %d" % (row[0], row[1], row[2], row[3]) for row in TABLE])
    return _crc32(text.encode()) & 0xFFFFFFFF


TABLE_ID = _table_id()


def table_crc(values):
    """CRC-32 (binascii/zlib) of a set's values as int32le in pid order: the fingerprint of a set
    in the SET_PARAMS ACK and STATUS (docs/protocol.md s.4.6, s.4.7) and in the SD log's
    parameter records; lets the app check a whole table it set in several chunks."""
    buf = bytearray(4 * len(values))
    for i in range(len(values)):
        struct.pack_into("<i", buf, 4 * i, values[i])
    return _crc32(buf) & 0xFFFFFFFF


def serialize(values):
    """Serialized bytes of a value array (SERIALIZED_LEN long).  Does not validate: values must
    fit int32."""
    buf = bytearray(SERIALIZED_LEN)
    struct.pack_into(_HDR, buf, 0, MAGIC, FORMAT_VERSION, N_PARAMS, TABLE_ID)
    off = _HDR_LEN
    for i in range(N_PARAMS):
        struct.pack_into("<i", buf, off, values[i])
        off += 4
    struct.pack_into("<I", buf, off, _crc32(memoryview(buf)[:off]) & 0xFFFFFFFF)
    return bytes(buf)


def deserialize(buf):
    """Parse serialized bytes (trailing bytes after the CRC are ignored).  Returns
    (array('i') values, R_OK) for an intact set that also passes validate(), else
    (None, reason): R_BAD_LENGTH, R_BAD_VERSION (magic/version/table), R_BAD_CRC, or the first
    validate() reason."""
    try:
        n = len(buf)
    except Exception:
        return None, R_BAD_LENGTH
    if n < _HDR_LEN + 4:
        return None, R_BAD_LENGTH
    try:
        mv = memoryview(buf)
    except TypeError:  # not a buffer (a str, a list...)
        return None, R_BAD_LENGTH
    if bytes(mv[0:4]) != MAGIC:
        return None, R_BAD_VERSION
    magic, version, count, table_id = struct.unpack_from(_HDR, buf, 0)
    end = _HDR_LEN + 4 * count
    if n < end + 4:
        return None, R_BAD_LENGTH
    # CRC before interpreting the header further: a damaged version byte is damage, not an
    # old format.
    if (_crc32(mv[:end]) & 0xFFFFFFFF) != struct.unpack_from("<I", buf, end)[0]:
        return None, R_BAD_CRC
    if version != FORMAT_VERSION or table_id != TABLE_ID:
        return None, R_BAD_VERSION
    if count != N_PARAMS:
        return None, R_BAD_LENGTH
    values = array("i", [0] * N_PARAMS)
    off = _HDR_LEN
    for i in range(N_PARAMS):
        values[i] = struct.unpack_from("<i", buf, off)[0]
        off += 4
    errs = validate(values)
    if errs:
        return None, errs[0][1]
    return values, R_OK


# --- persistence ----------------------------------------------------------------------------------
# Two slots of SLOT_BLOCKS 512-byte blocks each.  A slot image is
#     magic b"PXSL" | seq u32 | serialize(values) | crc32 u32 over all preceding bytes | zero pad
# The newest slot whose both CRCs, version and ranges check wins; save() always overwrites the
# other slot, so a write cut anywhere leaves the previous set intact in the slot it did not touch.
BLOCK_SIZE = const(512)
SLOT_BLOCKS = const(2)  # 1024 bytes: room for the table to grow to ~240 parameters
SLOT_BYTES = SLOT_BLOCKS * BLOCK_SIZE
SLOT_MAGIC = b"PXSL"
_SLOT_HDR_LEN = const(8)
SLOT_RECORD_LEN = _SLOT_HDR_LEN + SERIALIZED_LEN + 4  # bytes covered by the slot CRC; rest is pad
_SEQ_MASK = const(0x3FFFFFFF)  # seq stays a small int on 32-bit ports (30-bit, wraps)
_SEQ_HALF = const(0x20000000)


def seq_newer(a, b):
    """True if sequence number a is newer than b (serial-number arithmetic, so the wrap from
    0x3FFFFFFF to 1 still orders correctly)."""
    d = (a - b) & _SEQ_MASK
    return d != 0 and d < _SEQ_HALF


class ParamStore:
    """A/B persistence of the parameter set on a MicroPython block device
    (readblocks(n, buf), writeblocks(n, buf), ioctl(4) = block count, ioctl(5) = block size)."""

    def __init__(self, bdev, first_block=0):
        bs = bdev.ioctl(5, 0)
        if bs is None:  # MicroPython: ioctl(5) may return None, meaning 512
            bs = BLOCK_SIZE
        if bs != BLOCK_SIZE:
            raise ValueError("block size %d, need %d" % (bs, BLOCK_SIZE))
        count = bdev.ioctl(4, 0)
        if first_block < 0 or count is None or first_block + 2 * SLOT_BLOCKS > count:
            raise ValueError("block device too small for two parameter slots")
        self.bdev = bdev
        self.first_block = first_block
        self._buf = bytearray(SLOT_BYTES)
        self.seq = 0                 # sequence number of the set last loaded or saved (0 = none)
        self.source = "defaults"
        self.slot_reasons = [R_BAD_LENGTH, R_BAD_LENGTH]  # why each slot was last (not) accepted

    def _read_slot(self, slot):
        """(values, seq, reason) of one slot; values None unless reason == R_OK."""
        buf = self._buf
        try:
            self.bdev.readblocks(self.first_block + slot * SLOT_BLOCKS, buf)
        except OSError:  # unreadable medium: the slot cannot be verified, treat it as damaged
            return None, 0, R_BAD_CRC
        if bytes(buf[0:4]) != SLOT_MAGIC:
            return None, 0, R_BAD_VERSION
        mv = memoryview(buf)
        # the payload's own header says how long it is; bound it by the slot
        count = struct.unpack_from("<H", buf, _SLOT_HDR_LEN + 6)[0]
        end = _SLOT_HDR_LEN + _HDR_LEN + 4 * count + 4
        if end + 4 > SLOT_BYTES:
            return None, 0, R_BAD_LENGTH
        if (_crc32(mv[:end]) & 0xFFFFFFFF) != struct.unpack_from("<I", buf, end)[0]:
            return None, 0, R_BAD_CRC
        values, reason = deserialize(mv[_SLOT_HDR_LEN:end])
        if reason != R_OK:
            return None, 0, reason
        return values, struct.unpack_from("<I", buf, 4)[0], R_OK

    def _scan(self):
        best = -1
        best_seq = 0
        best_values = None
        for slot in (0, 1):
            values, seq, reason = self._read_slot(slot)
            self.slot_reasons[slot] = reason
            if reason == R_OK and (best < 0 or seq_newer(seq, best_seq)):
                best, best_seq, best_values = slot, seq, values
        return best, best_seq, best_values

    def load(self):
        """(values, source): the newest valid slot ("slot0"/"slot1"), else (defaults(),
        "defaults")."""
        slot, seq, values = self._scan()
        if slot < 0:
            self.seq = 0
            self.source = "defaults"
            return defaults(), "defaults"
        self.seq = seq
        self.source = "slot%d" % slot
        return values, self.source

    def save(self, values):
        """Write `values` (must pass validate(), else ValueError) into the slot that does not
        hold the newest valid set, read it back, and return the new sequence number.  An
        OSError raised by the device propagates."""
        if validate(values):
            raise ValueError("refusing to persist an invalid parameter set")
        slot, seq, _ = self._scan()
        target = 1 - slot if slot >= 0 else 0
        seq = ((seq + 1) & _SEQ_MASK) or 1
        buf = self._buf
        for i in range(SLOT_BYTES):
            buf[i] = 0
        buf[0:4] = SLOT_MAGIC
        struct.pack_into("<I", buf, 4, seq)
        payload = serialize(values)
        end = _SLOT_HDR_LEN + len(payload)
        buf[_SLOT_HDR_LEN:end] = payload
        struct.pack_into("<I", buf, end, _crc32(memoryview(buf)[:end]) & 0xFFFFFFFF)
        self.bdev.writeblocks(self.first_block + target * SLOT_BLOCKS, buf)
        got, got_seq, reason = self._read_slot(target)
        if reason != R_OK or got_seq != seq:
            raise OSError(5)  # EIO: the device did not keep what we wrote
        self.seq = seq
        self.source = "slot%d" % target
        return seq
