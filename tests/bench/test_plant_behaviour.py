"""Behaviour of the bench plants against the seed's hardware description (Ch. 2) and the
pilot assumptions (Section 5.2)."""

import math

import pytest

from hil_bench.plant import DynamicPlant, IdealPlant, PilotModel, make_plant
from hil_bench.plant import mujoco_model as mm


def _hold_torso_in_air(p, pitch_deg=0.0, height=1.6):
    """Test rig: a stiff spring-damper holding the torso in space (generalized forces on the
    root; only this test rig does that, never the pilot model)."""
    d = p.data
    ref = (0.0, height, math.radians(pitch_deg))
    for i, (k, c) in enumerate(((2e5, 4e3), (2e5, 4e3), (5e4, 2e3))):
        d.qfrc_applied[i] = k * (ref[i] - d.qpos[i]) - c * d.qvel[i]


def _pd(p, leg, ref_deg, kp=3.0, kd=0.5):
    p.set_hip_torque(leg, kp * (ref_deg - p.hip_angle_deg(leg)) - kd * p.hip_vel_deg_s(leg))


def _in_air(knee_deg, hip_deg, pitch_deg, engaged):
    p = DynamicPlant(pilot=PilotModel(1.0, 1.0, mode="off"))
    d = p.data
    for leg in (0, 1):
        d.qpos[p._q_hip[leg]] = math.radians(hip_deg)
        d.qpos[p._q_knee[leg]] = math.radians(knee_deg)
        p.set_knee_clutch(leg, False)
        p.set_knee_clutch(leg, engaged)
    d.qpos[0], d.qpos[1], d.qpos[2] = 0.0, 1.6, math.radians(pitch_deg)
    _hold_torso_in_air(p, pitch_deg)
    return p


def _run_in_air(p, hip_deg, pitch_deg, seconds, knee_push=0.0):
    for _ in range(int(seconds * 1000)):
        _hold_torso_in_air(p, pitch_deg)
        for leg in (0, 1):
            _pd(p, leg, hip_deg, kp=20.0, kd=1.0)
        p.data.qfrc_applied[p._v_knee[0]] = knee_push
        p.step()


# --- knee clutch (Ch. 2.4) -----------------------------------------------------------------

def test_engaged_clutch_blocks_flexion():
    # thigh horizontal (hip 90 deg, torso upright), shank at 30 deg: gravity flexes the knee
    p = _in_air(30.0, 90.0, 0.0, engaged=True)
    _run_in_air(p, 90.0, 0.0, 1.0)
    assert p.knee_angle_deg(0) == pytest.approx(30.0, abs=0.5)
    free = _in_air(30.0, 90.0, 0.0, engaged=False)
    _run_in_air(free, 90.0, 0.0, 1.0)
    assert free.knee_angle_deg(0) > 60.0  # the open clutch lets the shank swing down


def test_engaged_clutch_lets_the_knee_extend_and_keeps_the_gain():
    # thigh vertical, shank flexed 60 deg: gravity extends the knee toward 0 while engaged
    p = _in_air(60.0, 0.0, 0.0, engaged=True)
    _run_in_air(p, 0.0, 0.0, 1.5)
    assert p.knee_angle_deg(0) < 3.0
    # ...and, once extended, a flexion push (50 N m) cannot bend it again: the ratchet held
    _run_in_air(p, 0.0, 0.0, 0.5, knee_push=50.0)
    assert p.knee_angle_deg(0) < 3.5


def test_engaged_at_extension_stop_is_rigid_both_ways():
    p = _in_air(0.0, 90.0, 0.0, engaged=True)
    _run_in_air(p, 90.0, 0.0, 0.5, knee_push=60.0)  # flexion push
    assert abs(p.knee_angle_deg(0)) < 0.5
    _run_in_air(p, 90.0, 0.0, 0.5, knee_push=-60.0)  # extension push into the hard stop
    assert abs(p.knee_angle_deg(0)) < 0.5


# --- hip hard stops (Ch. 2.3) and torque limit ---------------------------------------------

