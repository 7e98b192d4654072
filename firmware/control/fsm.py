# Gait finite state machine of the Phoenix (seed Section 4.3, Figures 4.7/4.8, Sections 4.4-4.6)
# and its knee-clutch schedule (Sections 2.4, 4.5, 4.6, 4.8).  Full transition table, knee
# schedule, lock-latency policy and the seed's contradictions: docs/fsm.md.
#
# step() runs in the 1 kHz tick: ints and preallocated buffers only, nothing is allocated.
# reset_fault(), fault_landing() and commit_states() are background calls; they only store
# small ints that the next step() acts on.  commit_ok() is the tick's question "may a staged
# parameter set take over now?"; the loop does the switch (control/loop.py _commit).
from firmware.compat import const

# --- states (exported: no leading underscore, other modules import them) -----------------------
SEATED = const(0)
SEATED_TO_BENT = const(1)
BENT_FORWARD = const(2)
BENT_TO_SEATED = const(3)
STANDING_UP = const(4)
STANDING = const(5)
SITTING_DOWN = const(6)
FIRST_STEP = const(7)
STATIC_SPLIT_STANCE = const(8)
SINGLE_STANCE = const(9)
DOUBLE_STANCE = const(10)
FEET_TOGETHER = const(11)
FAULT = const(12)
N_STATES = const(13)

STATE_NAMES = (
    "seated",
    "seated_to_bent",
    "bent_forward",
    "bent_to_seated",
    "standing_up",
    "standing",
    "sitting_down",
    "first_step",
    "static_split_stance",
    "single_stance",
    "double_stance",
    "feet_together",
    "fault",
)

LEFT = const(0)
RIGHT = const(1)

# Roles index the plan's per-state arrays: [s*2 + role].  In double stance the "swing" role is
# the front leg (the leg that just swung) and "stance" the back leg (seed Section 4.3,
# Locomotion States).
ROLE_SWING = const(0)
ROLE_STANCE = const(1)

# Why the FSM entered FAULT (.fault_reason).
FAULT_NONE = const(0)
FAULT_INPUT = const(1)          # step(..., fault != 0): the supervisor's fault bits
FAULT_KNEE_TIMEOUT = const(2)   # a knee the next state loads never confirmed locked

# Default time an end-of-trajectory transition waits for knee-lock confirmation before FAULT:
# 2.5x the seed's worst-case clutch delay ("This delay can be up to 200 ms", Section 4.8).
KNEE_LOCK_TIMEOUT_MS = const(500)

_T_MAX = const(0x20000000)   # t_ms saturates here (6.2 days): stays a small int on 32-bit ports

# Step ends wait for the feet (issue 14, docs/fsm.md "Foot evidence at the step ends"): the loop
# sets .foot_up (bit leg: that foot is in the air, from the knee gate's kinematics) when the end
# of a double or single stance is due.
LIFT_WAIT_MS = const(200)     # double stance -> single stance: the back foot must have lifted
CONTACT_WAIT_MS = const(150)  # single stance -> double stance: the swing foot should be down
START_WAIT_MS = const(1000)   # static split stance -> walking on: the back leg seen unloaded
_NO_STATE = const(255)

