# Tests of firmware/control/fsm.py against the seed (Perry 2016): Section 4.3 (Figures 4.7/4.8
# as described in the text), Section 4.4 (static states), 4.5 (transition states), 4.6
# (walking states), Section 2.4 / 4.8 (knee clutch, 100-200 ms to change) and docs/fsm.md.
# Plain asserts, zero-argument tests: runs under pytest, MicroPython unix and WebAssembly ports.
from array import array

from firmware.compat import heap_lock, heap_unlock
from firmware.control import fsm as F
from firmware.control.fsm import (
    SEATED, SEATED_TO_BENT, BENT_FORWARD, BENT_TO_SEATED, STANDING_UP, STANDING, SITTING_DOWN,
    FIRST_STEP, STATIC_SPLIT_STANCE, SINGLE_STANCE, DOUBLE_STANCE, FEET_TOGETHER, FAULT,
    LEFT, RIGHT, GaitFSM,
)

SSS = STATIC_SPLIT_STANCE

# ---- a stand-in for gait.GaitPlan (only the fields the FSM reads) ------------------------------
# Step time 1.1 s with 20 % double stance (Table 4.2: 0.9-1.5 s, 5-20 %), time to maximum
# flexion 45 % (35-60 %), 150 ms knee-lock lead (the gait module advances lock times by it).
STEP_MS = 1100
DS_MS = 220
SS_MS = STEP_MS - DS_MS
LEAD_MS = 150
SS_LOCK_MS = SS_MS * 45 // 100 - LEAD_MS          # swing knee locks at peak hip flexion
FS_LOCK_MS = STEP_MS * 45 // 100 - LEAD_MS        # first step: same rule on its own duration
DS_LOCK_MS = 110                                   # front knee locks at the end of phase 1


class FakePlan:
    def __init__(self, scale=1):
        n = F.N_STATES
        # a start from static split stance lets the back knee go this long before the swing
        self.unlock_lead_ms = LEAD_MS
        self.duration_ms = array("i", [0] * n)
        self.knee_default = array("i", [1] * (2 * n))
        self.knee_unlock_ms = array("i", [-1] * (2 * n))
        self.knee_lock_ms = array("i", [-1] * (2 * n))
        self.setpoint = array("i", [0] * (2 * n))
        for i in range(2 * n):
            self.setpoint[i] = 1000 * i          # distinct per (state, role)
        d = self.duration_ms
        d[SEATED_TO_BENT] = 1000 * scale
        d[BENT_TO_SEATED] = 1000 * scale
        d[STANDING_UP] = 2000 * scale
        d[SITTING_DOWN] = 2000 * scale
        d[FIRST_STEP] = STEP_MS * scale
        d[SINGLE_STANCE] = SS_MS * scale
        d[DOUBLE_STANCE] = DS_MS * scale
        d[FEET_TOGETHER] = 1000 * scale
        # Sitting down: "The knees are unlocked to allow the knees to flex in this state."
        self.knee_default[SITTING_DOWN * 2] = 0
        self.knee_default[SITTING_DOWN * 2 + 1] = 0
        # First step / single stance: "The swing knee is unlocked at the beginning ... At the
        # peak hip flexion, the swing knee locks to flexion again".
        self.knee_unlock_ms[FIRST_STEP * 2] = 0
        self.knee_lock_ms[FIRST_STEP * 2] = FS_LOCK_MS * scale
        self.knee_unlock_ms[SINGLE_STANCE * 2] = 0
        self.knee_lock_ms[SINGLE_STANCE * 2] = SS_LOCK_MS * scale
        # Double stance: "The front leg knee is unlocked at the beginning of double stance ...
        # At the end of double stance phase 1, the front knee locks to flexion again."
        self.knee_unlock_ms[DOUBLE_STANCE * 2] = 0
        self.knee_lock_ms[DOUBLE_STANCE * 2] = DS_LOCK_MS * scale


class HostilePlan(FakePlan):
    """A broken plan that asks to unlock every knee in every state at entry."""

    def __init__(self):
        FakePlan.__init__(self)
        for k in range(2 * F.N_STATES):
            self.knee_default[k] = 0
            self.knee_unlock_ms[k] = 0
            self.knee_lock_ms[k] = -1


# ---- a knee clutch model: follows the command after a latency (Section 2.4: 100-200 ms) --------
class Clutch:
    def __init__(self, latency_ms):
        self.latency = latency_ms
        self.phys = bytearray(b"\x01\x01")    # 1 = physically locked
        self.target = bytearray(b"\x01\x01")
        self.timer = array("i", [0, 0])
        self.stuck = 0                        # bit leg: feedback reads "not locked" (sensor fault)
        self.jam = 0                          # bit leg: the clutch does not finish its move

    def update(self, cmd):
        self._leg(0, cmd[0])
        self._leg(1, cmd[1])

    def _leg(self, leg, c):
        if c != self.target[leg]:
            self.target[leg] = c              # a reversal restarts the move
            self.timer[leg] = self.latency
        if self.timer[leg] > 1 or (self.timer[leg] == 1 and not (self.jam >> leg) & 1):
            self.timer[leg] -= 1
            if self.timer[leg] == 0:
                self.phys[leg] = self.target[leg]

    def reported(self):
        # Like the stepper driver: "locked" only when at the lock position and not commanded away.
        m = (self.phys[0] & self.target[0]) | ((self.phys[1] & self.target[1]) << 1)
        return m & ~self.stuck & 3