def test_hip_hard_stops_hold_at_full_torque():
    p = _in_air(0.0, 0.0, 0.0, engaged=True)
    for tau, stop in ((152.0, mm.HIP_RANGE_DEG[1]), (-152.0, mm.HIP_RANGE_DEG[0])):
        for _ in range(1500):
            _hold_torso_in_air(p)
            p.set_hip_torque(0, tau)
            p.set_hip_torque(1, 0.0)
            p.step()
        assert p.hip_angle_deg(0) == pytest.approx(stop, abs=1.5)
    p.set_hip_torque(0, 1000.0)
    assert p.hip_torque_nm(0) == 152.0  # saturated at the peak rating


# --- standing with the pilot's help (Section 5.2) ------------------------------------------

def _stand(p, seconds, kp=3.0, kd=0.5):
    peak = 0.0
    for _ in range(int(seconds * 1000)):
        for leg in (0, 1):
            _pd(p, leg, 0.0, kp, kd)
            peak = max(peak, abs(p.hip_torque_nm(leg)))
        p.step()
        if p.fallen()[0]:
            break
    return peak


def test_standing_with_locked_knees_is_held_with_modest_hip_torque_and_pilot_help():
    # a loose standing P (seed 4.4: "a loose P controller", 2 N m/deg) from 8 deg of lean
    p = DynamicPlant(posture="standing")
    p.reset("standing", hip_deg=8.0)
    z0 = p.pelvis_position_m()[1]
    peak = _stand(p, 5.0, kp=2.0)
    assert not p.fallen()[0], p.fallen()
    assert abs(p.torso_pitch_deg()) < 8.0
    assert abs(p.knee_angle_deg(0)) < 1.0 and abs(p.knee_angle_deg(1)) < 1.0
    assert abs(p.pelvis_position_m()[1] - z0) < 0.02
    assert peak < 41.9  # within the continuous rating
    e = p.pilot_effort()
    assert 0.0 < e["crutch_mean_bw"] < 0.3  # the pilot helps, within bounds, and it is counted
    assert e["torso_torque_rms_nm"] > 1.0
    assert e["crutch_peak_bw"] <= 0.5 * math.hypot(1.0, math.tan(math.radians(30))) + 1e-9
    assert e["torso_torque_peak_nm"] <= 40.0 + 1e-9
    # the feet carry the rest: knee loads + crutch vertical force ~ weight above the knees
    a = p.anthro
    above_knees = a.body_weight_n - 2 * a.shank.mass_kg * 9.81
    loads = p.knee_load_n(0) + p.knee_load_n(1) + e["now"]["fz_n"]
    assert loads == pytest.approx(above_knees, rel=0.05)


def test_without_the_pilot_the_same_standing_falls():
    p = DynamicPlant(posture="standing", pilot=PilotModel(1.0, 1.0, mode="off"))
    p.reset("standing", hip_deg=8.0)
    _stand(p, 5.0, kp=2.0)
    assert p.fallen()[0]


# --- fall detection ------------------------------------------------------------------------

def test_fall_detected_when_torso_passes_45_degrees():
    p = DynamicPlant(posture="standing", pilot=PilotModel(1.0, 1.0, mode="off"))
    p.reset("standing", hip_deg=3.0)
    for _ in range(3000):
        p.step()  # hips limp: the torso jackknifes forward
        if p.fallen()[0]:
            break
    fallen, reason, t = p.fallen()
    assert fallen and "torso pitch" in reason and t < 3.0
    assert abs(p.torso_pitch_deg()) > 45.0


def test_fall_detected_when_knees_buckle_to_the_floor():
    p = DynamicPlant(posture="standing", pilot=PilotModel(1.0, 1.0, mode="off"))
    for leg in (0, 1):
        p.set_knee_clutch(leg, False)
    for _ in range(3000):
        for leg in (0, 1):
            _pd(p, leg, 0.0, 20.0, 1.0)
        p.step()
        if p.fallen()[0]:
            break
    assert p.fallen()[0]


def test_seated_on_the_chair_is_not_a_fall():
    p = DynamicPlant()  # starts seated
    for _ in range(2000):
        for leg in (0, 1):
            _pd(p, leg, 90.0)
        p.step()
    assert not p.fallen()[0]
    assert p.pilot_effort()["crutch_impulse_bw_s"] == 0.0
    assert p.pelvis_position_m()[1] == pytest.approx(p.anthro.shank.length_m, abs=0.01)


