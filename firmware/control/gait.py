# Gait generator: therapist/pilot parameters -> Table 4.1 nodes -> Appendix D splines ->
# coefficient bank of a GaitPlan, plus the knee schedule and the static set points.
#
# Everything here is background work (floats, lists, math) except the GaitPlan arrays, which the
# tick reads.  The derivation, the worked example for the 1.75 m / 80.7 kg pilot and the seed's
# contradictions with their resolutions are in docs/gait.md; section names below refer to it.
#
# Angles are medical angles (seed Fig. 4.1, Sec. 3.1 "Transformation to Medical Angles"): hip
# flexion +, hip extension -, knee flexion +; the torso angle is + leaning forward.  Roles:
# 0 = swing / "hip 1", 1 = stance / "hip 2" (Tables 4.4, 4.5); in double stance the swing role is
# the front leg, the stance role the back leg; in static split stance the roles have already
# flipped (Sec. 4.3: "The swing and stance trajectories flip upon entering static split
# stance"), so role 0 is the back leg, which swings next.
import math
from array import array

from firmware import params as P
from firmware.compat import const
from firmware.control import spline
from firmware.control.fsm import (SEATED, SEATED_TO_BENT, BENT_FORWARD, BENT_TO_SEATED,
                                  STANDING_UP, STANDING, SITTING_DOWN, FIRST_STEP,
                                  STATIC_SPLIT_STANCE, SINGLE_STANCE, DOUBLE_STANCE,
                                  FEET_TOGETHER, FAULT, N_STATES)

# Coefficient bank capacity in pieces (a build uses 14: docs/gait.md "Spline bank").
MAX_PIECES = const(24)

# Hip hard stops (DESIGN.md: "hard stops near 40 deg extension and 130 deg flexion"): no node may
# ask for a hip angle beyond them.
HIP_MIN_DEG = -40.0
HIP_MAX_DEG = 130.0

# Appendix A, Table A.1: proportion of the pilot height.
FOOT_PROPORTION = 0.13
SHANK_PROPORTION = 0.285
THIGH_PROPORTION = 0.245
TORSO_PROPORTION = 0.470

# plan.nodes layout (ints).  Times of points 1..5 are on the Table 4.1 axis of one leg's gait
# cycle: ms since point 1 (the leg's heel-strike posture as back leg); cycle = 2 steps.
NODE_T = const(0)        # nodes[NODE_T + 2*(k-1)] = time of point k (ms), k = 1..5
NODE_A = const(1)        # nodes[NODE_A + 2*(k-1)] = angle of point k (mdeg)
NODE_CYCLE_MS = const(10)
NODE_STEP_LENGTH_UM = const(11)    # L_step used by the kinematics (toe-to-heel), micrometres
NODE_SS_MS = const(12)             # single stance state duration
NODE_DS_MS = const(13)             # double stance state duration
NODE_TMAX_MS = const(14)           # peak flexion, ms after single stance entry
NODE_KIN_A = const(15)             # 15..18: kinematic points 1, 2, 4, 5 (mdeg) for L, torso, ankle
NODE_FRONT_KNEE_MDEG = const(19)   # front knee flexion at the end of double stance phase 1
NODE_HS_HEEL_UM = const(20)        # swing heel height at heel strike for the plan's points 1/4
NODE_TORSO_MDEG = const(21)
N_NODE_WORDS = const(22)


class GaitPlan:
    """Preallocated arrays the tick reads; filled by build() in the background."""

    def __init__(self):
        n2 = N_STATES * 2
        self.coef = array("i", [0] * (MAX_PIECES * spline.PIECE_WORDS))
        self.traj = array("i", [0] * (n2 * 2))       # [(s*2+r)*2] offset, [+1] npieces
        self.duration_ms = array("i", [0] * N_STATES)
        self.setpoint = array("i", [0] * n2)         # mdeg, [s*2+r]
        self.knee_unlock_ms = array("i", [-1] * n2)  # ms since state entry, -1 = never
        self.knee_lock_ms = array("i", [-1] * n2)
        self.knee_default = bytearray(n2)            # knee command before any event: 1 = lock
        self.nodes = array("i", [0] * N_NODE_WORDS)
        # The planned hip extremes of the walking states (first step, single and double stance),
        # mdeg: what the supervisor's walking envelope guards (it reads them from the plan it
        # guards, never from parameters that may not be running yet).
        self.walk_lo_mdeg = 0
        self.walk_hi_mdeg = 0
        # Everything else derived from the same parameter set, filled by the loop
        # (control/loop.py derive_plan): the per-(state, role) gains in the controller's units,
        # the knee-lock verification time, and the set itself with its sequence number and
        # table CRC.  One object = one parameter set: switching the plan switches all of it.
        self.kp = array("i", [0] * n2)
        self.kd = array("i", [0] * n2)
        self.lock_timeout_ms = 500
        self.unlock_lead_ms = 150    # knee_unlock_lead_ms: a start from static split stance
        #                              releases the back knee this long before the swing (fsm.py)
        self.values = None
        self.seq = 0
        self.crc = 0
        self.gate_mm = None      # knee-unlock gate lengths (knee_gate.derive, loop.derive_plan)
        self.valid = 0
        for i in range(n2):
            self.knee_default[i] = 1