# Per-state tables, one byte per state (bytes index to an int: no allocation).
# 1 = active state (tracks a trajectory, seed: "red arrows"), 0 = static or FAULT.
_ACTIVE = b"\x00\x01\x00\x01\x01\x00\x01\x01\x00\x01\x01\x01\x00"
# 1 = static state (Table 4.3): seated, bent forward, standing, static split stance.
_STATIC = b"\x01\x00\x01\x00\x00\x01\x00\x00\x01\x00\x00\x00\x00"
# Role masks: bit 0 = swing-role knee, bit 1 = stance-role knee.
# _MUST_LOCK: knees the FSM keeps commanded locked whatever the plan says (the seed's "the
# knees are locked in this state" / "the stance knee is always locked" / "the back knee is
# always locked"); the plan may only move the others: both knees in sitting down, the swing knee
# in first step and single stance, the front (swing-role) knee in double stance.
_MUST_LOCK = b"\x03\x03\x03\x03\x03\x03\x00\x02\x03\x02\x02\x03\x03"
# _GUARD: knees that must be *confirmed* locked (set_knee_feedback) before the state is entered,
# because the state puts weight on them from its first tick.  Double stance needs both: its
# entry is heel strike on the swing leg ("both knees are locked", Section 4.6 Phase 1).
_GUARD = b"\x00\x00\x00\x00\x03\x03\x00\x02\x03\x02\x03\x03\x00"
# 1 = chair state (seated, bent forward): the pilot's weight is on the chair, so a moved set
# point may be blended there (commit_ok).
_CHAIR = b"\x01\x00\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00"
# Forward / backward button targets from each static state (Figure 4.7/4.8); 255 = none.
_FWD = b"\x01\xff\x04\xff\xff\x07\xff\xff\x09\xff\xff\xff\xff"
_BACK = b"\xff\xff\x03\xff\xff\x06\xff\xff\x0b\xff\xff\xff\xff"
# Trajectory-end targets of each active state; 255 = none.  Double stance may instead continue
# into single stance while forward is held (handled in step()).
_END = b"\xff\x02\xff\x00\x05\xff\x00\x08\xff\x0a\x08\x05\xff"
# Walking states: a backward press during them is remembered as a stop request.
_WALKING = b"\x00\x00\x00\x00\x00\x00\x00\x01\x00\x01\x01\x00\x00"


def is_active(s):
    """1 if state s tracks a trajectory (seed "action states", red arrows in Figure 4.8)."""
    if s < 0 or s >= N_STATES:
        return 0
    return _ACTIVE[s]


def is_static(s):
    """1 if state s is one of the four static states of Table 4.3 (a safe point)."""
    if s < 0 or s >= N_STATES:
        return 0
    return _STATIC[s]