class Rig:
    def __init__(self, plan=None, latency_ms=150):
        self.plan = plan if plan is not None else FakePlan()
        self.fsm = GaitFSM(self.plan)
        self.clutch = Clutch(latency_ms)
        self.ticks = 0

    def tick(self, fe, be, fh, fault):
        f = self.fsm
        f.set_knee_feedback(self.clutch.reported())
        f.step(fe, be, fh, fault)
        self.clutch.update(f.knee_cmd)
        self.ticks += 1

    def run(self, n, fh):
        for _ in range(n):
            self.tick(0, 0, fh, 0)

    def press_fwd(self):
        # In static split stance a forward press first lets the back knee go and starts the
        # swing unlock_lead_ms later (docs/fsm.md "Starting from static split stance"): hold
        # forward through that, as a pilot walking on does.
        start = self.fsm.state == SSS
        self.tick(1, 0, 1, 0)
        if start:
            for _ in range(self.plan.unlock_lead_ms + 2):
                if self.fsm.state != SSS:
                    break
                self.tick(0, 0, 1, 0)

    def press_back(self):
        self.tick(0, 1, 0, 0)

    def run_until(self, state, limit):
        for _ in range(limit):
            if self.fsm.state == state:
                return 1
            self.tick(0, 0, 0, 0)
        return self.fsm.state == state


# The pilot's scripted session: in each static state, dwell, then press (1 fwd, 2 back).
# seated -f-> bent -b-> seated -f-> bent -f-> standing -f-> (first step) split -f-> (one step)
# split -b-> (feet together) standing -b-> (sitting down) seated.
SESSION = b"\x01\x02\x01\x01\x01\x01\x02\x02"
DWELL_MS = 300


class Pilot:
    def __init__(self, presses):
        self.presses = presses
        self.i = 0

    def tick(self, rig):
        f = rig.fsm
        if self.i < len(self.presses) and F.is_static(f.state) and f.t_ms == DWELL_MS:
            p = self.presses[self.i]
            self.i += 1
            if p == 1:
                rig.tick(1, 0, 1, 0)
            else:
                rig.tick(0, 1, 0, 0)
        else:
            rig.tick(0, 0, 0, 0)

    def done(self):
        return self.i >= len(self.presses)


def record_session(rig):
    """Run SESSION; return [(state, swing, tick entered)] including the initial seated."""
    pilot = Pilot(SESSION)
    log = []
    for _ in range(40000):
        pilot.tick(rig)
        f = rig.fsm
        if f.changed:
            log.append((f.state, f.swing, rig.ticks))
        if pilot.done() and f.state == SEATED and f.t_ms > 10:
            break
    return log


# ---- tests ----------------------------------------------------------------------------------
def test_constants_and_names():
    assert (SEATED, SEATED_TO_BENT, BENT_FORWARD, BENT_TO_SEATED, STANDING_UP, STANDING) == (
        0, 1, 2, 3, 4, 5)
    assert (SITTING_DOWN, FIRST_STEP, SSS, SINGLE_STANCE, DOUBLE_STANCE, FEET_TOGETHER, FAULT) == (
        6, 7, 8, 9, 10, 11, 12)
    assert F.N_STATES == 13 and len(F.STATE_NAMES) == 13
    assert F.STATE_NAMES[SEATED_TO_BENT] == "seated_to_bent"
    assert F.STATE_NAMES[SSS] == "static_split_stance"
    assert F.STATE_NAMES[FAULT] == "fault"
    for n in F.STATE_NAMES:
        assert n == n.lower() and " " not in n
    assert (LEFT, RIGHT) == (0, 1)
    # Section 4.4: "static states ... (seated, bent forward, standing, and static split stance)";
    # all the others of Figure 4.8 are active (they track a trajectory).
    static = (SEATED, BENT_FORWARD, STANDING, SSS)
    for s in range(12):
        assert F.is_active(s) == (0 if s in static else 1), s
        assert F.is_static(s) == (1 if s in static else 0), s
    assert F.is_active(FAULT) == 0 and F.is_static(FAULT) == 0
    assert F.is_active(-1) == 0 and F.is_active(13) == 0