# --- pilot geometry (Appendix A, Eq. 4.2/4.3) --------------------------------------------------
def _v(values, pid):
    return P.to_value(pid, values[pid])


def segment_lengths(values):
    """(foot, shank, thigh) in metres: measured if the parameter is non-zero, else Appendix A
    Table A.1 proportion x height (float, not rounded to mm)."""
    h = _v(values, P.P_PILOT_HEIGHT_M)
    out = []
    for pid, prop in ((P.P_FOOT_LENGTH_M, FOOT_PROPORTION), (P.P_SHANK_LENGTH_M, SHANK_PROPORTION),
                      (P.P_THIGH_LENGTH_M, THIGH_PROPORTION)):
        x = _v(values, pid)
        out.append(x if x != 0 else prop * h)
    if out[0] <= 0 or out[1] <= 0 or out[2] <= 0:
        raise ValueError("segment lengths must be positive")
    return out[0], out[1], out[2]


def step_length_eq43(foot, shank, thigh):
    """Eq. 4.2 (Fig. 4.19): back leg c = sqrt(foot^2 + shank^2) + thigh from back toe to hip with
    the rear knee in line, front leg a = thigh + shank vertical, b = sqrt(c^2 - a^2).
    Returns (b, b + foot): b is the back-toe-to-front-heel distance (the step length of Ch. 3 and
    the four-bar ground link l0, 30.68 cm for the default pilot, Sec. 4.6); b + foot is Eq. 4.3
    as printed (53.43 cm, heel to heel).  docs/gait.md "Step length"."""
    c = math.sqrt(foot * foot + shank * shank) + thigh
    a = thigh + shank
    if c <= a:
        raise ValueError("Eq. 4.2 has no solution: sqrt(foot^2+shank^2)+thigh <= thigh+shank")
    b = math.sqrt(c * c - a * a)
    return b, b + foot


# --- double stance kinematics (Appendix C) ------------------------------------------------------
def _links(L, foot, shank, thigh):
    # Eq. C.4: l0 ground (back toe -> front heel), l1 back toe -> hip (back knee locked straight),
    # l2 thigh (hip -> front knee), l3 shank (front heel -> front knee).
    return L, math.sqrt(foot * foot + (shank + thigh) ** 2), thigh, shank


def _medical(torso, theta, alpha, phi, foot, shank, thigh):
    # Eq. C.3 (radians in, radians out): swing = front leg, stance = back leg.
    sw_hip = torso + alpha + math.pi / 2
    st_hip = torso + theta - math.pi / 2 - math.atan2(foot, shank + thigh)
    sw_knee = math.pi + alpha - phi
    return sw_hip, st_hip, sw_knee