class GaitFSM:
    def __init__(self, plan, knee_lock_timeout_ms=KNEE_LOCK_TIMEOUT_MS):
        self.plan = plan              # the running set's plan; replaced only by the loop's commit
        self.knee_lock_timeout_ms = knee_lock_timeout_ms
        self.state = SEATED           # power-up: the pilot dons the device seated (Section 4.4)
        self.prev_state = SEATED
        self.swing = LEFT
        self.t_ms = 0
        self.steps = 0                # swings begun: first step + every single stance
        self.transitions = 0
        self.changed = 1              # the first step() reports the seated state as entered
        self.waiting = 0              # 1 while a trajectory end waits for knee-lock confirmation
        self.refused = 0              # button presses refused by a knee guard (count)
        self.stop_request = 0         # backward pressed while walking: stop at static split stance
        self.knee_locked = 0          # bit leg = clutch reports locked (set_knee_feedback)
        self.knee_cmd = bytearray(2)  # per leg: 1 = lock, 0 = unlock
        self.knee_overrides = 0       # ticks the plan asked to unlock a must-lock knee (plan bug)
        # foot evidence for the step ends (LIFT_WAIT_MS): used once the loop sets foot_evidence
        # (a bare FSM, as in the FSM's own tests, keeps the plan's timing)
        self.foot_evidence = 0
        self.releasing = 0            # ms since a start from static split stance let go of the
        #                               back knee (0 = not starting)
        self.foot_up = 0
        self.starting = 0             # ms since a walk-on press in static split stance that
        #                               waits for the back leg to be seen unloaded (0 = not
        #                               waiting); foot_up then holds the loop's
        #                               knee_gate.legs_unloaded() bits
        self.start_timeouts = 0       # walk-on presses given up: the back leg kept the weight
        self.lift_timeouts = 0        # double stances that ended in static split stance: no lift
        self.contact_timeouts = 0     # single stances that ended with the swing foot still up
        self.fault_reason = FAULT_NONE
        self.fault_from = SEATED      # state that was left for FAULT
        self._fault_in = 0            # fault input of the last step()
        self._fault_late = 0          # 1 if the faulted trajectory was at least half done
        self._reset_to = _NO_STATE    # landing state requested by reset_fault()
        self._reset_flip = 0
        self._changed_next = 1        # makes the first step() report changed = 1
        self.knee_cmd[0] = 1
        self.knee_cmd[1] = 1
        # _knees() result cache: knee_cmd stays what it is while t_ms < _kc_until, in the same
        # state entry (_enter and the knee wait reset it) with the same plan object.
        self._kc_until = -1
        self._kc_plan = None

    # ---- background API ------------------------------------------------------------------
    def commit_ok(self, new):
        """1 if a staged parameter set (plan `new`) may replace the running one in this tick.

        The rule (docs/fsm.md "When a new parameter set takes effect"): never during a
        trajectory, a knee wait or FAULT - the running set built that motion and its checks; in
        the chair states (seated, bent forward) always, a moved set point is blended by the
        loop; in standing and static split stance only if the new set holds that state's set
        points exactly, because there the pilot stands on both feet in the posture the old set
        put him in and a moved hip reference would push against the closed chain.  Tick-safe."""
        s = self.state
        if not _STATIC[s] or self.starting or self.releasing:
            return 0            # (a walk-on from static split stance is under way: a knee wait)
        if _CHAIR[s]:
            return 1
        k = s * 2
        sp = self.plan.setpoint
        nsp = new.setpoint
        if sp[k] != nsp[k] or sp[k + 1] != nsp[k + 1]:
            return 0
        return 1

    def commit_states(self, new):
        """Background: bit s set for every static state s that is a commit point for `new`."""
        m = 0
        sp = self.plan.setpoint
        for s in range(N_STATES):
            if not _STATIC[s]:
                continue
            k = s * 2
            if _CHAIR[s] or (sp[k] == new.setpoint[k] and sp[k + 1] == new.setpoint[k + 1]):
                m |= 1 << s
        return m

    def set_knee_feedback(self, mask):
        """Clutch feedback: bit LEFT / RIGHT set when that knee reports locked."""
        self.knee_locked = mask & 3

    def fault_landing(self):
        """(state, flip) the default reset lands in, from the posture when the fault hit.

        flip = 1 when the swing side flips, i.e. the swinging leg is taken to be in front.
        A heuristic on the faulted trajectory's progress: the supervisor may pass a state it
        derived from the measured posture to reset_fault() instead.
        """
        s = self.fault_from
        late = self._fault_late
        if s == SEATED_TO_BENT or s == BENT_TO_SEATED:
            return SEATED, 0
        if s == STANDING_UP:
            return (STANDING, 0) if late else (BENT_FORWARD, 0)
        if s == SITTING_DOWN:
            return (SEATED, 0) if late else (STANDING, 0)
        if s == FIRST_STEP:
            return (STATIC_SPLIT_STANCE, 1) if late else (STANDING, 0)
        if s == SINGLE_STANCE:
            return STATIC_SPLIT_STANCE, late
        if s == DOUBLE_STANCE:
            return STATIC_SPLIT_STANCE, 1
        if s == FEET_TOGETHER:
            return (STANDING, 0) if late else (STATIC_SPLIT_STANCE, 0)
        if _STATIC[s]:
            return s, 0
        return STANDING, 0

    def reset_fault(self, target=-1):
        """Request leaving FAULT; a later step() lands in a static state.

        The landing happens on the first step() with the fault input clear and the landing
        state's loaded knees confirmed locked; a fault input before that cancels the request.

        target: a static state chosen by the supervisor, or -1 for fault_landing().
        Returns 1 if the request was accepted, 0 if not in FAULT, the fault input is still
        set, or target is not a static state.
        """
        if self.state != FAULT or self._fault_in:
            return 0
        s, flip = self.fault_landing()
        if target >= 0:
            if not is_static(target):
                return 0
            if target != s:
                flip = 0
            s = target
        self._reset_flip = flip
        self._reset_to = s
        return 1

    # ---- tick ----------------------------------------------------------------------------
    def _enter(self, s, swing):
        # All state entries go through here: bookkeeping, the safe-point plan swap, knees.
        self.prev_state = self.state
        self.state = s
        self.swing = swing
        self.t_ms = 0
        self.changed = 1
        self.transitions += 1
        self.waiting = 0
        self._kc_until = -1
        self.releasing = 0
        self.starting = 0
        if s == FIRST_STEP or s == SINGLE_STANCE:
            self.steps += 1
        if s == STATIC_SPLIT_STANCE or s == FAULT:
            self.stop_request = 0

    def cancel_release(self):
        """A start from static split stance that must not go on (the supervisor refuses the
        walk meanwhile): stay in static split stance, the back knee commanded locked again."""
        if self.starting:
            self.starting = 0
            self.refused += 1
        if self.releasing:
            self.releasing = 0
            self.refused += 1
            self._kc_until = -1
            self._knees()

    def _guard_ok(self, s, swing):
        # The knees state s loads from its first tick are confirmed locked.
        g = _GUARD[s]
        fb = self.knee_locked
        if (g & 1) and not ((fb >> swing) & 1):
            return 0
        if (g & 2) and not ((fb >> (1 - swing)) & 1):
            return 0
        return 1

    def _trip(self, reason):
        s = self.state
        self.fault_from = s
        self.fault_reason = reason
        self._fault_late = 0
        if _ACTIVE[s]:
            if self.t_ms * 2 >= self.plan.duration_ms[s]:
                self._fault_late = 1
        self._reset_to = _NO_STATE
        self._enter(FAULT, self.swing)

    def step(self, fwd_edge, back_edge, fwd_held, fault):
        """One 1 ms tick: time, transitions, knee commands.  Allocation-free."""
        self.changed = self._changed_next
        self._changed_next = 0
        self._fault_in = fault
        s = self.state

        # 1. faults win over everything, from any state (FAULT itself stays FAULT).
        if fault:
            if s != FAULT:
                self._trip(FAULT_INPUT)
            else:
                self._reset_to = _NO_STATE   # a reset requested before the fault returned
                self._tick_time()
            self._knees()
            return

        # 2. a reset requested by the background while the fault input was clear.
        if s == FAULT:
            r = self._reset_to
            self._tick_time()
            if r != _NO_STATE:
                sw = self.swing
                if self._reset_flip:
                    sw = 1 - sw
                # The landing state loads its knees at once: land only when they are
                # confirmed locked (FAULT commands both locked; the clutch may still be moving).
                if self._guard_ok(r, sw):
                    self._reset_to = _NO_STATE
                    self._enter(r, sw)
                    self.fault_reason = FAULT_NONE
            self._knees()
            return

        # (_tick_time(), written out)
        if self.changed == 0 and self.t_ms < _T_MAX:
            self.t_ms += 1

        if _ACTIVE[s]:
            # Buttons do not abort a trajectory.  While walking a backward press is kept as
            # "stop at the next static split stance" (docs/fsm.md, Button policy).
            if back_edge and _WALKING[s]:
                self.stop_request = 1
            t = self.t_ms
            dur = self.plan.duration_ms[s]
            if t >= dur:
                nxt = _END[s]
                sw = self.swing
                if s == DOUBLE_STANCE:
                    # The swing side flips at the end of every step, whether it rests in
                    # static split stance or walks straight on (Section 4.3).
                    sw = 1 - sw
                    if fwd_held and not self.stop_request:
                        nxt = SINGLE_STANCE
                        # The back leg swings next: its knee unlocks at single stance entry,
                        # so its foot must be off the ground (its leg unloaded) first.  Wait
                        # for it, then rest in static split stance: both knees stay locked.
                        if self.foot_evidence and not (self.foot_up >> sw) & 1:
                            if t - dur < LIFT_WAIT_MS:
                                self._knees()
                                return
                            nxt = STATIC_SPLIT_STANCE
                            self.lift_timeouts += 1
                elif s == SINGLE_STANCE and self.foot_evidence and (self.foot_up >> sw) & 1:
                    # heel strike is due but the swing foot is still in the air: hold the
                    # swing's end posture a little longer (the stance leg keeps the weight)
                    if t - dur < CONTACT_WAIT_MS:
                        self._knees()
                        return
                    self.contact_timeouts += 1
                elif s == FIRST_STEP:
                    sw = 1 - sw
                if self._guard_ok(nxt, sw):
                    self._enter(nxt, sw)
                else:
                    if not self.waiting:
                        self.waiting = 1
                        self._kc_until = -1
                    if t - dur >= self.knee_lock_timeout_ms:
                        self._trip(FAULT_KNEE_TIMEOUT)
        else:
            # Static state: one button, one transition.  Both at once is ambiguous: ignored.
            nxt = _NO_STATE
            if fwd_edge and not back_edge:
                nxt = _FWD[s]
            elif back_edge and not fwd_edge:
                nxt = _BACK[s]
            if self.starting and nxt != _NO_STATE and nxt != SINGLE_STANCE:
                self.starting = 0   # backward while waiting to walk on: nothing moved yet
            if self.releasing:
                # a start from static split stance (below): the back knee is being let go;
                # the swing starts once the clutch has had its unlock lead time
                self.releasing += 1
                if self.releasing > self.plan.unlock_lead_ms:
                    self._enter(SINGLE_STANCE, self.swing)
            elif self.starting:
                # a walk-on press waits for the back leg to be seen unloaded (below; foot_up =
                # the loop's knee_gate.legs_unloaded bits); both knees locked
                if (self.foot_up >> self.swing) & 1:
                    self.starting = 0
                    self.releasing = 1
                    self._kc_until = -1
                else:
                    self.starting += 1
                    if self.starting > START_WAIT_MS:
                        self.starting = 0             # the leg kept the weight: no start
                        self.start_timeouts += 1
                        self.refused += 1
            elif nxt != _NO_STATE:
                sw = self.swing
                if nxt == FIRST_STEP:
                    sw = LEFT   # "the first step state always has the left leg be the swing leg"
                if not self._guard_ok(nxt, sw):
                    self.refused += 1
                elif nxt == SINGLE_STANCE:
                    # Walking on from static split stance (issue 14, docs/fsm.md "Starting from
                    # static split stance"): the back leg rests unloaded, but a swing hip that
                    # flexes while its knee is still locked presses the straight leg into the
                    # floor and loads it just as the clutch lets go.  So the back knee is let go
                    # first, in static split stance, and the swing starts unlock_lead_ms later;
                    # and only once the back leg is seen unloaded (the pilot leaning onto the
                    # front leg), START_WAIT_MS at most: a static split stance can rest on the
                    # back leg, and a knee let go there drops the pilot.
                    if self.foot_evidence and not (self.foot_up >> sw) & 1:
                        self.starting = 1
                    else:
                        self.releasing = 1
                        self._kc_until = -1
                else:
                    self._enter(nxt, sw)
        if self.t_ms >= self._kc_until or self.plan is not self._kc_plan:
            self._knees()
        if self.releasing:
            self.knee_cmd[self.swing] = 0      # the back knee, let go before the swing
            self._kc_until = -1
        # (else nothing the knee commands depend on has changed since _knees() computed them:
        # the same state entry, knee wait and plan, and t_ms has not reached the next unlock /
        # lock time of the schedule)

    def _tick_time(self):
        if self.changed == 0 and self.t_ms < _T_MAX:
            self.t_ms += 1

    def _knees(self):
        # Per role: the plan's schedule since state entry, then the FSM's safety overrides.
        s = self.state
        kc = self.knee_cmd
        sw = self.swing
        if s == FAULT:
            # Locked = no flexion, extension still free (Section 2.4): the safe default.
            kc[0] = 1
            kc[1] = 1
            return
        t = self.t_ms
        must = _MUST_LOCK[s]
        if self.waiting:
            # A finished trajectory waits for the next state's knees: command them locked
            # even if the plan forgot to (otherwise the wait could only end in a timeout).
            must |= 3
        # Two roles, unrolled (no range object, no loop state in the tick).  Each returns the
        # next time its command can change (-1: recompute every tick).
        a = self._role_cmd(s * 2, 0, t, must, sw)
        b = self._role_cmd(s * 2 + 1, 1, t, must, 1 - sw)
        if b < a:
            a = b
        self._kc_until = a
        self._kc_plan = self.plan

    def _role_cmd(self, k, r, t, must, leg):
        # k = s*2 + r indexes the plan's per-(state, role) knee schedule.  Returns the first
        # time > t at which this role's command can change (its next unlock / lock time;
        # _T_MAX + 1 if none), or -1 while a plan bug is being counted every tick.
        plan = self.plan
        cmd = plan.knee_default[k]
        u = plan.knee_unlock_ms[k]
        lk = plan.knee_lock_ms[k]
        pu = u >= 0 and t >= u
        pl = lk >= 0 and t >= lk
        if pu and pl:
            cmd = 1 if lk >= u else 0   # the later event wins; a tie locks
        elif pu:
            cmd = 0
        elif pl:
            cmd = 1
        nxt = _T_MAX + 1
        if u > t:
            nxt = u
        if t < lk < nxt:
            nxt = lk
        if (must >> r) & 1:
            if cmd == 0 and not self.waiting:
                if self.knee_overrides < _T_MAX:
                    self.knee_overrides += 1
                nxt = -1
            cmd = 1
        self.knee_cmd[leg] = 1 if cmd else 0
        return nxt
