# Gait generator: step length (Eq. 4.2/4.3, seed Sec. 4.6), the double stance kinematics
# (Appendix C) against the seed's quoted angles and against forward kinematics written here, the
# Table 4.1 nodes hit by the sampled fixed-point trajectories, continuity of the walking cycle,
# the transitions between Table 4.3 set points, and the knee schedule.  Runs under CPython and
# both MicroPython ports.
import math
from array import array

from firmware import params as P
from firmware.compat import heap_lock, heap_unlock
from firmware.control import gait, spline
from firmware.control.fsm import (SEATED, SEATED_TO_BENT, BENT_FORWARD, BENT_TO_SEATED,
                                  STANDING_UP, STANDING, SITTING_DOWN, FIRST_STEP,
                                  STATIC_SPLIT_STANCE, SINGLE_STANCE, DOUBLE_STANCE,
                                  FEET_TOGETHER, N_STATES)

SW = 0
ST = 1
TOL = 10  # mdeg: fixed point vs float / node


def _values(**kw):
    v = P.defaults()
    for name in kw:
        pid = P.by_name(name)
        assert pid >= 0, name
        v[pid] = P.from_value(pid, kw[name])
    return v


def _kinematic_values(**kw):
    # therapist angles set to what the kinematics derive: the plan then closes the chain
    v = _values(**kw)
    k = gait.kinematics(v)
    # point 1 = kinematic heel strike - max_hip_extension (extension beyond it): 0 here
    v[P.P_MAX_HIP_EXTENSION_DEG] = 0
    v[P.P_STANCE_START_DEG] = P.from_value(P.P_STANCE_START_DEG, k["p5"])
    return v


def _plan(v):
    p = gait.GaitPlan()
    assert gait.build(v, p) == 0
    assert p.valid == 1
    return p


_out = array("i", [0, 0])


def _at(plan, s, r, t):
    k = s * 2 + r
    n = plan.traj[k * 2 + 1]
    assert n > 0, (s, r)
    spline.sample(plan.coef, plan.traj[k * 2], n, t, _out)
    return _out[0], _out[1]


# --- forward kinematics, written here from the medical angle definitions (Sec. 3.1, Fig. 4.1) --
def _fk_front_heel(back_hip, front_hip, front_knee, torso, foot, shank, thigh):
    """Back toe on the ground at the origin, back knee straight: position (x, y) of the front
    heel.  Angles in degrees; thigh absolute angle = hip angle - torso lean (+ = knee forward of
    the hip); the shank is the thigh rotated back by the knee flexion; the foot is at a right
    angle to the shank, pointing forward."""
    b = math.radians(back_hip - torso)
    leg = shank + thigh
    # toe = hip + leg*(sin b, -cos b) + foot*(cos b, sin b)  ->  hip = -that offset
    hx = -(leg * math.sin(b) + foot * math.cos(b))
    hy = -(-leg * math.cos(b) + foot * math.sin(b))
    f = math.radians(front_hip - torso)
    kx = hx + thigh * math.sin(f)
    ky = hy - thigh * math.cos(f)
    s = f - math.radians(front_knee)
    return kx + shank * math.sin(s), ky - shank * math.cos(s), s


def test_segment_lengths_appendix_a():
    foot, shank, thigh = gait.segment_lengths(P.defaults())
    # Table A.1 for 1.75 m: 0.2275, 0.4987, 0.4287 m
    assert abs(foot - 0.2275) < 1e-9
    assert abs(shank - 0.49875) < 1e-9
    assert abs(thigh - 0.42875) < 1e-9
    f2, s2, t2 = gait.segment_lengths(_values(thigh_length_m=0.40))
    assert abs(t2 - 0.40) < 1e-9 and abs(s2 - 0.49875) < 1e-9


def test_step_length_eq_4_3():
    # Sec. 4.6: "a step length L_step = 30.68 cm" for the Appendix A pilot
    k = gait.kinematics(P.defaults())
    assert abs(k["step_length"] * 100 - 30.68) < 0.005
    # Eq. 4.3 as printed (b + l_foot) gives the heel-to-heel 53.43 cm, not the quoted number
    assert abs(k["step_length_eq43_printed"] * 100 - 53.43) < 0.005
    # measured step length overrides
    k2 = gait.kinematics(_values(step_length_m=0.28))
    assert abs(k2["step_length"] - 0.28) < 1e-9


