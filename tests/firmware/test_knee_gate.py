# Tests of firmware/control/knee_gate.py (docs/fsm.md "Unlock gate"): the kinematics against
# planar geometry computed independently here with math (Appendix A: leg = thigh + shank, foot at
# right angles to the shank), the lever rule against its definition, and the gate's decisions per
# state.  Plain asserts, zero-argument tests: pytest, MicroPython unix and WebAssembly ports.
import math
from array import array

from firmware import params as P
from firmware.compat import heap_lock, heap_unlock
from firmware.control import fsm as F
from firmware.control import knee_gate as G
from firmware.control import loop as L


class FakeFsm:
    def __init__(self, state, swing=F.LEFT):
        self.state = state
        self.swing = swing
        self.plan = None


def _meas(hip_l, hip_r, knee_l=0, knee_r=0, pitch=0):
    m = array("i", [0] * L.N_MEAS)
    m[L.M_HIP_L] = hip_l
    m[L.M_HIP_R] = hip_r
    m[L.M_KNEE_L] = knee_l
    m[L.M_KNEE_R] = knee_r
    m[L.M_PITCH] = pitch
    return m


def _gate():
    g = G.KneeGate()
    g.configure(P.defaults())        # 1.75 m: thigh 0.245 H, shank 0.285 H, foot 0.13 H
    return g


def _lowest_z(thigh_deg, knee_deg, lt, ls, foot):
    # independent: lowest point of the foot (mm, z up, hip at 0) of a leg whose thigh is
    # thigh_deg from the vertical (+ forward) and knee flexed knee_deg
    a = math.radians(thigh_deg)
    b = math.radians(thigh_deg - knee_deg)
    az = -lt * math.cos(a) - ls * math.cos(b)
    heel = foot * 0.22
    return min(az + (foot - heel) * math.sin(b), az - heel * math.sin(b))


def _both_down(g, front_thigh_deg, pitch_mdeg, front=F.LEFT):
    # a split stance with both feet on the floor (equal lowest points by the independent
    # geometry): the front thigh at front_thigh_deg from the vertical, the back one found
    lt, ls, foot = g.thigh_mm, g.shank_mm, g.foot_mm
    zf = _lowest_z(front_thigh_deg, 0, lt, ls, foot)
    b = min(range(0, 45000, 100), key=lambda x: abs(_lowest_z(-x / 1000, 0, lt, ls, foot) - zf))
    hf = int(front_thigh_deg * 1000) + pitch_mdeg
    hb = -b + pitch_mdeg
    return _meas(hf, hb, 0, 0, pitch_mdeg) if front == F.LEFT else _meas(hb, hf, 0, 0, pitch_mdeg)


def test_sine_table_matches_math():
    for mdeg in range(-200000, 200001, 3701):
        assert abs(G.sin_q15(mdeg) - 32768 * math.sin(math.radians(mdeg / 1000))) <= 8


def test_foot_heights_follow_planar_geometry():
    g = _gate()
    lt, ls, foot = g.thigh_mm, g.shank_mm, g.foot_mm
    assert abs(lt - 429) <= 1 and abs(ls - 499) <= 1         # Table A.1 for 1.75 m
    for hl, kl, hr, kr, pitch in ((0, 0, 0, 0, 0), (20000, 0, -5000, 0, 0), (35000, 60000, -10000, 0, 5000),
                                  (10000, 5000, 10000, 0, 8000)):
        g.evaluate(_meas(hl, hr, kl, kr, pitch))
        zl = _lowest_z((hl - pitch) / 1000, kl / 1000, lt, ls, foot)
        zr = _lowest_z((hr - pitch) / 1000, kr / 1000, lt, ls, foot)
        assert abs(g.low_z[0] - zl) <= 3 and abs(g.low_z[1] - zr) <= 3, (g.low_z[0], zl, g.low_z[1], zr)
        assert abs(g.lift_mm[0] - (zl - zr)) <= 5


def test_lever_rule_shares():
    g = _gate()
    # symmetric split stance, upright trunk: the centre of mass is over the hip, halfway
    g.evaluate(_meas(20000, -20000))
    assert abs(g.share_pm[0] - 500) <= 5 and abs(g.share_pm[0] + g.share_pm[1] - 1000) <= 2
    # the trunk pitched forward moves the centre of mass toward the front (left) foot
    g.evaluate(_meas(25000, -15000, 0, 0, 10000))
    assert g.share_pm[0] > 600 and g.share_pm[1] < 400
    # feet side by side: no lever evidence
    g.evaluate(_meas(1000, 0))
    assert g.share_pm[0] == 500 and g.share_pm[1] == 500