def freudenstein_printed(L, foot, shank, thigh, torso_rad, phi):
    """Eq. C.1-C.4 as printed, for a given front shank angle phi (rad): C.1 rearranged for the
    input angle theta (the same half-angle solution as C.2), alpha from C.2, medical angles from
    C.3.  Returns (sw_hip, st_hip, sw_knee, theta, alpha) in radians, or raises ValueError."""
    l0, l1, l2, l3 = _links(L, foot, shank, thigh)
    # C.1 with phi known: 0 = K1 sin(theta) + K2 cos(theta) + K3
    K1 = -2.0 * l1 * l3 * math.sin(phi)
    K2 = -2.0 * l1 * (l0 + l3 * math.cos(phi))
    K3 = l0 * l0 + l1 * l1 - l2 * l2 + l3 * l3 + 2.0 * l0 * l3 * math.cos(phi)
    disc = K1 * K1 + K2 * K2 - K3 * K3
    if disc < 0:
        raise ValueError("no four-bar solution (Appendix C) for this step length and ankle angle")
    best = None
    for sg in (1.0, -1.0):
        th = 2.0 * math.atan2(-K1 + sg * math.sqrt(disc), K3 - K2)
        th = math.atan2(math.sin(th), math.cos(th))
        # the hip is above the ground: keep the higher-hip branch (the other folds the leg down)
        if best is None or math.sin(th) > math.sin(best):
            best = th
    th = best
    # check against C.2 as printed: phi(theta) must give back phi on one branch
    k1 = -2.0 * l1 * l3 * math.sin(th)
    k2 = 2.0 * l3 * (l0 - l1 * math.cos(th))
    k3 = l0 * l0 + l1 * l1 - l2 * l2 + l3 * l3 - 2.0 * l0 * l1 * math.cos(th)
    d2 = max(0.0, k1 * k1 + k2 * k2 - k3 * k3)
    ok = False
    for sg in (1.0, -1.0):
        p = 2.0 * math.atan2(-k1 + sg * math.sqrt(d2), k3 - k2)
        if abs(math.atan2(math.sin(p - phi), math.cos(p - phi))) < 1e-6:
            ok = True
    if not ok:
        raise ValueError("Eq. C.2 does not reproduce phi")
    alpha = math.atan2(-l1 * math.sin(th) + l3 * math.sin(phi),
                       l0 - l1 * math.cos(th) + l3 * math.cos(phi))
    sw_hip, st_hip, sw_knee = _medical(torso_rad, th, alpha, phi, foot, shank, thigh)
    return sw_hip, st_hip, sw_knee, th, alpha


def loop_closure(L, foot, shank, thigh, torso_rad, phi):
    """Independent solution of the same closed chain in Cartesian coordinates: back toe at the
    origin, front heel at (L, 0), front knee at heel + shank*(cos phi, sin phi); the hip is where
    the circle of radius l1 about the toe meets the circle of radius thigh about the knee (upper
    intersection).  Returns the same tuple as freudenstein_printed."""
    l0, l1, l2, l3 = _links(L, foot, shank, thigh)
    kx = l0 + l3 * math.cos(phi)
    ky = l3 * math.sin(phi)
    d = math.sqrt(kx * kx + ky * ky)
    if d > l1 + l2 or d < abs(l1 - l2) or d == 0:
        raise ValueError("no four-bar solution (loop closure) for this step length and ankle")
    # distance from the toe along toe->knee to the chord, and half chord
    x = (l1 * l1 - l2 * l2 + d * d) / (2.0 * d)
    h = math.sqrt(max(0.0, l1 * l1 - x * x))
    ux, uy = kx / d, ky / d
    best = None
    for sg in (1.0, -1.0):
        hx = x * ux - sg * h * uy
        hy = x * uy + sg * h * ux
        if best is None or hy > best[1]:
            best = (hx, hy)
    hx, hy = best
    if hy <= 0:
        raise ValueError("four-bar solution puts the hip below the ground")
    theta = math.atan2(hy, hx)
    alpha = math.atan2(ky - hy, kx - hx)
    sw_hip, st_hip, sw_knee = _medical(torso_rad, theta, alpha, phi, foot, shank, thigh)
    return sw_hip, st_hip, sw_knee, theta, alpha


def heel_strike(L, foot, shank, thigh, torso_rad):
    """Start of double stance phase 1 (Sec. 4.6, Fig. 4.17): both knees locked straight, the
    legs and the ground form a triangle back toe - hip - front heel.  Returns (front hip, back
    hip) in radians."""
    l1 = math.sqrt(foot * foot + (shank + thigh) ** 2)
    r2 = shank + thigh
    x = (l1 * l1 - r2 * r2 + L * L) / (2.0 * L)
    y2 = l1 * l1 - x * x
    if y2 <= 0:
        raise ValueError("heel-strike triangle has no solution for this step length")
    y = math.sqrt(y2)
    theta = math.atan2(y, x)
    back = torso_rad + theta - math.pi / 2 - math.atan2(foot, shank + thigh)
    # front thigh (= leg, knee straight) absolute angle, + = heel forward of the hip
    beta_f = math.atan2(L - x, y)
    front = torso_rad + beta_f
    return front, back