def test_seed_quoted_angles():
    # Sec. 4.6 quotes -22.65 deg (maximum hip extension) and 14.29 deg (stance start) with a
    # 6 deg torso; the printed formulas reproduce them with zero ankle flexion (phi = pi/2) ...
    k0 = gait.kinematics(_values(front_ankle_flexion_deg=0))
    assert abs(k0["printed"][1] - (-22.65)) < 0.005, k0["printed"]
    assert abs(k0["printed"][0] - 14.29) < 0.005, k0["printed"]
    # ... and with the 6 deg allowance the text specifies (phi = pi/2 - 6 deg) give:
    k6 = gait.kinematics(P.defaults())
    assert abs(k6["printed"][1] - (-24.278)) < 0.005
    assert abs(k6["printed"][0] - 17.816) < 0.005
    # both solution methods agree
    for k in (k0, k6):
        for i in range(3):
            assert abs(k["printed"][i] - k["closure"][i]) < 1e-6


def test_four_bar_closes_chain():
    for ankle, torso, height in ((6, 6, 1.75), (0, 6, 1.75), (10, 0, 1.60), (3, 15, 1.95)):
        v = _values(front_ankle_flexion_deg=ankle, torso_angle_deg=torso, pilot_height_m=height)
        k = gait.kinematics(v)
        L = k["step_length"]
        # end of double stance phase 1: front knee flexed, front shank at phi
        x, y, s = _fk_front_heel(k["p2"], k["p5"], k["front_knee"], torso,
                                 k["foot"], k["shank"], k["thigh"])
        assert abs(x - L) < 1e-3 and abs(y) < 1e-3, (x, y, L)
        assert abs(math.degrees(s) + ankle) < 1e-6          # the shank leans forward by ankle
        assert k["front_knee"] > 0                           # knee flexed, not hyperextended
        # heel strike: both knees straight
        x, y, s = _fk_front_heel(k["p1"], k["p4"], 0.0, torso, k["foot"], k["shank"], k["thigh"])
        assert abs(x - L) < 1e-3 and abs(y) < 1e-3, (x, y, L)
        # Sec. 4.1: "point 5 flexing ... and point 2 extending past point 1"
        assert k["p2"] < k["p1"] and k["p5"] > k["p4"]


def test_infeasible_four_bar_raises_plan_untouched():
    p = _plan(P.defaults())
    before = array("i", p.coef)
    # a long step drives the back hip past the -40 deg hard stop; a short one with a stiff ankle
    # would hyperextend the front knee; an impossible one has no four-bar solution at all
    for bad in (dict(step_length_m=0.8), dict(step_length_m=0.8, front_ankle_flexion_deg=15),
                dict(step_length_m=0.2, front_ankle_flexion_deg=0)):
        try:
            gait.build(_values(**bad), p)
            assert False, "expected ValueError"
        except ValueError:
            pass
    # a chain that cannot close (step longer than the legs reach): both solvers refuse
    for fn in (gait.freudenstein_printed, gait.loop_closure):
        try:
            fn(2.0, 0.2275, 0.49875, 0.42875, 0.1, math.pi / 2)
            assert False, "expected ValueError"
        except ValueError:
            pass
    assert p.valid == 1
    for i in range(len(before)):
        assert p.coef[i] == before[i]