def test_single_stance_unlock_waits_while_the_back_leg_carries_the_weight():
    g = _gate()
    fsm = FakeFsm(F.SINGLE_STANCE, F.RIGHT)       # right = swing = back leg
    out = array("i", [0] * L.N_OUT)
    loaded = _meas(10000, -25000, 0, 0, -20000)    # trunk far back over the back (right) foot
    g.evaluate(loaded)
    assert g.share_pm[1] >= G.SWING_LOADED_PM and g.lift_mm[1] < G.LIFT_MM
    unloaded = _both_down(g, 20.0, 15000)          # trunk over the front foot
    for _ in range(10):
        out[L.O_KNEE_CMD] = 1                      # the FSM: left locked, right unlocked
        g.apply(out, loaded, fsm)
        assert out[L.O_KNEE_CMD] == 3              # held back
    out[L.O_KNEE_CMD] = 1
    g.apply(out, unloaded, fsm)
    assert out[L.O_KNEE_CMD] == 1 and g.share_pm[1] <= G.SHARE_MAX_PM
    out[L.O_KNEE_CMD] = 1
    g.apply(out, loaded, fsm)                      # once released it stays released this state
    assert out[L.O_KNEE_CMD] == 1 and g.expired == 0


def test_a_lifted_foot_is_unloaded_evidence():
    g = _gate()
    fsm = FakeFsm(F.FIRST_STEP, F.LEFT)
    out = array("i", [0] * L.N_OUT)
    out[L.O_KNEE_CMD] = 2                          # left unlocked
    g.apply(out, _meas(-15000, 10000, 0, 0, -20000), fsm)   # the left carries the weight
    assert out[L.O_KNEE_CMD] == 3
    out[L.O_KNEE_CMD] = 2
    g.apply(out, _meas(15000, 0), fsm)             # straight left leg flexed 15 deg: heel up
    assert g.lift_mm[0] >= G.LIFT_MM and out[L.O_KNEE_CMD] == 2


def test_first_step_unlock_waits_for_the_foot_to_lift_and_never_trips():
    # out of standing the feet are side by side: no lever evidence, both legs carry the pilot.
    # The first step's unlock needs a lifted foot; without one the knee stays locked (the plan's
    # lock at peak flexion ends the wait), with no trip.
    g = _gate()
    fsm = FakeFsm(F.FIRST_STEP, F.LEFT)
    out = array("i", [0] * L.N_OUT)
    lt, ls, foot = g.thigh_mm, g.shank_mm, g.foot_mm
    for ms in range(3 * G.WAIT_MAX_MS):
        hip = ms * 20                              # the straight swing leg flexes 0 -> 6 deg
        lift = _lowest_z(0.0, 0, lt, ls, foot) - _lowest_z(hip / 1000, 0, lt, ls, foot)
        out[L.O_KNEE_CMD] = 2                      # the FSM: left unlocked
        g.apply(out, _meas(hip, 0), fsm)
        if lift < G.LIFT_MM - 1:                   # the independent geometry: heel still down
            assert out[L.O_KNEE_CMD] == 3, (ms, lift)
    assert g.expired == 0 and g.timeouts == 0
    out[L.O_KNEE_CMD] = 2
    g.apply(out, _meas(15000, 0), fsm)             # flexed 15 deg: the heel is up
    assert out[L.O_KNEE_CMD] == 2
    out[L.O_KNEE_CMD] = 2
    g.apply(out, _meas(0, 0), fsm)                 # released once: stays released this state
    assert out[L.O_KNEE_CMD] == 2


def test_legs_unloaded_is_positive_evidence_only():
    # the walk-on from static split stance waits for it (fsm.START_WAIT_MS): a foot in the air,
    # or the lever rule's share at most START_SHARE_PM; a loaded or inconclusive leg is not set
    g = _gate()
    over_front = _both_down(g, 5.0, 15000)          # both feet down, trunk over the front foot
    bits = g.legs_unloaded(over_front, None)
    assert g.share_pm[1] <= G.START_SHARE_PM and bits == 2, (g.share_pm[0], g.share_pm[1], bits)
    over_back = _both_down(g, 20.0, -25000)         # trunk far back over the back (right) foot
    bits = g.legs_unloaded(over_back, None)
    assert g.share_pm[1] > G.START_SHARE_PM and not bits & 2
    # the front foot in the air: the back leg carries the pilot, whatever the lever rule says
    lt, ls, foot = g.thigh_mm, g.shank_mm, g.foot_mm
    front_up = _meas(30000, -10000, 0, 0, 15000)
    bits = g.legs_unloaded(front_up, None)
    zf = _lowest_z(15.0, 0, lt, ls, foot)
    zb = _lowest_z(-25.0, 0, lt, ls, foot)
    assert g.share_pm[1] <= G.START_SHARE_PM       # the lever rule alone would say "unloaded"
    assert zf - zb >= G.LIFT_MM and g.lift_mm[1] <= -G.LIFT_MM and not bits & 2, (zf, zb, bits)
    hanging = _meas(-5000, -5000, 0, 40000)         # right knee flexed 40 deg: foot in the air
    bits = g.legs_unloaded(hanging, None)
    assert g.lift_mm[1] >= G.LIFT_MM and bits == 2