def test_full_session_visits_all_states_in_seed_order():
    rig = Rig()
    log = record_session(rig)
    states = [e[0] for e in log]
    # Figure 4.7/4.8 as described in Sections 4.3-4.6 (first step -> static split stance, see
    # docs/fsm.md "Contradictions in the seed").
    assert states == [
        SEATED, SEATED_TO_BENT, BENT_FORWARD, BENT_TO_SEATED, SEATED, SEATED_TO_BENT,
        BENT_FORWARD, STANDING_UP, STANDING, FIRST_STEP, SSS, SINGLE_STANCE, DOUBLE_STANCE, SSS,
        FEET_TOGETHER, STANDING, SITTING_DOWN, SEATED,
    ], states
    assert len(set(states)) == 12
    # Each active state runs exactly its trajectory: entry tick to entry tick = duration.
    for k in range(len(log) - 1):
        s = log[k][0]
        if F.is_active(s):
            assert log[k + 1][2] - log[k][2] == rig.plan.duration_ms[s], (s, log[k], log[k + 1])
        elif s == SSS and log[k + 1][0] == SINGLE_STANCE:
            # walking on from static split stance: the back knee's unlock lead first
            assert log[k + 1][2] - log[k][2] == DWELL_MS + 1 + LEAD_MS
        else:
            assert log[k + 1][2] - log[k][2] == DWELL_MS + 1
    f = rig.fsm
    assert f.transitions == len(log) - 1
    assert f.steps == 2      # the first step and one single stance
    assert f.fault_reason == F.FAULT_NONE and f.refused == 0 and f.knee_overrides == 0


def test_first_step_swings_left_and_swing_alternates():
    rig = Rig()
    log = record_session(rig)
    sw = {}
    for s, swing, _ in log:
        sw.setdefault(s, []).append(swing)
    # "the first step state always has the left leg be the swing leg to start"
    assert sw[FIRST_STEP] == [LEFT]
    # "The swing and stance trajectories flip upon entering static split stance": after the left
    # first step the right leg (now behind) swings; after its step the left leg swings next.
    assert sw[SSS] == [RIGHT, LEFT]
    assert sw[SINGLE_STANCE] == [RIGHT]
    # "The swing leg during double stance describes the leg that was just in swing"
    assert sw[DOUBLE_STANCE] == [RIGHT]
    # Feet together runs with the split-stance roles (swing = back leg blends forward, Table 4.4).
    assert sw[FEET_TOGETHER] == [LEFT]


def test_first_step_is_left_whatever_leg_is_behind():
    rig = Rig()
    walk_to_split_stance(rig)               # the left leg took the first step
    f = rig.fsm
    assert f.state == SSS and f.swing == RIGHT
    rig.run(DWELL_MS, 0)
    rig.press_back()                        # feet together with the right leg behind
    assert f.state == FEET_TOGETHER and f.swing == RIGHT
    assert rig.run_until(STANDING, 5000)
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    assert f.state == FIRST_STEP and f.swing == LEFT
    assert rig.run_until(SSS, 5000) and f.swing == RIGHT
    rig.run(DWELL_MS, 0)
    rig.press_fwd()                         # the right leg steps
    assert f.state == SINGLE_STANCE and f.swing == RIGHT
    assert rig.run_until(SSS, 5000) and f.swing == LEFT
    rig.run(DWELL_MS, 0)
    rig.press_back()
    assert rig.run_until(STANDING, 5000)
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    assert f.state == FIRST_STEP and f.swing == LEFT


def walk_to_split_stance(rig):
    pilot = Pilot(b"\x01\x01\x01")  # seated -> bent -> standing -> first step
    for _ in range(20000):
        pilot.tick(rig)
        if pilot.done() and rig.fsm.state == SSS:
            return
    assert 0, "did not reach static split stance"


def test_continuous_walking_while_forward_held():
    rig = Rig()
    walk_to_split_stance(rig)
    f = rig.fsm
    assert f.swing == RIGHT
    steps0 = f.steps
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    log = [(f.state, f.swing, rig.ticks)]
    # Hold forward for 3 full steps and a bit: "the finite state machine will immediately
    # transition into the next step if the pilot continuously provides a forward command".
    for _ in range(3 * STEP_MS + 100):
        rig.tick(0, 0, 1, 0)
        if f.changed:
            log.append((f.state, f.swing, rig.ticks))
    # Release: the step in progress finishes and the walker rests in static split stance.
    for _ in range(2 * STEP_MS):
        rig.tick(0, 0, 0, 0)
        if f.changed:
            log.append((f.state, f.swing, rig.ticks))
    got = [(s, w) for s, w, _ in log]
    assert got == [
        (SINGLE_STANCE, RIGHT), (DOUBLE_STANCE, RIGHT),
        (SINGLE_STANCE, LEFT), (DOUBLE_STANCE, LEFT),
        (SINGLE_STANCE, RIGHT), (DOUBLE_STANCE, RIGHT),
        (SINGLE_STANCE, LEFT), (DOUBLE_STANCE, LEFT),
        (SSS, RIGHT),
    ], got
    # No pause between steps: each step takes exactly single + double stance.
    for k in range(0, 8, 2):
        assert log[k + 2][2] - log[k][2] == SS_MS + DS_MS
    assert f.steps - steps0 == 4


def _walking_rig_with_feet():
    """A rig entering continuous walking whose FSM uses foot evidence (docs/fsm.md "Foot
    evidence at the step ends"); _feet() says which feet are up."""
    rig = Rig()
    walk_to_split_stance(rig)
    f = rig.fsm
    f.foot_evidence = 1
    rig.run(DWELL_MS, 0)
    f.foot_up = 1 << f.swing       # the pilot leans onto the front leg: the back foot is up
    rig.press_fwd()
    return rig, f