def _nodes_hit(v):
    p = _plan(v)
    nd = p.nodes
    t_ss = nd[gait.NODE_SS_MS]
    t_ds = nd[gait.NODE_DS_MS]
    t_max = nd[gait.NODE_TMAX_MS]
    T = t_ss + t_ds
    a = [nd[gait.NODE_A + 2 * i] for i in range(5)]
    tt = [nd[gait.NODE_T + 2 * i] for i in range(5)]
    assert tt == [0, t_ds, t_ds + t_max, T, T + t_ds]
    assert nd[gait.NODE_CYCLE_MS] == 2 * T
    # point 1: back (stance-role) hip at heel strike = end of single stance, start of DS
    assert abs(_at(p, SINGLE_STANCE, ST, t_ss)[0] - a[0]) <= TOL
    assert abs(_at(p, DOUBLE_STANCE, ST, 0)[0] - a[0]) <= TOL
    # point 2: back hip at the end of double stance = swing start
    assert abs(_at(p, DOUBLE_STANCE, ST, t_ds)[0] - a[1]) <= TOL
    assert abs(_at(p, SINGLE_STANCE, SW, 0)[0] - a[1]) <= TOL
    # point 3: peak flexion with zero rate
    ang, rate = _at(p, SINGLE_STANCE, SW, t_max)
    assert abs(ang - a[2]) <= TOL and abs(rate) <= 50
    for dt in (-50, -10, 10, 50):
        assert _at(p, SINGLE_STANCE, SW, t_max + dt)[0] < ang   # it is the maximum
    # point 4: swing end at heel strike, zero rate (Sec. 4.6 Swing Trajectory)
    ang, rate = _at(p, SINGLE_STANCE, SW, t_ss)
    assert abs(ang - a[3]) <= TOL and abs(rate) <= 50
    assert abs(_at(p, DOUBLE_STANCE, SW, 0)[0] - a[3]) <= TOL
    # point 5: front hip at the end of double stance = stance start
    assert abs(_at(p, DOUBLE_STANCE, SW, t_ds)[0] - a[4]) <= TOL
    assert abs(_at(p, SINGLE_STANCE, ST, 0)[0] - a[4]) <= TOL
    return p, a


def test_table_4_1_nodes_default_params():
    d = P.defaults()
    p, a = _nodes_hit(d)
    # points 3 and 5 are the therapist's angles; point 1 is the kinematic heel-strike angle
    # extended by max_hip_extension_deg (docs/gait.md "Nodes")
    k = gait.kinematics(d)
    assert abs(a[0] - (k["p1"] * 1000 - d[P.P_MAX_HIP_EXTENSION_DEG])) <= 1
    assert a[2] == d[P.P_MAX_HIP_FLEXION_DEG]
    # point 5 is derived (docs/gait.md §13): the front hip after half a double stance of
    # acceleration from rest to the constant stance rate (p1 - p4) / (T - T_ds / 2)
    T = P.to_value(P.P_STEP_TIME_S, d[P.P_STEP_TIME_S])
    half = T * P.to_value(P.P_DOUBLE_STANCE_PCT, d[P.P_DOUBLE_STANCE_PCT]) / 200.0
    assert abs(a[4] - (a[3] + (a[0] - a[3]) * half / (T - half))) <= 2
    # the table defaults are the kinematic set for the default pilot: the chain closes
    assert abs(p.nodes[gait.NODE_HS_HEEL_UM]) < 50
    # extension beyond the kinematic angle (Table 4.2's printed range) keeps the heel-strike
    # triangle closed (point 4 follows point 1), it lengthens the step
    for ext in (2.5, 10.0):
        v = _values(max_hip_extension_deg=ext)
        p2, a2 = _nodes_hit(v)
        assert abs(a2[0] - (k["p1"] - ext) * 1000) <= 1
        assert abs(p2.nodes[gait.NODE_HS_HEEL_UM]) < 50
        assert a2[3] > a[3]