def test_swing_unlock_on_a_leg_that_keeps_the_weight_trips_after_the_wait():
    g = _gate()
    fsm = FakeFsm(F.SINGLE_STANCE, F.LEFT)         # left = swing, but it carries the weight
    out = array("i", [0] * L.N_OUT)
    # left = back leg, the trunk far back over it: it carries the weight
    heavy = _meas(-25000, 10000, 0, 0, -20000)
    g.evaluate(heavy)
    assert g.share_pm[0] >= G.SWING_LOADED_PM
    for ms in range(G.WAIT_MAX_MS + 5):
        out[L.O_KNEE_CMD] = 2
        g.apply(out, heavy, fsm)
        assert out[L.O_KNEE_CMD] == 3
        assert (g.expired != 0) == (ms >= G.WAIT_MAX_MS - 1)
    assert g.timeouts == 1


def test_inconclusive_evidence_does_not_hold_the_unlock():
    g = _gate()
    fsm = FakeFsm(F.SINGLE_STANCE, F.RIGHT)
    out = array("i", [0] * L.N_OUT)
    # both feet down (equal lowest points, found with the independent geometry), the trunk
    # upright: the lever rule gives the back leg about half the weight, neither way
    lt, ls, foot = g.thigh_mm, g.shank_mm, g.foot_mm
    front = _lowest_z(20.0, 0, lt, ls, foot)
    back = min(range(0, 40000, 100), key=lambda b: abs(_lowest_z(-b / 1000, 0, lt, ls, foot) - front))
    m = _meas(20000, -back)
    g.evaluate(m)
    assert abs(g.lift_mm[1]) < G.LIFT_MM and G.SHARE_MAX_PM < g.share_pm[1] < G.LOADED_PM
    out[L.O_KNEE_CMD] = 1
    g.apply(out, m, fsm)
    assert out[L.O_KNEE_CMD] == 1 and g.expired == 0 and g.held_ms == 0


def test_double_stance_front_unlock_skipped_when_loaded_and_sitting_down_untouched():
    g = _gate()
    fsm = FakeFsm(F.DOUBLE_STANCE, F.LEFT)         # left = front leg
    out = array("i", [0] * L.N_OUT)
    out[L.O_KNEE_CMD] = 2
    g.apply(out, _both_down(g, 20.0, 15000), fsm)
    assert out[L.O_KNEE_CMD] == 2                  # off by default (docs/fsm.md)
    g.gate_double = 1
    front_loaded = _both_down(g, 20.0, 15000)      # trunk over the front foot
    g.evaluate(front_loaded)
    assert g.share_pm[0] > G.SHARE_MAX_PM and abs(g.lift_mm[0]) < G.LIFT_MM
    out[L.O_KNEE_CMD] = 2
    g.apply(out, front_loaded, fsm)
    assert out[L.O_KNEE_CMD] == 3 and g.skips == 1
    out[L.O_KNEE_CMD] = 2
    g.apply(out, _both_down(g, 20.0, -15000), fsm)   # even if it looks light later
    assert out[L.O_KNEE_CMD] == 3
    fsm.state = F.SITTING_DOWN
    out[L.O_KNEE_CMD] = 0
    g.apply(out, front_loaded, fsm)
    assert out[L.O_KNEE_CMD] == 0


def test_apply_allocates_nothing():
    g = _gate()
    fsm = FakeFsm(F.SINGLE_STANCE, F.RIGHT)
    out = array("i", [0] * L.N_OUT)
    m = _meas(20000, -20000)
    g.apply(out, m, fsm)
    heap_lock()
    try:
        for _ in range(300):
            out[L.O_KNEE_CMD] = 1
            g.apply(out, m, fsm)
    finally:
        heap_unlock()
