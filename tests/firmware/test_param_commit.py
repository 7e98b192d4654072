# The parameter-set commit point (issue 11; docs/fsm.md "When a new parameter set takes
# effect"): an accepted set changes nothing until the FSM's commit point, then everything
# derived from it switches in one tick.  Runs under CPython and both MicroPython ports, on the
# loopback plant of test_supervisor (hips follow the reference, knees follow in 150 ms).
from firmware import params as P
from firmware.compat import heap_lock, heap_unlock
from firmware.control import fsm as F
from firmware.control import loop as L

from test_supervisor import make_loop, press, run_n, run_until, stand_up


def _with(lp, **changes):
    v = list(lp.values)
    for name, value in changes.items():
        pid = P.by_name(name)
        v[pid] = P.from_value(pid, value)
    return v


def test_push_mid_first_step_runs_only_from_static_split_stance():
    # The fall, in memory: 40/15 pushed in standing runs at once (the standing set point
    # is unchanged); 20/0 pushed 50 ms into the first step must not touch that step.
    lp, hw = make_loop()
    stand_up(lp, hw)
    assert lp.stage_params(_with(lp, max_hip_flexion_deg=40, first_step_flexion_extra_deg=15)) == []
    run_n(lp, 1)
    assert lp.running_seq == lp.staged_seq == 1 and lp.staged() == 0
    high = lp.fsm.plan
    assert high.walk_hi_mdeg == 55000
    hw.push(L.EV_FWD_PRESS)
    assert run_until(lp, hw, F.FIRST_STEP, 1000)
    run_n(lp, 50)
    hw.push(L.EV_FWD_RELEASE)
    assert lp.stage_params(_with(lp, max_hip_flexion_deg=20, first_step_flexion_extra_deg=0)) == []
    assert lp.staged() == 1 and lp.staged_seq == 2 and lp.running_seq == 1
    assert lp.commit_states & (1 << F.STATIC_SPLIT_STANCE)
    peak = 0
    while lp.fsm.state == F.FIRST_STEP:
        lp.tick()
        lp.background()
        # the whole step runs the set it started with: trajectory, envelope, seq
        assert lp.fsm.plan is high and lp.running_seq == 1
        peak = max(peak, lp.out[L.O_REF_L + lp.fsm.swing])
        assert lp.sup.trips == 0
    assert peak > 50000                      # the step still climbed to its 55 deg
    assert lp.fsm.state == F.STATIC_SPLIT_STANCE
    lp.tick()                                # the first tick that starts in the commit point
    assert lp.running_seq == 2 and lp.fsm.plan.walk_hi_mdeg == 20000 + 0
    assert lp.fsm.plan.values[P.P_MAX_HIP_FLEXION_DEG] == 20000
    assert lp.staged() == 0 and lp.commit_states == 0 and lp.fsm.state != F.FAULT


def test_standing_set_point_waits_for_a_state_that_keeps_its_posture():
    lp, hw = make_loop()
    stand_up(lp, hw)
    ref0 = lp.out[L.O_REF_L]
    assert lp.stage_params(_with(lp, standing_angle_deg=3)) == []
    assert not lp.commit_states & (1 << F.STANDING)
    assert lp.commit_states & (1 << F.STATIC_SPLIT_STANCE)
    run_n(lp, 500)
    assert lp.running_seq == 0 and lp.out[L.O_REF_L] == ref0   # nothing moved in standing
    hw.push(L.EV_FWD_PRESS)
    assert run_until(lp, hw, F.FIRST_STEP, 1000)
    hw.push(L.EV_FWD_RELEASE)
    assert lp.running_seq == 0
    assert run_until(lp, hw, F.STATIC_SPLIT_STANCE, 5000)
    run_n(lp, 1)
    assert lp.running_seq == 1


def test_seated_set_point_blends_and_refuses_buttons_meanwhile():
    lp, hw = make_loop()
    run_n(lp, 300)
    old = lp.out[L.O_REF_L]
    assert old == 90000
    assert lp.stage_params(_with(lp, seated_angle_deg=100)) == []
    lp.tick()
    lp.background()
    assert lp.running_seq == 1
    # 10 deg at BLEND_MS_PER_DEG: the reference travels, never steps
    T = 10 * L.BLEND_MS_PER_DEG
    prev = lp.out[L.O_REF_L]
    hw.push(L.EV_FWD_PRESS)
    steps = []
    for _ in range(T + 5):
        lp.tick()
        lp.background()
        r = lp.out[L.O_REF_L]
        steps.append(r - prev)
        prev = r
    hw.push(L.EV_FWD_RELEASE)
    run_n(lp, 2)
    assert lp.fsm.state == F.SEATED and lp.blend_refusals == 1
    assert lp.out[L.O_REF_L] == 100000 and lp.out[L.O_REF_R] == 100000
    assert min(steps) >= 0 and max(steps) <= 10000 * 3 // (2 * T) + 2   # smoothstep peak 1.5/T
    press(lp, hw, L.EV_FWD_PRESS, L.EV_FWD_RELEASE)
    assert run_until(lp, hw, F.BENT_FORWARD, 5000)


def test_refused_candidate_changes_nothing_and_commit_allocates_nothing():
    lp, hw = make_loop()
    stand_up(lp, hw)
    hw.push(L.EV_FWD_PRESS)
    assert run_until(lp, hw, F.FIRST_STEP, 1000)
    hw.push(L.EV_FWD_RELEASE)
    assert lp.stage_params(_with(lp, max_hip_flexion_deg=30)) == []
    seq, vals = lp.staged_seq, list(lp.values)
    bad = _with(lp, max_hip_flexion_deg=30)
    bad[P.P_MAX_HIP_FLEXION_DEG] = 45000
    assert lp.stage_params(bad) != []
    assert lp.staged_seq == seq and list(lp.values) == vals and lp.staged() == 1
    # the commit itself happens inside a heap-locked tick
    heap_lock()
    try:
        n = 0
        while lp.fsm.state != F.STATIC_SPLIT_STANCE and n < 5000:
            lp.tick()
            n += 1
        lp.tick()
    finally:
        heap_unlock()
    assert lp.running_seq == seq and lp.staged() == 0
