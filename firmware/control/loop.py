# The control cycle (seed Figure 4.22) split into the 1 kHz tick and the background loop.
#
# tick():       pilot events -> sensors -> supervisor -> FSM -> spline samples -> control ->
#               commands -> one log record -> feedback cue.  Allocation-free, bounded.
# background(): hardware housekeeping (log flush, BLE parsing), parameter staging, spline
#               recomputation into the inactive plan, persistence.  May allocate.
#
# The two share only preallocated arrays and small int flags: the event queue lives in the
# hardware layer, `_pending_plan` is the index of a freshly built plan the tick may switch to.
#
# `hw` is the hardware layer (firmware/hw.py on a board or the bench, a loopback stand-in in
# tests).  Its tick-side calls are read(meas), actuate(out), pop_event(), log(rec) and tick_us();
# its background call is background().
from array import array

from firmware.compat import const
from firmware import params as P
from firmware.control import fsm as F
from firmware.control import gait
from firmware.control import spline
from firmware.control import knee_gate
from firmware.control.controller import Controller
from firmware.control.knee_gate import KneeGate
from firmware.control.supervisor import Supervisor
from firmware.drivers.feedback import CUE_REJECTED

FEET_EVERY_MS = const(10)     # foot evidence while a step end waits: every 10 ms (fsm.py)

# Measurement vector filled by hw.read() (units: docs/architecture.md).
M_HIP_L = const(0)
M_HIP_R = const(1)
M_KNEE_L = const(2)
M_KNEE_R = const(3)
M_PITCH = const(4)
M_HIP_VEL_L = const(5)
M_HIP_VEL_R = const(6)
M_DRV_POS_L = const(7)
M_DRV_POS_R = const(8)
M_DRV_TQ_L = const(9)
M_DRV_TQ_R = const(10)
M_KNEE_LOCKED = const(11)   # bit leg set when that knee clutch reports locked
M_SENSOR_FLAGS = const(12)  # hardware summary bits (firmware/control/supervisor.py SF_*, set by hw)
M_BATTERY_PCT = const(13)   # smart battery state of charge, % (-1 = unknown)
M_TICK_US = const(14)       # duration of the previous tick, us (0 = the hw cannot measure it)
M_BATT_TEMP = const(15)     # smart battery temperature, 0.1 deg C
N_MEAS = const(16)

# Output vector handed to hw.actuate().
O_TAU_L = const(0)
O_TAU_R = const(1)
O_REF_L = const(2)
O_REF_R = const(3)
O_KNEE_CMD = const(4)       # bit leg set = lock
O_STATE = const(5)
O_SWING = const(6)
O_CUE = const(7)
N_OUT = const(8)

# Pilot events, as queued by the BLE link (firmware/protocol.py uses the same codes).
EV_NONE = const(0)
EV_FWD_PRESS = const(1)
EV_FWD_RELEASE = const(2)
EV_BACK_PRESS = const(3)
EV_BACK_RELEASE = const(4)

# Loop fault bits = the supervisor's latched trips (firmware/control/supervisor.py T_*); the
# sensor detail stays in the hw flags and the log word (docs/safety.md "Log word").
LF_SENSOR = const(1)        # = supervisor.T_HIP_ENC (kept for older callers)
LF_OVERRUN = const(0x1000)  # = supervisor.T_OVERRUN

_OVERRUN_US = const(1000)

# firmware/control/fsm.py's states the tick tests, as local consts (a module attribute costs two
# dictionary lookups per use); checked against fsm below
_FIRST_STEP = const(7)
_STATIC_SPLIT_STANCE = const(8)
_SINGLE_STANCE = const(9)
_DOUBLE_STANCE = const(10)
_FAULT = const(12)
if ((_FIRST_STEP, _STATIC_SPLIT_STANCE, _SINGLE_STANCE, _DOUBLE_STANCE, _FAULT)
        != (F.FIRST_STEP, F.STATIC_SPLIT_STANCE, F.SINGLE_STANCE, F.DOUBLE_STANCE, F.FAULT)):
    raise ImportError("loop: a local copy of an FSM state is out of date")

# firmware/control/controller.py IO_* (the controller's io buffer), as local consts: a module
# attribute costs two dictionary lookups per use; test_slots checks that they match
_IO_LEG = const(0)
_IO_KP = const(1)
_IO_KD = const(2)
_IO_REF = const(3)
_IO_VREF = const(4)
_IO_MEAS = const(5)
_IO_VMEAS = const(6)
_IO_FLAGS = const(9)


