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
from firmware.control.controller import Controller
from firmware.control.knee_gate import KneeGate
from firmware.control.supervisor import Supervisor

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


class Loop:
    def __init__(self, hw, values=None):
        self.hw = hw
        self.values = values if values is not None else P.defaults()
        self.plans = (gait.GaitPlan(), gait.GaitPlan())
        gait.build(self.values, self.plans[0])
        self.active_plan = 0
        self._pending_plan = -1
        self.fsm = F.GaitFSM(self.plans[0])
        self.ctl = Controller()
        self.sup = Supervisor(self.values)
        self.gate = KneeGate()           # knee unlocks wait for an unloaded leg (knee_gate.py)
        self.gate.configure(self.values)
        self.meas = array("i", [0] * N_MEAS)
        self.out = array("i", [0] * N_OUT)
        self.ref = array("i", [0, 0])
        # Gain tables per (state, role) in the controller's units, rebuilt with each plan.
        self.kp = array("i", [0] * (F.N_STATES * 2))
        self.kd = array("i", [0] * (F.N_STATES * 2))
        self._gain_tables(self.values)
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
        self._sup_pre = self.sup.pre
        self._sup_post = self.sup.post
        self._sup_gate = self.sup.gate_forward
        self._sup_hold = self.sup.capture_hold
        self._gate = self.gate.apply
        self._torque = self.ctl.torque
        self._sample = spline.sample

    # ------------------------------------------------------------------ background helpers
    def _gain_tables(self, values):
        names = F.STATE_NAMES
        for s in range(12):
            for r, role in ((0, "swing"), (1, "stance")):
                pid = P.by_name("kp_%s_%s_nm_per_deg" % (names[s], role))
                self.kp[s * 2 + r] = values[pid] if pid >= 0 else 0
                pid = P.by_name("kd_%s_%s_nms_per_deg" % (names[s], role))
                self.kd[s * 2 + r] = values[pid] if pid >= 0 else 0
        # FAULT: hold the captured posture with the double-stance PD gains (the hold reference
        # has zero velocity, so D only damps).  The standing P gain (2 N*m/deg, no D) let a
        # split-stance posture fold in FAULT on the dynamic plant (issue 14, docs/safety.md).
        for r in range(2):
            self.kp[F.FAULT * 2 + r] = self.kp[F.DOUBLE_STANCE * 2 + r]
            self.kd[F.FAULT * 2 + r] = self.kd[F.DOUBLE_STANCE * 2 + r]

    def stage_params(self, values):
        """Background: validate, build the inactive plan, switch at the FSM's safe point.

        Returns the list of (pid, reason) rejections; empty means accepted (nothing is applied
        otherwise)."""
        bad = P.validate(values)
        if bad:
            return bad
        spare = 1 - self.active_plan
        try:
            gait.build(values, self.plans[spare])
        except ValueError:
            return [(-1, P.R_INCONSISTENT)]
        self.values = values
        self._gain_tables(values)
        self.sup.set_params(values)
        self.gate.configure(values)
        self._pending_plan = spare
        self.fsm.set_plan(self.plans[spare])
        return []

    def background(self):
        self.hw.background()
        self.sup.background(self.fsm, self.meas)
        if self._pending_plan >= 0 and not self.fsm.plan_pending:
            self.active_plan = self._pending_plan
            self._pending_plan = -1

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
            ev = self._hw_pop()

        # 2. sensors
        self._hw_read(meas)

        # Boot: until the hardware layer reports ready (drives enabled, sensors valid) the loop
        # only keeps the buses cycling with zero torque; the FSM does not run and nothing trips.
        if not self.hw.ready:
            out[O_TAU_L] = 0
            out[O_TAU_R] = 0
            out[O_KNEE_CMD] = 3          # both knees locked while booting (the safe default)
            out[O_STATE] = fsm.state
            self._hw_actuate(out)
            self._hw_log(self)
            self.ticks += 1
            return

        # 3. supervisor (firmware/control/supervisor.py, docs/safety.md): checks the inputs,
        # sanitises the hip angles in meas, latches trips and picks the reaction for this state:
        # fault -> FAULT now; stop -> finish the step (no continuous walking, stop request);
        # block_walk -> no new first step / single stance.
        sup = self.sup
        sup.back_held = self._back_held
        sup.fwd_held = self._fwd_held
        fault = self._sup_pre(meas, out, fsm)
        self.fault_bits = sup.trips
        fwd_held = self._fwd_held
        if sup.stop:
            fwd_held = 0
            s = fsm.state
            if s == F.FIRST_STEP or s == F.SINGLE_STANCE or s == F.DOUBLE_STANCE:
                fsm.stop_request = 1
        fwd_edge = self._sup_gate(fwd_edge, fsm.state)

        # 4. FSM step (button events, trajectory end, knee lock confirmation, faults)
        fsm.set_knee_feedback(meas[M_KNEE_LOCKED])
        self._fsm_step(fwd_edge, back_edge, fwd_held, fault)
        state = fsm.state
        if state == F.FAULT and fsm.changed:
            # controlled stop: hold the last reference (out still holds it), knees locked
            self._sup_hold(out, meas)
        swing = fsm.swing
        plan = fsm.plan
        t = fsm.t_ms

        # 5./6. per leg: reference from the spline (or set point), P or PD, saturation
        for leg in range(2):
            role = 0 if leg == swing else 1
            k = state * 2 + role
            n = plan.traj[k * 2 + 1]
            if state == F.FAULT:
                ref[0] = sup.hold_ref[leg]
                ref[1] = 0
                kd = self.kd[k]
            elif n:
                self._sample(plan.coef, plan.traj[k * 2], n, t, ref)
                kd = self.kd[k]
            else:
                ref[0] = plan.setpoint[k]
                ref[1] = 0
                kd = 0
            tau = self._torque(leg, self.kp[k], kd, ref[0], ref[1],
                               meas[M_HIP_L + leg], meas[M_HIP_VEL_L + leg])
            if (sup.torque_off >> leg) & 1:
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
        self._sup_post(out, self.ctl.flags, fsm)
        # knee-unlock gate: an unlock waits for evidence that its leg is unloaded; one that
        # waited too long stays locked and trips (FAULT holds the double-support posture)
        self._gate(out, meas, fsm)
        if self.gate.expired:
            sup.trip_knee_guard(state, self.gate.expired)
            self.gate.expired = 0
        self._hw_actuate(out)

        # 8. one log record per tick
        self._hw_log(self)
        self.ticks += 1