def test_knee_load_is_reported_and_unlocked_knees_flex_when_sitting_down():
    p = DynamicPlant(posture="standing")
    _stand(p, 0.5)
    assert p.knee_load_n(0) > 0.3 * p.anthro.body_weight_n
    # sitting down (seed 4.5): knees unlocked, hips flex -> the loaded knees bend
    for leg in (0, 1):
        p.set_knee_clutch(leg, False)
    for _ in range(800):
        for leg in (0, 1):
            _pd(p, leg, 40.0, 15.0, 1.0)
        p.step()
    assert p.knee_angle_deg(0) > 10.0 and p.knee_angle_deg(1) > 10.0


# --- outputs, conventions, cost ------------------------------------------------------------

def test_seated_posture_reads_medical_angles():
    p = DynamicPlant()
    assert p.hip_angle_deg(0) == pytest.approx(90.0)
    assert p.knee_angle_deg(1) == pytest.approx(90.0)
    assert p.torso_pitch_deg() == pytest.approx(0.0)
    c = p.foot_contacts()
    p.step()
    c = p.foot_contacts()
    assert all(f.heel and f.toe for f in c)
    assert p.toe_clearance_m(0) == pytest.approx(0.0, abs=0.003)
    e = p.energy()
    assert set(e) == {"kinetic_j", "potential_j", "total_j"}


def test_dynamic_plant_steps_3000_ticks_under_pd_hold():
    # Speed is not asserted here: a timed unit test on a shared machine measures the machine
    # (it failed at 1.4 ms and at 166 us of thread CPU per step with both cores loaded).  The
    # plant's share of the bench's time is measured by `make bench` (time_split_s).
    p = DynamicPlant(posture="standing")
    for _ in range(3000):
        for leg in (0, 1):
            _pd(p, leg, 0.0)
        p.step()
    assert not p.fallen()[0]


# --- ideal plant ---------------------------------------------------------------------------

def test_ideal_plant_is_a_first_order_lag_under_p_control():
    p = make_plant("ideal", posture="standing")
    kp = 5.0  # N m/deg; B = 0.5 N m s/deg -> tau = 0.1 s
    for _ in range(100):
        for leg in (0, 1):
            p.set_hip_torque(leg, kp * (20.0 - p.hip_angle_deg(leg)))
        p.step()
    assert p.hip_angle_deg(0) == pytest.approx(20.0 * (1 - math.exp(-1.0)), abs=0.3)


def test_ideal_plant_knee_follows_the_clutch():
    p = IdealPlant(posture="standing")
    for _ in range(500):
        p.set_hip_torque(0, 5.0 * (40.0 - p.hip_angle_deg(0)))
        p.step()
    assert p.knee_angle_deg(0) == 0.0  # engaged: the hip flexes, the knee may not
    p.set_knee_clutch(0, False)
    for _ in range(500):
        p.step()
    assert p.knee_angle_deg(0) > 30.0
    p.set_knee_clutch(0, True)
    for _ in range(1000):
        p.set_hip_torque(0, 5.0 * (0.0 - p.hip_angle_deg(0)))
        p.step()
    assert p.knee_angle_deg(0) < 1.0  # engaged: extension free
    assert p.toe_clearance_m(1) == pytest.approx(0.0, abs=1e-3)


def test_both_plants_share_the_interface():
    names = ["reset", "step", "set_hip_torque", "set_knee_clutch", "hip_angle_deg",
             "hip_vel_deg_s", "knee_angle_deg", "knee_vel_deg_s", "torso_pitch_deg",
             "torso_rate_deg_s", "foot_contacts", "toe_clearance_m", "fallen", "pilot_effort",
             "knee_load_n", "energy", "hip_torque_nm", "knee_clutch_engaged"]
    for kind in ("ideal", "dynamic"):
        p = make_plant(kind, seed=1, dt=0.001)
        for n in names:
            assert callable(getattr(p, n)), (kind, n)
        p.reset("standing")
        p.step()
        assert isinstance(p.time, float)
        assert len(p.foot_contacts()) == 2
        assert p.fallen()[0] in (False, True)
    with pytest.raises(ValueError):
        make_plant("nope")