def test_table_4_1_nodes_kinematic_params():
    v = _kinematic_values()
    p, a = _nodes_hit(v)
    k = gait.kinematics(v)
    for got, want in zip(a, (k["p1"], k["p2"], None, k["p4"], None)):
        if want is not None:
            assert abs(got - want * 1000) <= 1
    # the plan's heel strike posture puts the front heel on the ground
    assert abs(p.nodes[gait.NODE_HS_HEEL_UM]) < 50
    # nominal Table 4.1 percentages with 20 % double stance and the peak at 62.5 % of swing:
    # 0 / 10 / 35 / 50 / 60 % of the cycle
    v2 = _kinematic_values(double_stance_pct=20, time_to_max_flexion_pct=62.5, step_time_s=1.2)
    p2 = _plan(v2)
    cyc = p2.nodes[gait.NODE_CYCLE_MS]
    pct = [100 * p2.nodes[gait.NODE_T + 2 * i] // cyc for i in range(5)]
    assert pct == [0, 10, 35, 50, 60], pct


def _cont(p, s_a, r_a, t_a, s_b, r_b, t_b, rate=True):
    a1, v1 = _at(p, s_a, r_a, t_a)
    a2, v2 = _at(p, s_b, r_b, t_b)
    assert abs(a1 - a2) <= TOL, (s_a, r_a, a1, s_b, r_b, a2)
    if rate:
        assert abs(v1 - v2) <= 100, (s_a, r_a, v1, s_b, r_b, v2)


def test_walking_cycle_continuity():
    for v in (P.defaults(), _kinematic_values(step_time_s=1.5, double_stance_pct=5)):
        p = _plan(v)
        t_ss = p.duration_ms[SINGLE_STANCE]
        t_ds = p.duration_ms[DOUBLE_STANCE]
        # heel strike: single stance -> double stance, same roles
        _cont(p, SINGLE_STANCE, SW, t_ss, DOUBLE_STANCE, SW, 0)
        _cont(p, SINGLE_STANCE, ST, t_ss, DOUBLE_STANCE, ST, 0)
        # end of step, forward held: double stance -> single stance, roles flip
        _cont(p, DOUBLE_STANCE, ST, t_ds, SINGLE_STANCE, SW, 0)
        _cont(p, DOUBLE_STANCE, SW, t_ds, SINGLE_STANCE, ST, 0)
        # the back hip flips at zero rate; the front (stance) hip keeps the stance rate through
        # the flip (docs/gait.md §13), so resting in static split stance stops it from that
        # rate and walking on from rest starts it on that rate (angles continuous)
        for s, r, t in ((DOUBLE_STANCE, ST, t_ds), (SINGLE_STANCE, SW, 0)):
            assert abs(_at(p, s, r, t)[1]) <= 50
        T = p.duration_ms[SINGLE_STANCE] + t_ds
        s_front = (p.nodes[gait.NODE_A] - p.nodes[gait.NODE_A + 6]) * 1000.0 / (T - t_ds / 2.0)
        for s, r, t in ((DOUBLE_STANCE, SW, t_ds), (SINGLE_STANCE, ST, 0)):
            assert abs(_at(p, s, r, t)[1] - s_front) <= 100
        sss = STATIC_SPLIT_STANCE * 2
        assert abs(_at(p, DOUBLE_STANCE, ST, t_ds)[0] - p.setpoint[sss + SW]) <= TOL
        assert abs(_at(p, DOUBLE_STANCE, SW, t_ds)[0] - p.setpoint[sss + ST]) <= TOL
        assert abs(_at(p, SINGLE_STANCE, SW, 0)[0] - p.setpoint[sss + SW]) <= TOL
        assert abs(_at(p, SINGLE_STANCE, ST, 0)[0] - p.setpoint[sss + ST]) <= TOL
        # no jumps inside the states either (largest 1 ms step < 0.5 deg)
        for s in (SINGLE_STANCE, DOUBLE_STANCE):
            for r in (SW, ST):
                prev = _at(p, s, r, 0)[0]
                for t in range(1, p.duration_ms[s] + 1):
                    a = _at(p, s, r, t)[0]
                    assert abs(a - prev) < 500
                    prev = a


def test_first_step():
    v = P.defaults()
    p = _plan(v)
    T = p.duration_ms[FIRST_STEP]
    stand = v[P.P_STANDING_ANGLE_DEG]
    sss = STATIC_SPLIT_STANCE * 2
    for r in (SW, ST):
        a, rate = _at(p, FIRST_STEP, r, 0)
        assert abs(a - stand) <= TOL and abs(rate) <= 50
    # ends in static split stance; the roles flip on entry: the first-step swing leg is the front
    a, rate = _at(p, FIRST_STEP, SW, T)
    assert abs(a - p.setpoint[sss + ST]) <= TOL and abs(rate) <= 50
    a, rate = _at(p, FIRST_STEP, ST, T)
    assert abs(a - p.setpoint[sss + SW]) <= TOL and abs(rate) <= 50
    # exaggerated swing: peak above max hip flexion by the extra, at the same peak time
    peak = -10 ** 9
    for t in range(T + 1):
        peak = max(peak, _at(p, FIRST_STEP, SW, t)[0])
    want = v[P.P_MAX_HIP_FLEXION_DEG] + v[P.P_FIRST_STEP_FLEXION_EXTRA_DEG]
    assert abs(peak - want) <= TOL


def test_transitions_between_set_points():
    v = P.defaults()
    p = _plan(v)
    seated = v[P.P_SEATED_ANGLE_DEG]
    bent = v[P.P_BENT_FORWARD_ANGLE_DEG]
    stand = v[P.P_STANDING_ANGLE_DEG]
    assert p.setpoint[SEATED * 2] == seated and p.setpoint[SEATED * 2 + 1] == seated
    assert p.setpoint[BENT_FORWARD * 2] == bent
    assert p.setpoint[STANDING * 2 + 1] == stand
    for s in (SEATED, BENT_FORWARD, STANDING, STATIC_SPLIT_STANCE):
        assert p.traj[(s * 2) * 2 + 1] == 0 and p.traj[(s * 2 + 1) * 2 + 1] == 0
        assert p.duration_ms[s] == 0
    sss = STATIC_SPLIT_STANCE * 2
    cases = ((SEATED_TO_BENT, (seated, seated), (bent, bent)),
             (BENT_TO_SEATED, (bent, bent), (seated, seated)),
             (STANDING_UP, (bent, bent), (stand, stand)),      # from where bent forward holds
             (SITTING_DOWN, (stand, stand), (seated, seated)),
             (FEET_TOGETHER, (p.setpoint[sss], p.setpoint[sss + 1]), (stand, stand)))
    T = round(P.to_value(P.P_TRANSITION_TIME_S, v[P.P_TRANSITION_TIME_S]) * 1000)
    for s, start, end in cases:
        assert p.duration_ms[s] == T
        for r in (SW, ST):
            a, rate = _at(p, s, r, 0)
            assert abs(a - start[r]) <= TOL and abs(rate) <= 50, (s, r, a, rate)
            a, rate = _at(p, s, r, T)
            assert abs(a - end[r]) <= TOL and abs(rate) <= 50, (s, r, a, rate)
            a, rate = _at(p, s, r, T // 2)
            assert abs(a - (start[r] + end[r]) // 2) <= TOL      # symmetric cubic


def test_knee_schedule():
    v = P.defaults()
    p = _plan(v)
    lead = v[P.P_KNEE_LOCK_LEAD_MS]
    t_max = p.nodes[gait.NODE_TMAX_MS]
    t_ds = p.duration_ms[DOUBLE_STANCE]
    for s in (FIRST_STEP, SINGLE_STANCE):
        assert p.knee_unlock_ms[s * 2 + SW] == 0                     # unlock at the start
        assert p.knee_lock_ms[s * 2 + SW] == max(0, t_max - lead)    # locked by peak flexion
        assert p.knee_unlock_ms[s * 2 + ST] == -1 and p.knee_lock_ms[s * 2 + ST] == -1
        assert p.knee_default[s * 2 + ST] == 1                       # stance knee locked
    k = DOUBLE_STANCE * 2
    # both knees stay locked through double stance (issue 14, docs/gait.md §13)
    assert p.knee_unlock_ms[k + SW] == -1 and p.knee_default[k + SW] == 1
    assert t_ds > 0 and lead > 0
    assert p.knee_unlock_ms[k + ST] == -1 and p.knee_default[k + ST] == 1
    for r in (SW, ST):
        assert p.knee_default[SITTING_DOWN * 2 + r] == 0
        assert p.knee_lock_ms[SITTING_DOWN * 2 + r] == -1
        for s in (SEATED, SEATED_TO_BENT, BENT_FORWARD, BENT_TO_SEATED, STANDING_UP, STANDING,
                  STATIC_SPLIT_STANCE, FEET_TOGETHER):
            assert p.knee_default[s * 2 + r] == 1
            assert p.knee_unlock_ms[s * 2 + r] == -1


def test_infeasible_timing_and_flexion_raise():
    for bad in (dict(max_hip_flexion_deg=5),):
        try:
            gait.build(_values(**bad), gait.GaitPlan())
            assert False, "expected ValueError"
        except ValueError:
            pass


def test_walking_sample_allocation_free():
    p = _plan(P.defaults())
    out = array("i", [0, 0])
    sample = spline.sample
    coef = p.coef
    traj = p.traj
    k0 = SINGLE_STANCE * 2
    o0 = traj[k0 * 2]
    n0 = traj[k0 * 2 + 1]
    o1 = traj[(k0 + 1) * 2]
    n1 = traj[(k0 + 1) * 2 + 1]
    T = p.duration_ms[SINGLE_STANCE]
    t = 0
    heap_lock()
    try:
        while t <= T:
            sample(coef, o0, n0, t, out)
            sample(coef, o1, n1, t, out)
            t += 1
    finally:
        heap_unlock()
    assert t == T + 1