def kinematics(values):
    """All the geometry of docs/gait.md for a parameter set, in degrees and metres (dict)."""
    foot, shank, thigh = segment_lengths(values)
    b, b_plus_foot = step_length_eq43(foot, shank, thigh)
    L = _v(values, P.P_STEP_LENGTH_M)
    if L == 0:
        L = b
    torso = math.radians(_v(values, P.P_TORSO_ANGLE_DEG))
    ankle = _v(values, P.P_FRONT_ANKLE_FLEXION_DEG)
    # Sec. 4.6: "Fixing the front ankle's flexion at the end of double stance to 6 deg yields
    # phi = pi/2 - 6 pi/180 for the Freudenstein equations in Appendix C."
    phi = math.pi / 2 - math.radians(ankle)
    pr = freudenstein_printed(L, foot, shank, thigh, torso, phi)
    lc = loop_closure(L, foot, shank, thigh, torso, phi)
    for i in range(3):
        if abs(pr[i] - lc[i]) > math.radians(1e-4):
            raise ValueError("Freudenstein and loop-closure solutions disagree")
    if lc[2] < 0:
        # Sec. 4.6 Phase 1: the unlocked front knee flexes to let the hips move forward; a
        # negative flexion would be a hyperextended knee (the step is too short for the ankle).
        raise ValueError("front knee would hyperextend at the end of double stance phase 1 "
                         "(step length %.3f m too short for %.1f deg ankle flexion)" % (L, ankle))
    hs_front, hs_back = heel_strike(L, foot, shank, thigh, torso)
    deg = math.degrees
    return {
        "foot": foot, "shank": shank, "thigh": thigh,
        "step_length": L, "step_length_eq42_b": b, "step_length_eq43_printed": b_plus_foot,
        "torso_deg": deg(torso), "phi_deg": deg(phi),
        # Table 4.1 points from the kinematics alone
        "p1": deg(hs_back), "p4": deg(hs_front),        # heel strike (start of DS phase 1)
        "p2": deg(lc[1]), "p5": deg(lc[0]),             # end of DS phase 1 (four-bar)
        "front_knee": deg(lc[2]),
        "printed": (deg(pr[0]), deg(pr[1]), deg(pr[2])),
        "closure": (deg(lc[0]), deg(lc[1]), deg(lc[2])),
    }


def heel_height(p1_deg, p4_deg, torso_deg, foot, shank, thigh):
    """Height (m) of the front heel above the back toe's ground line when the back hip is at
    p1, the front hip at p4, both knees straight (forward kinematics): 0 if the plan's heel
    strike posture closes the chain."""
    back = math.radians(p1_deg - torso_deg)   # absolute thigh angle, + = knee forward
    front = math.radians(p4_deg - torso_deg)
    leg = shank + thigh
    # hip above the back toe: toe = hip + leg*(sin b, -cos b) + foot*(cos b, sin b)
    hy = leg * math.cos(back) - foot * math.sin(back)
    return hy - leg * math.cos(front)


def heel_strike_front(p1_deg, torso_deg, foot, shank, thigh):
    """Front hip angle (deg) that puts the front heel on the back toe's ground line when the
    back hip is at p1 and both knees are straight (the heel-strike triangle of Fig. 4.17 closed
    for a given back hip; inverse of heel_height).  Raises ValueError when the back leg is
    extended so little that the hip is higher than a straight front leg can reach."""
    back = math.radians(p1_deg - torso_deg)
    leg = shank + thigh
    hy = leg * math.cos(back) - foot * math.sin(back)   # hip height above the back toe
    if not (0 < hy <= leg):
        raise ValueError("no heel-strike posture for a back hip at %.2f deg: the front heel "
                         "cannot reach the ground" % p1_deg)
    return torso_deg + math.degrees(math.acos(hy / leg))


# --- build ----------------------------------------------------------------------------------
def _mdeg(x_deg):
    return x_deg * 1000.0


def _ms(x_s):
    v = x_s * 1000.0
    return int(v + 0.5) if v >= 0 else -int(0.5 - v)


