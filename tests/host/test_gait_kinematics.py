"""Gait kinematics and the walking cycle, host side (numpy + hypothesis).

- The double stance postures (heel strike triangle, end of phase 1 four-bar, Appendix C) close the
  kinematic chain: forward kinematics with rotation matrices, written here, puts the front heel
  on the ground at L_step from the back toe (< 1 mm) for random pilots, ankles and torso angles.
- The printed Freudenstein path (Eq. C.1-C.3) and the Cartesian loop closure agree.
- A stitched continuous walk (single stance -> double stance -> flip -> ...), sampled from the
  fixed-point bank every ms as the tick does, has no angle or rate jumps at the state boundaries,
  and the sampled rate agrees with the finite difference of the sampled angle.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware import params as P
from firmware.control import gait, spline
from firmware.control.fsm import DOUBLE_STANCE, SINGLE_STANCE, N_STATES


def _values(**kw):
    v = P.defaults()
    for name, x in kw.items():
        pid = P.by_name(name)
        assert pid >= 0
        v[pid] = P.from_value(pid, x)
    return v


def _rot(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


DOWN = np.array([0.0, -1.0])


def front_heel(back_hip, front_hip, front_knee, torso, foot, shank, thigh):
    """Forward kinematics from the medical angles (Sec. 3.1): the torso's downward line is DOWN
    rotated forward (clockwise seen with x forward, y up) by the torso lean; the thigh is that
    line rotated forward by the hip flexion; the shank is the thigh rotated back by the knee
    flexion; the foot points forward at a right angle to the shank.  Back toe at the origin,
    back knee straight.  Returns the front heel position and the front shank direction."""
    torso_down = _rot(-torso) @ DOWN            # torso + leans forward -> its downward line back
    b_dir = _rot(back_hip) @ torso_down          # hip flexion: thigh forward, i.e. ccw
    ankle_b = (shank + thigh) * b_dir
    toe_b = ankle_b + foot * (_rot(90) @ b_dir)
    hip = -toe_b
    f_dir = _rot(front_hip) @ torso_down
    knee = hip + thigh * f_dir
    s_dir = _rot(-front_knee) @ f_dir
    heel = knee + shank * s_dir
    return heel, s_dir


@settings(max_examples=200, deadline=None)
@given(height=st.floats(1.45, 2.0), ankle=st.floats(0, 15), torso=st.floats(0, 20),
       step=st.one_of(st.just(0.0), st.floats(0.2, 0.6)))
def test_double_stance_postures_close_the_chain(height, ankle, torso, step):
    v = _values(pilot_height_m=height, front_ankle_flexion_deg=ankle, torso_angle_deg=torso,
                step_length_m=step)
    try:
        k = gait.kinematics(v)
    except ValueError:
        return  # infeasible (hyperextended knee): refused, checked in the firmware tests
    L = k["step_length"]
    f, s, t = k["foot"], k["shank"], k["thigh"]
    heel, s_dir = front_heel(k["p2"], k["p5"], k["front_knee"], k["torso_deg"], f, s, t)
    assert np.allclose(heel, [L, 0.0], atol=1e-3), (heel, L)
    # front shank leans forward by the ankle allowance: phi = pi/2 - ankle from the ground
    phi = math.degrees(math.atan2(-s_dir[1], -s_dir[0]))
    ankle_stored = P.to_value(P.P_FRONT_ANKLE_FLEXION_DEG, v[P.P_FRONT_ANKLE_FLEXION_DEG])
    assert abs(phi - (90.0 - ankle_stored)) < 1e-6
    heel, _ = front_heel(k["p1"], k["p4"], 0.0, k["torso_deg"], f, s, t)
    assert np.allclose(heel, [L, 0.0], atol=1e-3)
    assert np.allclose(k["printed"], k["closure"], atol=1e-6)


def test_default_pilot_numbers():
    k = gait.kinematics(P.defaults())
    assert k["step_length"] == pytest.approx(0.3068, abs=5e-5)
    assert k["printed"][1] == pytest.approx(-24.278, abs=1e-3)
    assert k["printed"][0] == pytest.approx(17.816, abs=1e-3)
    k0 = gait.kinematics(_values(front_ankle_flexion_deg=0))
    assert (round(k0["printed"][1], 2), round(k0["printed"][0], 2)) == (-22.65, 14.29)


def _sampler(plan):
    import array
    out = array.array("i", [0, 0])

    def at(s, r, t):
        k = s * 2 + r
        spline.sample(plan.coef, plan.traj[k * 2], plan.traj[k * 2 + 1], t, out)
        return out[0], out[1]
    return at


def _walk(plan, steps=4):
    """Angles and rates of both legs, every ms, for continuous walking (forward held): single
    stance then double stance, swing side flipping after each double stance."""
    at = _sampler(plan)
    swing = 0
    ang = [[], []]
    rate = [[], []]
    bounds = []
    for _ in range(steps):
        for s in (SINGLE_STANCE, DOUBLE_STANCE):
            # the FSM enters a state at t_ms = 0 and leaves it on the tick t_ms reaches duration
            for t in range(plan.duration_ms[s]):
                for leg in (0, 1):
                    a, r = at(s, 0 if leg == swing else 1, t)
                    ang[leg].append(a)
                    rate[leg].append(r)
            bounds.append(len(ang[0]))
        swing = 1 - swing
    return np.array(ang, float), np.array(rate, float), bounds


@pytest.mark.parametrize("kw", [{}, {"step_time_s": 1.5, "double_stance_pct": 5},
                                {"step_time_s": 0.9, "double_stance_pct": 20,
                                 "time_to_max_flexion_pct": 35}])
def test_continuous_walk_has_no_jumps(kw):
    plan = gait.GaitPlan()
    gait.build(_values(**kw), plan)
    ang, rate, bounds = _walk(plan)
    dang = np.abs(np.diff(ang, axis=1))
    drate = np.abs(np.diff(rate, axis=1))
    # every 1 ms angle step is what the rate predicts (no position jump anywhere)
    pred = np.abs(rate[:, 1:] + rate[:, :-1]) / 2 / 1000.0
    assert np.all(np.abs(dang - pred) < 15 + 0.02 * pred), np.max(np.abs(dang - pred))
    # at the boundaries the rate changes by about as much as inside the states (velocity
    # continuous: the 1 ms rate step is the acceleration, and the two quartics that meet there
    # share the rate, not the acceleration; 25 % allowance)
    inside = np.max(np.delete(drate, [b - 1 for b in bounds[:-1]], axis=1))
    for b in bounds[:-1]:
        assert np.all(drate[:, b - 1] <= max(1.25 * inside, 200)), (b, drate[:, b - 1], inside)


def test_rate_is_the_derivative_of_the_angle():
    plan = gait.GaitPlan()
    gait.build(P.defaults(), plan)
    at = _sampler(plan)
    for s in range(N_STATES):
        for r in (0, 1):
            n = plan.traj[(s * 2 + r) * 2 + 1]
            if not n:
                continue
            T = plan.duration_ms[s]
            a = np.array([at(s, r, t)[0] for t in range(T + 1)], float)
            v = np.array([at(s, r, t)[1] for t in range(T + 1)], float)
            # central difference over +-10 ms: angle rounding (<= 5 mdeg) costs <= 500 mdeg/s,
            # the stencil's truncation error h^2/6 * jerk <= 200 mdeg/s on the shortest pieces
            h = 10
            fd = (a[2 * h:] - a[:-2 * h]) / (2 * h * 1e-3)
            err = np.max(np.abs(fd - v[h:-h]))
            assert err < 700 + 0.01 * np.max(np.abs(v)), (s, r, err)


def test_stance_trajectory_is_monotone():
    # Sec. 4.6 Stance Trajectory: point 5 -> point 1 -> point 2, "nearly linear": the stance hip
    # only extends through single stance and double stance (no reversal before point 2)
    plan = gait.GaitPlan()
    gait.build(P.defaults(), plan)
    at = _sampler(plan)
    seq = [at(SINGLE_STANCE, 1, t)[0] for t in range(plan.duration_ms[SINGLE_STANCE])]
    seq += [at(DOUBLE_STANCE, 1, t)[0] for t in range(plan.duration_ms[DOUBLE_STANCE] + 1)]
    assert np.all(np.diff(seq) <= 1)


def _ds_back_toe_rise_mm(v):
    """Back toe height above the front heel (mm) at the start and end of double stance, for the
    plan's double-stance hip references with both knees straight and the torso at its walking
    angle (forward kinematics of this file, back toe pinned at the origin)."""
    plan = gait.GaitPlan()
    gait.build(v, plan)
    k = gait.kinematics(v)
    at = _sampler(plan)
    t_ds = plan.duration_ms[DOUBLE_STANCE]
    rise = []
    for t in (0, t_ds):
        front = at(DOUBLE_STANCE, 0, t)[0] / 1000.0
        back = at(DOUBLE_STANCE, 1, t)[0] / 1000.0
        heel, _ = front_heel(back, front, 0.0, k["torso_deg"], k["foot"], k["shank"], k["thigh"])
        rise.append(-heel[1] * 1000.0)
    return rise


@pytest.mark.parametrize("kw", [{}, {"pilot_height_m": 1.52, "pilot_mass_kg": 50},
                                {"pilot_height_m": 1.88, "pilot_mass_kg": 100},
                                {"step_time_s": 0.9}, {"step_time_s": 1.5},
                                {"max_hip_flexion_deg": 20}, {"max_hip_flexion_deg": 40},
                                {"double_stance_pct": 15, "step_time_s": 1.5}])
def test_locked_double_stance_lifts_the_back_toe(kw):
    """docs/gait.md s.13: with both knees locked the double-stance references move the hip on,
    so the straight back leg must leave the floor; the knee gate needs >= 5 mm of it
    (knee_gate.LIFT_MM) before the FSM lets single stance start (fsm.LIFT_WAIT_MS)."""
    from firmware.control import knee_gate
    start, end = _ds_back_toe_rise_mm(_values(**kw))
    assert abs(start) < 1.0, start            # heel strike: the triangle closes
    assert end >= knee_gate.LIFT_MM + 3, end   # lifted, with margin, at the end of double stance