def _feet(f, t_state, lift_at_ms, down_at_ms):
    # bit leg = that foot is in the air: the back foot rises lift_at_ms after double stance
    # entry, the swing foot comes down down_at_ms after the end of single stance (-1: never)
    if f.state == DOUBLE_STANCE:
        back = 1 - f.swing
        return (1 << back) if lift_at_ms >= 0 and t_state >= lift_at_ms else 0
    if f.state == SINGLE_STANCE:
        late = t_state - f.plan.duration_ms[SINGLE_STANCE]
        up = down_at_ms < 0 or late < down_at_ms
        return (1 << f.swing) if up else 0
    if f.state == SSS:
        # resting: the back foot is up (a back foot that never lifts: never)
        return (1 << f.swing) if lift_at_ms >= 0 else 0
    return 0


def _walk_with_feet(lift_at_ms, down_at_ms, ticks):
    rig, f = _walking_rig_with_feet()
    log = [(f.state, f.swing, rig.ticks)]
    for _ in range(ticks):
        f.foot_up = _feet(f, f.t_ms + 1, lift_at_ms, down_at_ms)
        rig.tick(0, 0, 1, 0)
        if f.changed:
            log.append((f.state, f.swing, rig.ticks))
    return rig, f, log


def test_step_ends_wait_for_the_feet():
    # back foot up 60 ms before the end of double stance, swing foot down at once: the plan's
    # timing, unchanged
    rig, f, log = _walk_with_feet(DS_MS - 60, 0, 2 * STEP_MS + 50)
    for k in range(0, 4, 2):
        assert log[k + 2][2] - log[k][2] == SS_MS + DS_MS, log
    assert f.lift_timeouts == 0 and f.contact_timeouts == 0
    # the back foot lifts 80 ms late: single stance starts 80 ms late, swing leg flipped
    rig, f, log = _walk_with_feet(DS_MS + 80, 0, 2 * STEP_MS + 300)
    assert [s for s, _, _ in log[:4]] == [SINGLE_STANCE, DOUBLE_STANCE, SINGLE_STANCE,
                                           DOUBLE_STANCE], log
    assert log[2][2] - log[1][2] == DS_MS + 80
    assert log[2][1] != log[1][1]
    # the swing foot comes down 100 ms late: heel strike 100 ms late
    rig, f, log = _walk_with_feet(DS_MS - 60, 100, STEP_MS + 200)
    assert log[1][0] == DOUBLE_STANCE and log[1][2] - log[0][2] == SS_MS + 100, log
    assert f.contact_timeouts == 0


def test_no_lift_ends_the_walk_in_static_split_stance_with_knees_locked():
    rig, f, log = _walk_with_feet(-1, 0, 2 * STEP_MS)
    # single stance, double stance, then LIFT_WAIT_MS of waiting with both knees locked, then
    # static split stance instead of the next single stance
    assert [s for s, _, _ in log] == [SINGLE_STANCE, DOUBLE_STANCE, SSS], log
    assert log[2][2] - log[1][2] == DS_MS + F.LIFT_WAIT_MS
    assert f.lift_timeouts == 1
    assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
    # a swing foot that never comes down: heel strike after CONTACT_WAIT_MS anyway
    rig, f, log = _walk_with_feet(DS_MS - 60, -1, STEP_MS)
    assert log[1][0] == DOUBLE_STANCE and log[1][2] - log[0][2] == SS_MS + F.CONTACT_WAIT_MS
    assert f.contact_timeouts == 1


def test_knees_stay_locked_while_a_step_end_waits():
    rig, f = _walking_rig_with_feet()
    seen = 0
    for _ in range(2 * STEP_MS):
        f.foot_up = _feet(f, f.t_ms + 1, -1, 0)
        rig.tick(0, 0, 1, 0)
        if f.state == DOUBLE_STANCE and f.t_ms >= DS_MS:
            seen += 1
            assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
    assert seen >= F.LIFT_WAIT_MS - 2


def _pressed_in_split_stance():
    """A rig that has just pressed forward in static split stance (the back knee goes first)."""
    rig = Rig()
    walk_to_split_stance(rig)
    rig.run(DWELL_MS, 0)
    rig.tick(1, 0, 1, 0)
    return rig, rig.fsm