def node_angles(values, kin=None):
    """Table 4.1 points 1..5 (hip angles in degrees, float) for a parameter set, as build()
    uses them (docs/gait.md "Nodes").  Background; raises ValueError like kinematics().  Other
    modules that need the walking envelope (the supervisor) should take it from here rather
    than from max_hip_extension_deg, which is an extension *beyond* the kinematic angle."""
    if kin is None:
        kin = kinematics(values)
    ext = _v(values, P.P_MAX_HIP_EXTENSION_DEG)
    p1 = kin["p1"] - abs(ext)
    p4 = heel_strike_front(p1, kin["torso_deg"], kin["foot"], kin["shank"], kin["thigh"])
    p2 = p1 + (kin["p2"] - kin["p1"])
    return p1, p2, _v(values, P.P_MAX_HIP_FLEXION_DEG), p4, stance_start(values, p1, p4)


def stance_start(values, p1, p4):
    """Point 5, the front hip at the end of double stance (docs/gait.md §13).  The front knee
    stays locked through double stance (issue 14: the seed's loading-response unlock at heel
    strike released a knee that was taking the weight), so the front leg is the stance leg from
    heel strike on: its hip runs from point 4 toward point 1 for the whole step, starting at
    rest (the swing's heel-strike rate) and reaching the constant rate s = (p1 - p4) /
    (T - T_ds/2) at the end of double stance, where single stance continues on the same rate.
    Point 5 is where that puts the hip: p4 + s * T_ds / 2.  (Table 4.2's stance_start_deg, the
    flexed-knee posture of the seed's phase 1, no longer shapes the walk.)"""
    t = _v(values, P.P_STEP_TIME_S)
    half_ds = t * _v(values, P.P_DOUBLE_STANCE_PCT) / 200.0
    return p4 + (p1 - p4) * half_ds / (t - half_ds)