# Set-point blend after a parameter set took over in a chair state (docs/fsm.md "When a new
# parameter set takes effect"): smoothstep h(u) = 3u^2 - 2u^3 in Q14, so every product stays
# below 2**30 (u <= 2**14, u*u <= 2**28, |delta| <= 45000 mdeg times h <= 2**14 < 2**30).
BLEND_MS_PER_DEG = const(40)
BLEND_MIN_MS = const(100)
_Q14 = const(14)
_ONE_Q14 = const(16384)


def derive_plan(values, seq, plan):
    """Background: fill `plan` with everything derived from one parameter set: the gait (nodes,
    spline banks, set points, knee schedule: gait.build), the controller gains per (state, role),
    the knee-lock verification time, and the set itself with its sequence number and table CRC.
    Raises ValueError (the set cannot run) before touching the gains or the set fields."""
    gait.build(values, plan)
    gain_tables(values, plan.kp, plan.kd)
    knee_gate.derive(values, plan)
    plan.lock_timeout_ms = values[P.P_KNEE_LOCK_TIMEOUT_MS]
    plan.values = array("i", values)
    plan.seq = seq & 0xFFFF
    plan.crc = P.table_crc(values)


def gain_tables(values, kp, kd):
    """Gain tables per (state, role) in the controller's units: kp[s*2 + role], kd[...]."""
    names = F.STATE_NAMES
    for s in range(12):
        for r, role in ((0, "swing"), (1, "stance")):
            pid = P.by_name("kp_%s_%s_nm_per_deg" % (names[s], role))
            kp[s * 2 + r] = values[pid] if pid >= 0 else 0
            pid = P.by_name("kd_%s_%s_nms_per_deg" % (names[s], role))
            kd[s * 2 + r] = values[pid] if pid >= 0 else 0
    # FAULT: hold the captured posture with the double-stance PD gains (the hold reference has
    # zero velocity, so D only damps).  The standing P gain (2 N*m/deg, no D) let a split-stance
    # posture fold in FAULT on the dynamic plant (issue 14, docs/safety.md).
    for r in range(2):
        kp[F.FAULT * 2 + r] = kp[F.DOUBLE_STANCE * 2 + r]
        kd[F.FAULT * 2 + r] = kd[F.DOUBLE_STANCE * 2 + r]