def test_walking_on_from_static_split_stance_lets_the_back_knee_go_first():
    # docs/fsm.md "Starting from static split stance" (issue 14)
    rig, f = _pressed_in_split_stance()
    back = f.swing
    assert f.state == SSS and f.releasing == 1
    assert f.knee_cmd[back] == 0 and f.knee_cmd[1 - back] == 1
    for i in range(LEAD_MS - 1):
        rig.tick(0, 1 if i == 10 else 0, 0, 0)  # a backward press meanwhile: the step goes on
        assert f.state == SSS and f.knee_cmd[back] == 0 and f.knee_cmd[1 - back] == 1
    rig.tick(0, 0, 0, 0)
    assert f.state == SINGLE_STANCE and f.swing == back and f.releasing == 0
    assert f.knee_cmd[back] == 0 and f.knee_cmd[1 - back] == 1
    # a walk the supervisor refuses meanwhile (low battery): it does not start, the knee locks
    rig, f = _pressed_in_split_stance()
    rig.run(30, 0)
    refused = f.refused
    f.cancel_release()
    assert f.releasing == 0 and f.refused == refused + 1
    assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
    rig.run(2 * LEAD_MS, 0)
    assert f.state == SSS and f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
    # a fault while the back knee is being let go: FAULT, both knees locked
    rig, f = _pressed_in_split_stance()
    rig.run(20, 0)
    rig.tick(0, 0, 0, 1)
    assert f.state == FAULT and f.releasing == 0
    assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1


def _start_waiting_in_split_stance():
    # foot evidence on, the back foot down: a forward press in static split stance waits
    rig = Rig()
    walk_to_split_stance(rig)
    f = rig.fsm
    f.foot_evidence = 1
    rig.run(DWELL_MS, 0)
    f.foot_up = 0
    rig.tick(1, 0, 1, 0)
    return rig, f


def test_walking_on_from_static_split_stance_waits_for_the_back_foot():
    # docs/fsm.md "Starting from static split stance": the back knee is let go only once the
    # back foot is seen off the floor, START_WAIT_MS at most
    rig, f = _start_waiting_in_split_stance()
    back = f.swing
    assert f.state == SSS and f.starting and not f.releasing
    assert f.commit_ok(f.plan) == 0               # a knee wait: no parameter commit
    for _ in range(300):
        rig.tick(0, 0, 1, 0)
        assert f.state == SSS and f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
    f.foot_up = 1 << back                      # the pilot has leaned onto the front leg
    rig.tick(0, 0, 1, 0)
    assert f.releasing and not f.starting and f.knee_cmd[back] == 0
    rig.run(LEAD_MS + 1, 1)
    assert f.state == SINGLE_STANCE and f.swing == back
    # the back foot stays down: no start, counted, both knees locked
    rig, f = _start_waiting_in_split_stance()
    refused = f.refused
    rig.run(F.START_WAIT_MS + 5, 1)
    assert f.state == SSS and not f.starting and not f.releasing
    assert f.start_timeouts == 1 and f.refused == refused + 1
    assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
    # the front foot being up says nothing about the back leg
    rig, f = _start_waiting_in_split_stance()
    f.foot_up = 1 << (1 - f.swing)
    rig.run(F.START_WAIT_MS + 5, 1)
    assert f.state == SSS and f.start_timeouts == 1
    # backward while waiting: nothing moved yet, feet together as from a resting split stance
    rig, f = _start_waiting_in_split_stance()
    rig.run(50, 0)
    rig.tick(0, 1, 0, 0)
    assert f.state == FEET_TOGETHER and not f.starting
    # the supervisor refuses the walk meanwhile: the wait ends, nothing starts
    rig, f = _start_waiting_in_split_stance()
    rig.run(50, 0)
    f.cancel_release()
    assert not f.starting
    f.foot_up = 1 << f.swing
    rig.run(2 * LEAD_MS, 0)
    assert f.state == SSS and f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1


def test_backward_while_walking_stops_at_split_stance_only():
    rig = Rig()
    walk_to_split_stance(rig)
    f = rig.fsm
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    rig.run(100, 1)
    # Backward mid-swing: never aborts the swing (the state is unchanged) ...
    rig.tick(0, 1, 1, 0)
    assert f.state == SINGLE_STANCE and f.stop_request == 1
    for _ in range(SS_MS):
        rig.tick(0, 1, 1, 0)   # even repeated presses
        assert f.state in (SINGLE_STANCE, DOUBLE_STANCE)
    # ... but walking stops at the end of this step although forward is still held,
    for _ in range(DS_MS + 10):
        if f.state == SSS:
            break
        rig.tick(0, 0, 1, 0)
    assert f.state == SSS and f.stop_request == 0
    # and the remembered press does not start feet together by itself.
    rig.run(2000, 1)
    assert f.state == SSS


def test_buttons_ignored_in_transition_states():
    rig = Rig()
    f = rig.fsm
    rig.press_fwd()
    assert f.state == SEATED_TO_BENT
    rig.press_back()                    # no abort, not remembered
    rig.press_fwd()
    assert rig.run_until(BENT_FORWARD, 2000)
    rig.run(2000, 0)
    assert f.state == BENT_FORWARD
    rig.press_fwd()
    assert f.state == STANDING_UP
    rig.run(500, 0)
    rig.press_back()                    # backward while standing up: ignored
    rig.press_fwd()                     # forward too (no first step queued)
    assert rig.run_until(STANDING, 3000)
    rig.run(3000, 0)
    assert f.state == STANDING


def test_both_buttons_at_once_are_ignored():
    rig = Rig()
    rig.tick(1, 1, 1, 0)
    rig.run(10, 0)
    assert rig.fsm.state == SEATED and rig.fsm.transitions == 0