def build(values, plan):
    """Fill `plan` from the parameter array `values` (background).  Returns 0, or raises
    ValueError (plan untouched) if the parameters give an infeasible gait."""
    kin = kinematics(values)
    # Nodes, docs/gait.md "Nodes".  Point 1 is the kinematic heel-strike angle (Sec. 4.6: "the
    # angles defined from the kinematics is a good place to start") extended further by the
    # therapist's max_hip_extension_deg (Table 4.2's printed 0..10 deg: extension *beyond* the
    # kinematic angle, 0 = the kinematic heel strike).  Point 4 closes the heel-strike triangle
    # for point 1 (both knees straight, front heel on the ground, Fig. 4.17), so the plan's heel
    # strike always puts the heel on the ground; extra extension lengthens the step.  Point 2 "is
    # defined relative to point 1" (Sec. 4.1): the back hip extends by (p2 - p1) of the Appendix C
    # four-bar during phase 1.  Points 3 and 5 are the therapist's angles.
    p1, p2, p3, p4, p5 = node_angles(values, kin)
    for name, a in (("point 1", p1), ("point 2", p2), ("point 4", p4), ("point 5", p5),
                    ("kinematic point 2", kin["p2"])):
        if not (HIP_MIN_DEG < a < HIP_MAX_DEG):
            raise ValueError("%s = %.2f deg is outside the hip's hard stops" % (name, a))
    if not (p3 > p4 and p3 > p2):
        raise ValueError("max hip flexion %.2f deg is not above swing start/end (%.2f, %.2f)"
                         % (p3, p2, p4))
    standing = _v(values, P.P_STANDING_ANGLE_DEG)
    seated = _v(values, P.P_SEATED_ANGLE_DEG)
    bent = _v(values, P.P_BENT_FORWARD_ANGLE_DEG)
    extra = _v(values, P.P_FIRST_STEP_FLEXION_EXTRA_DEG)

    # Times, docs/gait.md "Times".
    T = _ms(_v(values, P.P_STEP_TIME_S))
    t_ds = _ms(_v(values, P.P_STEP_TIME_S) * _v(values, P.P_DOUBLE_STANCE_PCT) / 100.0)
    t_ss = T - t_ds
    t_max = _ms(t_ss / 1000.0 * _v(values, P.P_TIME_TO_MAX_FLEXION_PCT) / 100.0)
    t_tr = _ms(_v(values, P.P_TRANSITION_TIME_S))
    if t_ds < 1 or t_ss < 2 or not (0 < t_max < t_ss) or t_tr < 1:
        raise ValueError("step timing infeasible: step %d ms, double stance %d ms, peak %d ms"
                         % (T, t_ds, t_max))
    lock_lead = int(_v(values, P.P_KNEE_LOCK_LEAD_MS) + 0.5)      # ms
    unlock_lead = int(_v(values, P.P_KNEE_UNLOCK_LEAD_MS) + 0.5)
    plan.unlock_lead_ms = unlock_lead

    A1, A2, A3, A4, A5 = _mdeg(p1), _mdeg(p2), _mdeg(p3), _mdeg(p4), _mdeg(p5)
    S, SEAT, BENT = _mdeg(standing), _mdeg(seated), _mdeg(bent)
    # Slope of the back hip's double stance line p1 -> p2 (Sec. 4.6 Stance Trajectory: "The
    # velocity is simply the slope of the line"), mdeg/s.
    s_back = (A2 - A1) * 1000.0 / t_ds
    # Rate of the front (stance) hip at the end of double stance, mdeg/s: the rate that takes it
    # from rest at point 4 to point 5 in T_ds (stance_start()).
    s_front = (A5 - A4) * 2000.0 / t_ds
    av = spline.solve_angle_velocity
    cz = spline.cubic_zero_vel
    traj = []  # (state, role or -1 for both, pieces)
    # Walking states (Table 4.5), docs/gait.md "Walking cycle".
    traj.append((SINGLE_STANCE, 0, av([0, t_max, t_ss], [A2, A3, A4], [0.0, 0.0, 0.0])))
    traj.append((SINGLE_STANCE, 1, av([0, t_ss], [A5, A1], [s_front, s_back])))
    traj.append((DOUBLE_STANCE, 0, av([0, t_ds], [A4, A5], [0.0, s_front])))
    traj.append((DOUBLE_STANCE, 1, av([0, t_ds], [A1, A2], [s_back, 0.0])))
    # First step (Table 4.4: exaggerated swing / cubic stance), from the standing angle to the
    # static split stance posture.
    traj.append((FIRST_STEP, 0, av([0, t_max, t_ss], [S, _mdeg(p3 + extra), A5],
                                   [0.0, 0.0, 0.0])))
    traj.append((FIRST_STEP, 1, cz(S, A2, t_ss)))
    # Cubic transitions between Table 4.3 set points (Sec. 4.5).
    traj.append((SEATED_TO_BENT, -1, cz(SEAT, BENT, t_tr)))
    traj.append((BENT_TO_SEATED, -1, cz(BENT, SEAT, t_tr)))
    traj.append((STANDING_UP, -1, cz(BENT, S, t_tr)))      # starts where bent forward holds
    traj.append((SITTING_DOWN, -1, cz(S, SEAT, t_tr)))
    traj.append((FEET_TOGETHER, 0, cz(A2, S, t_tr)))       # back leg: cubic forward blend
    traj.append((FEET_TOGETHER, 1, cz(A5, S, t_tr)))       # front leg: cubic backward blend

    # Quantize everything into a scratch bank first: a ValueError leaves the plan untouched.
    bank = spline.new_bank(MAX_PIECES)
    slots = []
    off = 0
    for s, r, pieces in traj:
        n = len(pieces)
        if off + n * spline.PIECE_WORDS > len(bank):
            raise ValueError("spline bank too small")
        spline.quantize_into(bank, off, pieces)
        slots.append((s, r, off, n))
        off += n * spline.PIECE_WORDS

    plan.valid = 0
    for i in range(len(plan.coef)):
        plan.coef[i] = bank[i]
    n2 = N_STATES * 2
    for i in range(n2 * 2):
        plan.traj[i] = 0
    for i in range(N_STATES):
        plan.duration_ms[i] = 0
    for s, r, o, n in slots:
        for role in ((0, 1) if r < 0 else (r,)):
            k = s * 2 + role
            plan.traj[k * 2] = o
            plan.traj[k * 2 + 1] = n
    for s in (SEATED_TO_BENT, BENT_TO_SEATED, STANDING_UP, SITTING_DOWN, FEET_TOGETHER):
        plan.duration_ms[s] = t_tr
    plan.duration_ms[FIRST_STEP] = t_ss
    plan.duration_ms[SINGLE_STANCE] = t_ss
    plan.duration_ms[DOUBLE_STANCE] = t_ds

    # Set points (Table 4.3), role-resolved; active states carry their end angles (for the
    # preview and as a hold value), FAULT 0.
    sp = plan.setpoint
    r = spline._round

    def both(s, a):
        sp[s * 2] = r(a)
        sp[s * 2 + 1] = r(a)
    both(SEATED, SEAT)
    both(BENT_FORWARD, BENT)
    both(STANDING, S)
    sp[STATIC_SPLIT_STANCE * 2] = r(A2)      # back leg, swings next
    sp[STATIC_SPLIT_STANCE * 2 + 1] = r(A5)  # front leg
    both(SEATED_TO_BENT, BENT)
    both(BENT_TO_SEATED, SEAT)
    both(STANDING_UP, S)
    both(SITTING_DOWN, SEAT)
    sp[FIRST_STEP * 2] = r(A5)
    sp[FIRST_STEP * 2 + 1] = r(A2)
    sp[SINGLE_STANCE * 2] = r(A4)
    sp[SINGLE_STANCE * 2 + 1] = r(A1)
    sp[DOUBLE_STANCE * 2] = r(A5)
    sp[DOUBLE_STANCE * 2 + 1] = r(A2)
    both(FEET_TOGETHER, S)
    both(FAULT, 0)

    # Knee schedule (Sec. 4.4-4.6, 4.8), docs/gait.md "Knee schedule".  Times since state entry,
    # shifted earlier by the clutch lead times, never before entry.
    for i in range(n2):
        plan.knee_unlock_ms[i] = -1
        plan.knee_lock_ms[i] = -1
        plan.knee_default[i] = 1

    def at(nominal, lead):
        t = nominal - lead
        return t if t > 0 else 0
    for s in (FIRST_STEP, SINGLE_STANCE):
        k = s * 2
        plan.knee_unlock_ms[k] = at(0, unlock_lead)   # swing knee unlocked at the start
        plan.knee_lock_ms[k] = at(t_max, lock_lead)   # locked to flexion at peak hip flexion
    # Double stance: both knees stay locked (issue 14, docs/gait.md §13; the seed unlocks the
    # front knee "just after heel strike", which the bench measured as a release under load).
    for k in (SITTING_DOWN * 2, SITTING_DOWN * 2 + 1):
        plan.knee_default[k] = 0                      # "The knees are unlocked"
        plan.knee_unlock_ms[k] = 0

    nd = plan.nodes
    # Table 4.1 axis of one leg: point 1 (heel strike, leg is back) at 0, point 2 at the end of
    # double stance, point 3 at peak flexion of its swing, point 4 at its heel strike, point 5 at
    # the end of the next double stance.
    times = (0, t_ds, t_ds + t_max, t_ds + t_ss, T + t_ds)
    angs = (A1, A2, A3, A4, A5)
    for i in range(5):
        nd[NODE_T + 2 * i] = times[i]
        nd[NODE_A + 2 * i] = r(angs[i])
    nd[NODE_CYCLE_MS] = 2 * T
    nd[NODE_STEP_LENGTH_UM] = r(kin["step_length"] * 1e6)
    nd[NODE_SS_MS] = t_ss
    nd[NODE_DS_MS] = t_ds
    nd[NODE_TMAX_MS] = t_max
    for i, key in enumerate(("p1", "p2", "p4", "p5")):
        nd[NODE_KIN_A + i] = r(_mdeg(kin[key]))
    nd[NODE_FRONT_KNEE_MDEG] = r(_mdeg(kin["front_knee"]))
    nd[NODE_HS_HEEL_UM] = r(1e6 * heel_height(p1, p4, kin["torso_deg"], kin["foot"],
                                              kin["shank"], kin["thigh"]))
    nd[NODE_TORSO_MDEG] = r(_mdeg(kin["torso_deg"]))
    # Walking extremes over the nodes of the walking states (first step from the standing angle,
    # single and double stance): the deepest extension is point 1 or 2, the highest flexion the
    # first step's exaggerated swing or point 3.  Between nodes the splines stay within a few
    # degrees of them; the supervisor's margin (ENVELOPE_MARGIN_MDEG) covers that.
    plan.walk_lo_mdeg = r(min(A1, A2, A4, A5, S))
    plan.walk_hi_mdeg = r(max(A3, _mdeg(p3 + extra), A2, A5, S))
    plan.valid = 1
    return 0