class Loop:
    def __init__(self, hw, values=None):
        self.hw = hw
        values = values if values is not None else P.defaults()
        self.plans = (gait.GaitPlan(), gait.GaitPlan())
        derive_plan(values, 0, self.plans[0])
        # The newest accepted set (running, or staged to run at the next commit point): what
        # GET_PARAMS reports and what a partial SET_PARAMS is merged into.
        self.values = self.plans[0].values
        self.staged_seq = 0
        # The running set: everything the tick uses comes from self.fsm.plan, which is
        # self.plans[self.active_plan].  running_* mirror it for the log and STATUS.
        self.active_plan = 0
        self.running_seq = 0
        self.running_crc = self.plans[0].crc
        self.running_values = self.plans[0].values
        self._pending_plan = -1      # index of a staged plan the tick may commit, or -1
        self.commit_states = 0       # bit s: static state s is a commit point for the staged set
        self.commits = 0
        self.fsm = F.GaitFSM(self.plans[0])
        self.fsm.foot_evidence = 1       # the step ends wait for the feet (fsm.LIFT_WAIT_MS)
        self.ctl = Controller()
        self.sup = Supervisor()
        self.gate = KneeGate()           # knee unlocks wait for an unloaded leg (knee_gate.py)
        self.meas = array("i", [0] * N_MEAS)
        self.out = array("i", [0] * N_OUT)
        self.ref = array("i", [0, 0])
        self._blend_from = array("i", [0, 0])
        self._blend_t = 0
        self._blend_ms = 0
        self._ref_valid = 0          # out[O_REF_*] hold references the hips were controlled to
        self.blend_refusals = 0      # button presses refused while a set point blended
        self.ticks = 0
        self.fault_bits = 0
        self.last_tick_us = 0
        self.boot_ticks = 0
        self.overruns = 0
        self._fwd_held = 0
        self._back_held = 0
        # Bound methods are looked up once here so the tick does not allocate them.
        self._hw_read = hw.read
        self._hw_actuate = hw.actuate
        self._hw_pop = hw.pop_event
        self._hw_log = hw.log
        self._fsm_step = self.fsm.step
        self._fsm_commit_ok = self.fsm.commit_ok
        self._sup_pre = self.sup.pre
        self._sup_post = self.sup.post
        self._sup_gate = self.sup.gate_forward
        self._sup_hold = self.sup.capture_hold
        self._gate = self.gate.apply
        # the two kernels of step 5/6 (viper where the runtime has it, else the plain twins)
        # and the controller's buffers they work on
        self._sample = spline.sample_io
        ctl = self.ctl
        self._torque = ctl.kernel
        self._pd_io = ctl.io
        self._ctl_te = ctl.thermal_e
        self._ctl_tl = ctl.thermal_limit
        self._ctl_last = ctl.last

    # ------------------------------------------------------------------ background
    def stage_params(self, values):
        """Background: validate a candidate set and prepare it to run.

        Returns the list of (pid, reason) rejections; empty means accepted: the set is staged
        (self.staged_seq is its sequence number) and the tick switches to it, whole, at the next
        commit point the FSM declares (fsm.commit_ok, docs/fsm.md).  Until then the running set
        governs everything.  A rejected candidate changes nothing, not even a set already
        staged."""
        bad = P.validate(values)
        if bad:
            return bad
        # Withdraw any staged plan before touching the spare: from here on the tick cannot
        # commit, so the spare is not the running plan while it is rebuilt (an int store is
        # atomic against the timer interrupt).
        pending = self._pending_plan
        self._pending_plan = -1
        spare = 1 - self.active_plan
        seq = (self.staged_seq + 1) & 0xFFFF
        try:
            derive_plan(values, seq, self.plans[spare])
        except ValueError:
            if pending >= 0:
                # the spare held the previous staged set, now partly overwritten: it is lost,
                # so the newest accepted set is the running one again
                self.values = self.running_values
                self.staged_seq = self.running_seq
                self.commit_states = 0
            return [(-1, P.R_INCONSISTENT)]
        self.values = self.plans[spare].values
        self.staged_seq = seq
        self.commit_states = self.fsm.commit_states(self.plans[spare])
        self._pending_plan = spare
        return []

    # A method, not a property: one property on a class makes every instance attribute store
    # look the name up in the class first (MicroPython objtype.c), ~700 instead of ~120
    # instructions per store on the M4, and the tick stores many attributes of the loop.
    def staged(self):
        """1 while an accepted set waits for its commit point."""
        return 1 if self._pending_plan >= 0 else 0

    def background(self):
        self.hw.background()
        self.sup.background(self.fsm, self.meas)

    # ------------------------------------------------------------------ commit (tick side)
    def _commit(self):
        # The one commit point: the staged plan - splines, set points, knee schedule, gains,
        # supervisor envelope and lock time, the set and its seq/CRC - replaces the running one
        # in this tick, before anything of this tick uses either.
        i = self._pending_plan
        new = self.plans[i]
        self._pending_plan = -1
        self.active_plan = i
        self.fsm.plan = new
        self.running_seq = new.seq
        self.running_crc = new.crc
        self.running_values = new.values
        self.commit_states = 0
        self.commits += 1
        # A chair state whose set point moved: the reference travels from where it is now to
        # the new set point on the seed's zero-velocity cubic (Table 4.4), BLEND_MS_PER_DEG per
        # degree of the larger move (peak 37.5 deg/s), instead of stepping.
        self._blend_ms = 0
        if self._ref_valid and F.is_static(self.fsm.state):
            k = self.fsm.state * 2
            out = self.out
            bf = self._blend_from
            moved = 0
            for leg in range(2):
                bf[leg] = out[O_REF_L + leg]
                d = new.setpoint[k + (0 if leg == self.fsm.swing else 1)] - bf[leg]
                if d < 0:
                    d = -d
                if d > moved:
                    moved = d
            if moved:
                self._blend_t = 0
                ms = moved * BLEND_MS_PER_DEG // 1000
                self._blend_ms = ms if ms > BLEND_MIN_MS else BLEND_MIN_MS

    def _blend(self, leg, target):
        t = self._blend_t
        T = self._blend_ms
        u = (t << _Q14) // T if T > 0 else _ONE_Q14
        if u > _ONE_Q14:
            u = _ONE_Q14
        uu = (u * u) >> _Q14
        h = 3 * uu - 2 * ((uu * u) >> _Q14)
        a = self._blend_from[leg]
        return a + (((target - a) * h) >> _Q14)

    # ------------------------------------------------------------------ the 1 kHz tick
    def tick(self):
        meas = self.meas
        out = self.out
        ref = self.ref
        fsm = self.fsm

        # 1. pilot events queued by the background BLE parser
        fwd_edge = 0
        back_edge = 0
        ev = self._hw_pop()
        while ev:
            if ev == EV_FWD_PRESS:
                fwd_edge = 1
                self._fwd_held = 1
            elif ev == EV_FWD_RELEASE:
                self._fwd_held = 0
            elif ev == EV_BACK_PRESS:
                back_edge = 1
                self._back_held = 1
            elif ev == EV_BACK_RELEASE:
                self._back_held = 0
            # the supervisor's copies (its pilot-side reset), set here where they change rather
            # than copied every tick
            sup = self.sup
            sup.back_held = self._back_held
            sup.fwd_held = self._fwd_held
            ev = self._hw_pop()

        # 2. a staged parameter set takes over here, whole, if the FSM says this is its
        # commit point; the set-point blend it may start runs on the tick clock
        if self._pending_plan >= 0 and (not self.hw.ready or self._fsm_commit_ok(
                self.plans[self._pending_plan])):
            self._commit()
        if self._blend_t < self._blend_ms:
            self._blend_t += 1
            if fwd_edge or back_edge:
                # a transition now would start its trajectory at the new set point while the
                # hip is still on its way there: refused, like a knee-guard refusal
                fwd_edge = 0
                back_edge = 0
                self.blend_refusals += 1
                self.sup.cue = CUE_REJECTED

        # 3. sensors
        self._hw_read(meas)

        # Boot: until the hardware layer reports ready (drives enabled, sensors valid) the loop
        # only keeps the buses cycling with zero torque; the FSM does not run and nothing trips.
        if not self.hw.ready:
            out[O_TAU_L] = 0
            out[O_TAU_R] = 0
            out[O_KNEE_CMD] = 3          # both knees locked while booting (the safe default)
            out[O_STATE] = fsm.state
            out[O_SWING] = fsm.swing     # (the log record takes both from out[])
            self._hw_actuate(out)
            self._hw_log(self)
            self.ticks += 1
            return

        # 3. supervisor (firmware/control/supervisor.py, docs/safety.md): checks the inputs,
        # sanitises the hip angles in meas, latches trips and picks the reaction for this state:
        # fault -> FAULT now; stop -> finish the step (no continuous walking, stop request);
        # block_walk -> no new first step / single stance.
        sup = self.sup
        fault = self._sup_pre(meas, out, fsm)
        self.fault_bits = sup.trips
        fwd_held = self._fwd_held
        if sup.stop:
            fwd_held = 0
            s = fsm.state
            if s == _FIRST_STEP or s == _SINGLE_STANCE or s == _DOUBLE_STANCE:
                fsm.stop_request = 1
        if fwd_edge:
            # (gate_forward passes a 0 edge on unchanged and does nothing else: no call then)
            fwd_edge = self._sup_gate(fwd_edge, fsm.state)
        if (fsm.releasing or fsm.starting) and (sup.block_walk or sup.stop):
            # a walk that is letting its back knee go (fsm.py) and that the supervisor would now
            # refuse: it does not start, and the knee locks again
            fsm.cancel_release()
            sup.cue = CUE_REJECTED

        # 4. FSM step (button events, trajectory end, knee lock confirmation, faults)
        fsm.knee_locked = meas[M_KNEE_LOCKED] & 3   # (fsm.set_knee_feedback, written out)
        s = fsm.state
        if s == _DOUBLE_STANCE or s == _SINGLE_STANCE:
            late = fsm.t_ms + 1 - fsm.plan.duration_ms[s]
            if late >= 0 and late % FEET_EVERY_MS == 0:
                # the step's end is due: which feet are in the air (fsm.LIFT_WAIT_MS); while
                # the FSM waits, again every FEET_EVERY_MS (the knee encoders run at 200 Hz)
                fsm.foot_up = self.gate.feet_up(meas, fsm.plan)
        elif s == _STATIC_SPLIT_STANCE and (fwd_edge or (fsm.starting
                                                          and fsm.starting % FEET_EVERY_MS == 0)):
            # a walk-on press waits for evidence that the back leg is unloaded: its foot up, or
            # the lever rule's share (fsm.START_WAIT_MS; knee_gate.legs_unloaded)
            fsm.foot_up = self.gate.legs_unloaded(meas, fsm.plan)
        n_to = fsm.start_timeouts if s == _STATIC_SPLIT_STANCE else 0
        self._fsm_step(fwd_edge, back_edge, fwd_held, fault)
        if s == _STATIC_SPLIT_STANCE and fsm.start_timeouts != n_to:
            sup.cue = CUE_REJECTED   # a walk-on gave up waiting: the pilot hears why nothing moved
        state = fsm.state
        if state == _FAULT and fsm.changed:
            # controlled stop: hold the last reference (out still holds it), knees locked
            self._sup_hold(out, meas)
            self._blend_ms = 0
        swing = fsm.swing
        plan = fsm.plan
        t = fsm.t_ms

        # 5./6. per leg: reference from the spline (or set point), P or PD, saturation.  The
        # spline sample and the PD are one kernel call each (firmware/kernels.py): the PD's
        # inputs go straight into the controller's io buffer.
        pd = self._pd_io
        traj = plan.traj
        walk_on = fsm.starting
        # (what both legs use, loaded once)
        kp_t = plan.kp
        kd_t = plan.kd
        sample = self._sample
        torque = self._torque
        toff = sup.torque_off
        for leg in range(2):
            role = 0 if leg == swing else 1
            k = state * 2 + role
            n = traj[k * 2 + 1]
            if state == _FAULT:
                ref[0] = sup.hold_ref[leg]
                ref[1] = 0
                kd = kd_t[k]
            elif n:
                ref[0] = t
                sample(plan.coef, traj[k * 2], n, ref)
                kd = kd_t[k]
            else:
                ref[0] = plan.setpoint[k]
                if self._blend_t < self._blend_ms:
                    ref[0] = self._blend(leg, ref[0])
                ref[1] = 0
                kd = kd_t[k]        # 0 in seated / bent forward; the standing holds damp
            kp = kp_t[k]
            if walk_on:
                # a walk-on press waits for the back foot (fsm.START_WAIT_MS): the set point is
                # the end of a double stance, and the double stance's gains carry the weight onto
                # the front leg there (the static hold's loose P lets the pilot rest on the back
                # leg).  Static split roles: swing = back leg = double stance's stance role.
                g = _DOUBLE_STANCE * 2 + 1 - role
                kp = kp_t[g]
                kd = kd_t[g]
            pd[_IO_LEG] = leg
            pd[_IO_KP] = kp
            pd[_IO_KD] = kd
            pd[_IO_REF] = ref[0]
            pd[_IO_VREF] = ref[1]
            pd[_IO_MEAS] = meas[M_HIP_L + leg]
            pd[_IO_VMEAS] = meas[M_HIP_VEL_L + leg]
            tau = torque(pd, self._ctl_te, self._ctl_tl, self._ctl_last)
            if (toff >> leg) & 1:
                tau = 0             # no drive, or no trustworthy hip angle: nothing to command
            out[O_TAU_L + leg] = tau
            out[O_REF_L + leg] = ref[0]

        # 7. commands: torques every tick; knee commands as the FSM schedules them
        kc = fsm.knee_cmd
        out[O_KNEE_CMD] = kc[0] | (kc[1] << 1)
        out[O_STATE] = state
        out[O_SWING] = swing
        # supervisor after control: reference continuity, saturation, knee-unlock cross-check
        # (may override O_KNEE_CMD to lock), one-shot cue in O_CUE
        self._sup_post(out, pd[_IO_FLAGS], fsm)
        # knee-unlock gate: an unlock waits for evidence that its leg is unloaded; one that
        # waited too long stays locked and trips (FAULT holds the double-support posture)
        self._gate(out, meas, fsm)
        if self.gate.expired:
            sup.trip_knee_guard(state, self.gate.expired)
            self.gate.expired = 0
        self._hw_actuate(out)
        self._ref_valid = 1

        # 8. one log record per tick
        self._hw_log(self)
        self.ticks += 1