def expected_knees(state, swing, t, releasing=0):
    """(cmd LEFT, cmd RIGHT) from the seed's knee schedule (Sections 4.4-4.6) + FakePlan times."""
    sw = 1
    st = 1
    if state == SSS and releasing:
        sw = 0                                   # walking on: the back knee goes first (issue 14)
    elif state == SITTING_DOWN:
        sw = st = 0                              # "The knees are unlocked"
    elif state == FIRST_STEP:
        sw = 0 if t < FS_LOCK_MS else 1          # unlocked at start, locks at peak flexion
    elif state == SINGLE_STANCE:
        sw = 0 if t < SS_LOCK_MS else 1
    elif state == DOUBLE_STANCE:
        sw = 0 if t < DS_LOCK_MS else 1          # front knee; "The back knee is always locked"
    # everything else: "The knees are locked in this state"; standing up "locked to flexion".
    return (sw, st) if swing == LEFT else (st, sw)


def test_knee_schedule_per_state():
    rig = Rig()
    pilot = Pilot(SESSION + b"\x01\x03")
    f = rig.fsm
    seen = set()
    for _ in range(40000):
        pilot.tick(rig)
        exp = expected_knees(f.state, f.swing, f.t_ms, f.releasing)
        assert (f.knee_cmd[0], f.knee_cmd[1]) == exp, (F.STATE_NAMES[f.state], f.swing, f.t_ms)
        seen.add(f.state)
        if pilot.done() and f.state == SEATED and f.t_ms > 10:
            break
    assert len(seen) == 12


def test_hostile_plan_cannot_unlock_a_loaded_knee():
    rig = Rig(HostilePlan())
    pilot = Pilot(SESSION)
    f = rig.fsm
    for _ in range(40000):
        pilot.tick(rig)
        s = f.state
        loaded = LOADED_CMD[s]
        if f.releasing:
            loaded &= 2      # walking on from static split stance: the back knee goes first
        if loaded & 1:
            assert f.knee_cmd[f.swing] == 1, (F.STATE_NAMES[s], f.t_ms)
        if loaded & 2:
            assert f.knee_cmd[1 - f.swing] == 1, (F.STATE_NAMES[s], f.t_ms)
        if pilot.done() and s == SEATED and f.t_ms > 10:
            break
    assert pilot.done()
    assert f.knee_overrides > 0


# Knees the seed keeps locked, per state, as role masks (bit 0 swing / front, bit 1 stance /
# back): every state except sitting down, and except the swing knee in first step and single
# stance and the front knee in double stance.  FAULT: both.
LOADED_CMD = (3, 3, 3, 3, 3, 3, 0, 2, 3, 2, 2, 3, 3)
# Knees that physically carry the pilot's weight (must be physically locked every tick):
# not the seated group (the chair carries), not sitting down (deliberately unlocked), not FAULT
# (a fault may hit mid-swing; the FSM then commands a lock and waits before landing).
LOADED_PHYS = (0, 0, 0, 0, 3, 3, 0, 2, 3, 2, 2, 3, 0)


class Lcg:
    # ZX81 generator: x <- (75x + 74) mod 65537; products stay far below 2**30.
    def __init__(self, seed):
        self.x = seed % 65537

    def next(self):
        self.x = (self.x * 75 + 74) % 65537
        return self.x


def random_session(seed, ticks, visited):
    rig = Rig(latency_ms=100 + (seed * 37) % 101)   # 100..200 ms clutch
    f = rig.fsm
    plan = rig.plan
    rnd = Lcg(seed)
    held = 0
    fault = 0
    for _ in range(ticks):
        r = rnd.next()
        fe = 1 if r < 400 else 0                     # ~1 press per 160 ms each
        be = 1 if 400 <= r < 700 else 0
        if fe:
            held = 1
        elif r > 64000:
            held = 0
        if fault:
            if r < 500:
                fault = 0
        elif 30000 <= r < 30010:
            fault = 1
        if 40000 <= r < 40040:
            rig.clutch.stuck = r & 3                 # feedback drop-outs (false "not locked")
        elif 41000 <= r < 41400:
            rig.clutch.stuck = 0
        if 42000 <= r < 42030:
            rig.clutch.jam = (r >> 2) & 3            # a jammed clutch (physically slow / stuck)
        elif 43000 <= r < 43300:
            rig.clutch.jam = 0
        if f.state == FAULT and not fault and 50000 <= r < 50500:
            f.reset_fault()
        s0 = f.state
        t0 = f.t_ms
        rig.tick(fe, be, held, fault)
        s = f.state
        visited[s] = 1
        if s != s0 and s0 != FAULT and s != FAULT and F.is_active(s0):
            # No trajectory is ever cut short by a button.
            assert t0 + 1 >= plan.duration_ms[s0], (seed, s0, t0)
        if s == FIRST_STEP:
            assert f.swing == LEFT
        m = LOADED_CMD[s]
        p = LOADED_PHYS[s]
        if f.releasing:
            # walking on from static split stance: the back leg rests unloaded and its knee is
            # let go before the swing (docs/fsm.md "Starting from static split stance")
            m &= 2
            p &= 2
        if m & 1:
            assert f.knee_cmd[f.swing] == 1, (seed, F.STATE_NAMES[s], f.t_ms)
        if m & 2:
            assert f.knee_cmd[1 - f.swing] == 1, (seed, F.STATE_NAMES[s], f.t_ms)
        if s == DOUBLE_STANCE and f.changed:
            p = 3     # heel strike: the front knee is locked when the heel lands
        if p & 1:
            assert rig.clutch.phys[f.swing] == 1, (seed, F.STATE_NAMES[s], f.t_ms)
        if p & 2:
            assert rig.clutch.phys[1 - f.swing] == 1, (seed, F.STATE_NAMES[s], f.t_ms)
    return rig


def test_no_loaded_knee_ever_unlocked_random_sequences():
    visited = bytearray(F.N_STATES)
    for seed in (1, 2, 3, 4, 5, 6):
        random_session(seed, 25000, visited)
    assert sum(visited) == F.N_STATES, list(visited)


def drive_to(state, late):
    """A rig in `state`; for active states, 1/4 (late=0) or 3/4 (late=1) through it."""
    rig = Rig()
    pilot = Pilot(SESSION)
    f = rig.fsm
    for _ in range(40000):
        if f.state == state:
            if not F.is_active(state):
                if f.t_ms >= 50:
                    return rig
            else:
                d = rig.plan.duration_ms[state]
                if f.t_ms >= (3 * d // 4 if late else d // 4):
                    return rig
        pilot.tick(rig)
    assert 0, "never reached %s" % F.STATE_NAMES[state]


# Default landing after reset (docs/fsm.md, FAULT): (early, late) per state left for FAULT.
LANDING = {
    SEATED: (SEATED, SEATED),
    SEATED_TO_BENT: (SEATED, SEATED),
    BENT_FORWARD: (BENT_FORWARD, BENT_FORWARD),
    BENT_TO_SEATED: (SEATED, SEATED),
    STANDING_UP: (BENT_FORWARD, STANDING),
    STANDING: (STANDING, STANDING),
    SITTING_DOWN: (STANDING, SEATED),
    FIRST_STEP: (STANDING, SSS),
    SSS: (SSS, SSS),
    SINGLE_STANCE: (SSS, SSS),
    DOUBLE_STANCE: (SSS, SSS),
    FEET_TOGETHER: (SSS, STANDING),
}


def test_fault_from_every_state_and_reset():
    for s in range(12):
        for late in (0, 1):
            rig = drive_to(s, late)
            f = rig.fsm
            swing0 = f.swing
            tr = f.transitions
            rig.tick(1, 0, 1, 1)               # fault (a button in the same tick loses)
            assert f.state == FAULT and f.changed == 1 and f.prev_state == s
            assert f.fault_from == s and f.fault_reason == F.FAULT_INPUT
            assert f.transitions == tr + 1
            assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1     # both locked
            rig.tick(0, 0, 0, 1)
            assert f.changed == 0
            assert f.reset_fault() == 0        # fault input still set
            for _ in range(300):
                rig.tick(1, 1, 1, 0)           # buttons do nothing in FAULT
            assert f.state == FAULT
            assert f.reset_fault(SINGLE_STANCE) == 0   # not a static state
            assert f.reset_fault() == 1
            rig.tick(0, 0, 0, 0)
            exp = LANDING[s][late]
            assert f.state == exp, (F.STATE_NAMES[s], late, F.STATE_NAMES[f.state])
            assert f.changed == 1 and f.prev_state == FAULT and f.fault_reason == 0
            assert f.knee_cmd[0] == 1 and f.knee_cmd[1] == 1
            # the swing side flips when the swinging / front leg is taken to be in front
            flip = s == DOUBLE_STANCE or (late and s in (FIRST_STEP, SINGLE_STANCE))
            assert f.swing == (1 - swing0 if flip else swing0), (s, late)


def test_fault_in_fault_cancels_pending_reset_and_supervisor_target():
    rig = drive_to(STANDING, 0)
    f = rig.fsm
    rig.tick(0, 0, 0, 1)
    rig.tick(0, 0, 0, 0)
    assert f.reset_fault() == 1
    rig.tick(0, 0, 0, 1)                       # fault again before landing
    rig.run(5, 0)
    assert f.state == FAULT
    assert f.reset_fault(SSS) == 1             # the supervisor picks the posture
    rig.tick(0, 0, 0, 0)
    assert f.state == SSS


def test_reset_waits_for_knee_lock_confirmation():
    rig = drive_to(SINGLE_STANCE, 0)           # swing knee unlocked early in the swing
    f = rig.fsm
    leg = f.swing
    assert rig.clutch.phys[leg] == 0
    rig.tick(0, 0, 0, 1)
    rig.tick(0, 0, 0, 0)
    assert f.reset_fault() == 1
    rig.tick(0, 0, 0, 0)
    assert f.state == FAULT                    # clutch still moving: no landing yet
    assert rig.run_until(SSS, 250)
    assert rig.clutch.phys[0] == 1 and rig.clutch.phys[1] == 1


def test_swing_end_waits_for_knee_lock_then_times_out():
    rig = Rig()
    walk_to_split_stance(rig)
    f = rig.fsm
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    leg = f.swing
    rig.clutch.stuck = 1 << leg                # swing knee's lock never confirmed
    rig.run(SS_MS - 1, 0)
    assert f.state == SINGLE_STANCE and f.t_ms == SS_MS - 1 and f.waiting == 0
    rig.tick(0, 0, 0, 0)
    # Trajectory over, heel strike would load an unconfirmed knee: hold, keep commanding lock.
    assert f.state == SINGLE_STANCE and f.waiting == 1 and f.knee_cmd[leg] == 1
    rig.run(50, 0)
    rig.clutch.stuck = 0
    rig.tick(0, 0, 0, 0)
    assert f.state == DOUBLE_STANCE and f.waiting == 0
    # Now the same with a clutch that never confirms: FAULT after the timeout.
    assert rig.run_until(SSS, 1000)
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    rig.clutch.stuck = 3
    rig.run(SS_MS + F.KNEE_LOCK_TIMEOUT_MS - 1, 0)
    assert f.state == SINGLE_STANCE and f.waiting == 1
    rig.tick(0, 0, 0, 0)
    assert f.state == FAULT and f.fault_reason == F.FAULT_KNEE_TIMEOUT
    assert f.fault_from == SINGLE_STANCE
    assert f.reset_fault() == 1
    rig.run(100, 0)
    assert f.state == FAULT                    # still no confirmation: stays in FAULT
    rig.clutch.stuck = 0
    rig.tick(0, 0, 0, 0)
    assert f.state == SSS


def test_slow_clutch_delays_double_stance_exit():
    # Double stance is short (45-300 ms by Table 4.2) against a 100-200 ms clutch: the front
    # knee's re-lock may land after the trajectory ends; the FSM then waits for it.
    plan = FakePlan()
    plan.knee_lock_ms[DOUBLE_STANCE * 2] = 200
    rig = Rig(plan, latency_ms=150)
    walk_to_split_stance(rig)
    f = rig.fsm
    rig.run(DWELL_MS, 0)
    rig.press_fwd()
    assert rig.run_until(DOUBLE_STANCE, 2000)
    front = f.swing
    entered = rig.ticks
    assert rig.run_until(SSS, 1000)
    # lock commanded at 200 ms, confirmed 150 ms later -> exit at 350 instead of 220
    assert rig.ticks - entered == 200 + 150, rig.ticks - entered
    assert rig.clutch.phys[front] == 1


def test_button_refused_without_lock_confirmation():
    rig = Rig()
    f = rig.fsm
    rig.press_fwd()
    assert rig.run_until(BENT_FORWARD, 2000)
    rig.clutch.stuck = 2
    rig.run(10, 0)
    rig.press_fwd()                            # standing up would load an unconfirmed knee
    assert f.state == BENT_FORWARD and f.refused == 1
    rig.clutch.stuck = 0
    rig.run(2, 0)
    rig.press_fwd()
    assert f.state == STANDING_UP


def test_commit_point_per_state():
    # docs/fsm.md "When a new parameter set takes effect": never in an active state or FAULT
    # (the running set built that motion); always in the chair states (seated, bent forward:
    # the weight is on the chair, the loop blends a moved set point); in standing and static
    # split stance only when the new set keeps that state's set points.
    a = FakePlan()
    rig = Rig(a)
    f = rig.fsm
    same = FakePlan(2)
    moved = FakePlan(2)
    for s in (STANDING, SSS):
        moved.setpoint[s * 2] = a.setpoint[s * 2] + 1000
    for s in range(F.N_STATES):
        f.state = s
        if s in (SEATED, BENT_FORWARD):
            want_same, want_moved = 1, 1
        elif s in (STANDING, SSS):
            want_same, want_moved = 1, 0
        else:                                    # active states and FAULT
            want_same, want_moved = 0, 0
        assert f.commit_ok(same) == want_same, F.STATE_NAMES[s]
        assert f.commit_ok(moved) == want_moved, F.STATE_NAMES[s]
    f.state = SEATED
    chair = (1 << SEATED) | (1 << BENT_FORWARD)
    assert f.commit_states(same) == chair | (1 << STANDING) | (1 << SSS)
    assert f.commit_states(moved) == chair


def test_step_allocates_nothing():
    rig = Rig()
    pilot = Pilot(SESSION + b"\x01\x01\x01\x01")
    f = rig.fsm
    heap_lock()
    try:
        for _ in range(30000):
            pilot.tick(rig)
        # continuous walking and a fault too
        for _ in range(4000):
            rig.tick(0, 0, 1, 0)
        rig.tick(0, 0, 0, 1)
        rig.run(100, 0)
    finally:
        heap_unlock()
    assert f.state == FAULT and f.steps >= 3
    assert f.reset_fault() == 1
    heap_lock()
    try:
        rig.run(300, 0)
    finally:
        heap_unlock()
    assert F.is_static(f.state)
