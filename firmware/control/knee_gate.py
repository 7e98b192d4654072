# Knee-unlock gate: a clutch is let go only on evidence that its leg carries no weight
# (issue 14; docs/fsm.md "Unlock gate", docs/safety.md H4).
#
# The FSM schedules the swing knee's unlock at the start of first step / single stance and the
# front knee's at heel strike (docs/fsm.md); the clutch needs 100-200 ms to act (seed Sec. 4.8).
# If the leg is still loaded when the clutch lets go, the knee buckles under the pilot.  The gate
# runs after the supervisor (loop step 7) and holds such an unlock back (out[O_KNEE_CMD] bit set
# = lock) while the sensors show that leg carrying the weight:
#
#   foot height   the lowest point of each foot (heel or toe) relative to the hip, from the hip
#                 and knee encoders and the torso pitch (planar kinematics, Appendix A lengths):
#                 a foot LIFT_MM above the other one is in the air, so its own leg is unloaded;
#   load share    with the feet apart, the static share of the weight the leg carries, by the
#                 lever rule between the two ankles with the body's centre of mass estimated from
#                 the same angles (Appendix A masses and centres of mass): LOADED_PM or more is
#                 "loaded".  Below that the reading is not trusted as evidence either way (the
#                 lever rule cannot see the crutches: on the bench back legs with 0-0.25 BW on
#                 the foot read 340-550 per mille), and the scheduled unlock goes ahead;
#   timing        a swing-knee unlock held back WAIT_MAX_MS (a swing leg counts as loaded at
#                 SWING_LOADED_PM) is given up: the knee stays locked,
#                 the gate reports it (.timeouts, .expired) and the loop raises the supervisor's
#                 T_KNEE_GUARD trip: FAULT holds the posture with both knees locked and both feet
#                 still on the ground (the swing never lifted).  A front-knee unlock in double
#                 stance that finds its leg loaded is skipped for that step (the knee stays locked
#                 through the weight transfer, extension free: .skips);
#   first step    out of standing the feet are side by side: the swing unlock waits for the
#                 swing foot LIFT_MM up, with no limit and no trip (the plan's lock ends the
#                 wait: a straight-leg step);
#   walk-on       legs_unloaded(): the evidence a start from static split stance waits for
#                 (fsm.START_WAIT_MS), evaluated by the loop, not by apply().
#
# Sitting down unlocks both loaded knees on purpose (seed Sec. 4.5: the chair takes the pilot);
# the gate leaves it alone.  Tick side allocation-free, ints only; configure() is background.
from array import array

from firmware.compat import const
from firmware.control import fsm as F
from firmware import fixed as X
from firmware import kernels as _K

LIFT_MM = const(5)          # a foot this much above the other one is off the ground
SEPARATE_MM = const(80)      # ankles at least this far apart: the lever rule applies
SHARE_MAX_PM = const(350)    # the leg may be unlocked at this share of the weight, per mille
START_SHARE_PM = const(450)  # a walk-on from static split stance: the back leg's share (below)
WAIT_MAX_MS = const(100)     # a swing unlock held back this long is given up (trip)
LOADED_PM = const(600)       # double stance: a front leg with this share keeps its knee locked
SWING_LOADED_PM = const(800) # single stance: a swing leg with this share is held

# Appendix A (seed Table A.1/A.2): mass per mille of the pilot, centre of mass from the proximal
# joint per mille of the segment (thigh: 1 - 0.567 from the knee; shank 1 - 0.394 from the
# sole; torso: 0.626 of its 0.470 H above the hip = 0.294 H)
_M_TORSO = const(678)
_M_THIGH = const(100)
_M_SHANK = const(61)
_C_THIGH = const(433)
_C_SHANK = const(606)
_TORSO_COM_PER_H = const(294)
# the heel behind the ankle, per mille of the foot length (the bench plant's 5 cm of a 22.75 cm
# foot; a real foot: about a fifth)
_HEEL_PM = const(220)

_O_KNEE_CMD = const(4)       # firmware/control/loop.py (not imported: the loop imports us)
_M_HIP_L = const(0)
_M_KNEE_L = const(2)
_M_PITCH = const(4)

# sine table, 1 deg steps over 0..90 deg, Q15 (built once at import from the CORDIC kernel)
_SIN = array("i", [X.sin_q15(d * 1000) for d in range(91)])


def sin_q15(mdeg):
    """sin(mdeg) in Q15 from the 1-degree table with linear interpolation (error < 2e-4)."""
    a = (mdeg + 180000) % 360000 - 180000
    neg = 0
    if a < 0:
        a = -a
        neg = 1
    if a > 90000:
        a = 180000 - a
    i = a // 1000
    if i >= 90:
        s = _SIN[90]
    else:
        s0 = _SIN[i]
        s = s0 + (_SIN[i + 1] - s0) * (a - i * 1000) // 1000
    return -s if neg else s


def cos_q15(mdeg):
    return sin_q15(90000 - mdeg)


# plan.gate_mm (derive()): the lengths the gate's kinematics use, mm
G_THIGH = const(0)
G_SHANK = const(1)
G_FOOT = const(2)
G_TORSO_COM = const(3)

# KneeGate.k, the kinematics of the last evaluation (mm, x forward, z up, relative to the hip),
# written by gate_eval: ankle x and lowest foot point z per leg, the centre of mass x, the load
# share per leg (per mille) and each foot's height above the other one.  Words K_SCRATCH on are
# the viper kernel's own (its angles and sines), not results.
K_AX = const(0)
K_LZ = const(2)
K_COM = const(4)
K_SHARE = const(5)
K_LIFT = const(7)
K_SCRATCH = const(9)
K_WORDS = const(18)


def gate_eval_plain(meas, g, k, tab):
    """The plain twin of kernels.gate_eval: the gate's kinematics (foot heights, centre of
    mass, lever-rule load shares) from the angles in meas[] and the lengths g (G_*), into the
    result words of k (K_*).  tab (the sine table) is the kernel's; the twin uses sin_q15.
    Returns the feet-up bits (bit leg: that foot LIFT_MM or more above the other one)."""
    pitch = meas[_M_PITCH]
    lt = g[G_THIGH]
    ls = g[G_SHANK]
    heel = g[G_FOOT] * _HEEL_PM // 1000
    toe = g[G_FOOT] - heel
    # torso centre of mass ahead of the hip
    com = _M_TORSO * ((g[G_TORSO_COM] * sin_q15(pitch)) >> 15)
    for leg in range(2):
        at = meas[_M_HIP_L + leg] - pitch              # thigh from the vertical, + forward
        ash = at - meas[_M_KNEE_L + leg]               # shank
        st = sin_q15(at)
        ss = sin_q15(ash)
        kx = (lt * st) >> 15
        kz = -((lt * cos_q15(at)) >> 15)
        ax = kx + ((ls * ss) >> 15)
        az = kz - ((ls * cos_q15(ash)) >> 15)
        k[K_AX + leg] = ax
        # the foot is at right angles to the shank: toe ahead, heel behind
        tz = az + ((toe * ss) >> 15)
        hz = az - ((heel * ss) >> 15)
        k[K_LZ + leg] = tz if tz < hz else hz
        com += _M_THIGH * ((lt * _C_THIGH // 1000 * st) >> 15)
        com += _M_SHANK * (kx + ((ls * _C_SHANK // 1000 * ss) >> 15))
    com_x = com // 1000
    k[K_COM] = com_x
    d = k[K_AX] - k[K_AX + 1]
    up = 0
    for leg in range(2):
        other = 1 - leg
        lift = k[K_LZ + leg] - k[K_LZ + other]
        k[K_LIFT + leg] = lift
        if lift >= LIFT_MM:
            up |= 1 << leg
        if d >= SEPARATE_MM or d <= -SEPARATE_MM:
            # lever rule: this leg's share = distance of the CoM from the other ankle
            s = (com_x - k[K_AX + other]) * 1000 // (k[K_AX + leg] - k[K_AX + other])
            k[K_SHARE + leg] = 0 if s < 0 else (1000 if s > 1000 else s)
        else:
            k[K_SHARE + leg] = 500
    return up


# the kernel where the runtime has viper (about 40 k instructions a call less on the M4: nine
# sin_q15 calls), else the twin; test_kernels checks that they agree
gate_eval = _K.gate_eval or gate_eval_plain


def derive(values, plan):
    """Background (loop.derive_plan): the segment lengths of `values` into plan.gate_mm, so the
    gate uses the running set's pilot (Appendix A from height when a measured length is 0;
    gait.segment_lengths)."""
    from firmware.control import gait
    from firmware import params as P

    foot, shank, thigh = gait.segment_lengths(values)
    h = P.to_value(P.P_PILOT_HEIGHT_M, values[P.P_PILOT_HEIGHT_M])
    plan.gate_mm = array("i", [int(thigh * 1000 + 0.5), int(shank * 1000 + 0.5),
                               int(foot * 1000 + 0.5), int(h * _TORSO_COM_PER_H + 0.5)])


class KneeGate:
    def __init__(self):
        # segment lengths, mm (configure(), or the running plan's gate_mm in apply()): use()
        self.use(array("i", [429, 499, 228, 515]))
        # per leg: 0 idle, 1 holding an unlock back, 2 released (the plan's unlock passed)
        self.st = bytearray(2)
        self.wait_ms = array("i", [0, 0])
        self.skip = bytearray(2)         # double stance: unlock skipped for this state visit
        self.prev_state = -1
        # double stance: skip a loaded front knee's unlock.  Off: on the bench a double stance
        # with the front knee kept locked left the next swing short (swing knee peak 6 deg,
        # heel strike 1.7 m/s on the default walk); the seed's loading-response unlock stays
        # ungated until the references hold the chain (docs/gait.md s.12)
        self.gate_double = 0
        self.expired = 0                 # bit leg: a swing unlock timed out (the loop trips)
        self.timeouts = 0
        self.skips = 0
        self.held_ms = 0                 # ticks an unlock was held back (diagnostics)
        # kinematics of the last evaluation (K_*), one array for the kernel; the per-leg
        # results also by name, as views of it
        k = array("i", [0] * K_WORDS)
        k[K_SHARE] = 500
        k[K_SHARE + 1] = 500
        self.k = k
        v = memoryview(k)
        self.ankle_x = v[K_AX:K_AX + 2]
        self.low_z = v[K_LZ:K_LZ + 2]
        self.share_pm = v[K_SHARE:K_SHARE + 2]
        self.lift_mm = v[K_LIFT:K_LIFT + 2]

    def configure(self, values):
        """Background, for use without a plan (tests): the lengths of `values`."""
        class _P:
            pass
        p = _P()
        derive(values, p)
        self.use(p.gate_mm)

    def use(self, g):
        """The lengths g (an int array, G_*: plan.gate_mm) for the next evaluations; kept by
        reference, so measure() copies nothing while the plan stays the same."""
        self._gm = g
        self.thigh_mm = g[G_THIGH]
        self.shank_mm = g[G_SHANK]
        self.foot_mm = g[G_FOOT]
        self.torso_com_mm = g[G_TORSO_COM]

    def evaluate(self, meas):
        """Foot heights, centre of mass and load shares from the angles (tick-safe): one
        gate_eval call.  Returns the feet-up bits."""
        return gate_eval(meas, self._gm, self.k, _SIN)

    def measure(self, meas, plan):
        """evaluate() with the running plan's segment lengths (tick-safe)."""
        g = plan.gate_mm if plan is not None else None
        if g is not None and g is not self._gm:
            self.use(g)
        return gate_eval(meas, self._gm, self.k, _SIN)

    def feet_up(self, meas, plan):
        """Bit leg set: that foot is LIFT_MM or more above the other one (the FSM's evidence
        at the step ends, fsm.LIFT_WAIT_MS).  Tick-safe; evaluates the kinematics."""
        return self.measure(meas, plan)

    def legs_unloaded(self, meas, plan):
        """Bit leg set: evidence that the leg carries (almost) nothing, for a walk-on from
        static split stance (fsm.START_WAIT_MS): its foot LIFT_MM up, or, with the feet apart,
        the lever rule's share at most START_SHARE_PM.  The rule reads high on an unloaded back
        leg (it cannot see the crutches: 360-420 per mille on bench back legs carrying nothing,
        with the front leg on 0.75 BW), so the start accepts more than SHARE_MAX_PM.  But not
        while the other foot is LIFT_MM or more up: then this leg carries the pilot wherever the
        centre of mass is (the bench: 0.57 BW on a back leg read 287 per mille, the front foot
        16 mm in the air).  Tick-safe; evaluates."""
        self.measure(meas, plan)
        up = 0
        for leg in range(2):
            lift = self.lift_mm[leg]
            if lift >= LIFT_MM or (self.share_pm[leg] <= START_SHARE_PM and lift > -LIFT_MM):
                up |= 1 << leg
        return up

    def unloaded(self, leg):
        """Positive evidence that the leg carries (almost) nothing."""
        return self.lift_mm[leg] >= LIFT_MM or self.share_pm[leg] <= SHARE_MAX_PM

    def loaded(self, leg, share):
        """Positive evidence that the leg carries most of the weight: the lever rule puts `share`
        per mille or more on it and its own foot is not in the air.  (The other foot's height
        alone is not used: a kinematic stand-in plant without a closed chain, the bench's ideal
        plant, shows the front foot 'lifted' in every split stance.)"""
        if self.lift_mm[leg] >= LIFT_MM:
            return 0
        return 1 if self.share_pm[leg] >= share else 0

    def apply(self, out, meas, fsm):
        """After the supervisor's post(): hold back the unlocks the evidence does not allow."""
        s = fsm.state
        if s != self.prev_state:
            self.prev_state = s
            for leg in range(2):
                self.st[leg] = 0
                self.wait_ms[leg] = 0
                self.skip[leg] = 0
        if s != F.FIRST_STEP and s != F.SINGLE_STANCE and not (s == F.DOUBLE_STANCE
                                                                and self.gate_double) \
                and not (s == F.STATIC_SPLIT_STANCE and fsm.releasing):
            return
        kc = out[_O_KNEE_CMD]
        if kc & 3 == 3:
            return                                          # nothing asks to unlock
        evaluated = 0
        for leg in range(2):
            bit = 1 << leg
            if kc & bit:
                continue
            if self.st[leg] == 2:
                continue                                    # released earlier in this state
            if self.skip[leg]:
                kc |= bit
                continue
            if not evaluated:
                self.measure(meas, fsm.plan)
                evaluated = 1
            if s == F.FIRST_STEP:
                # out of standing both feet carry the pilot side by side, and the lever rule
                # cannot tell them apart: only positive evidence lets go (the foot LIFT_MM up,
                # as the hip flexes the straight leg).  Without it the knee stays locked and the
                # plan's lock at peak flexion ends the wait: a straight-leg first step, which
                # clears the floor because it starts beside the stance foot (docs/fsm.md
                # "Unlock gate", first step).  No trip: locked is the safe side here.
                if self.lift_mm[leg] >= LIFT_MM:
                    self.st[leg] = 2
                else:
                    kc |= bit
                    self.held_ms += 1
                    self.st[leg] = 1
                continue
            if not self.loaded(leg, LOADED_PM if s == F.DOUBLE_STANCE else SWING_LOADED_PM):
                # no evidence of load (unloaded, or inconclusive: the bench showed the lever rule
                # reading 340-550 per mille on back legs whose feet carried 0-0.25 BW, the
                # crutches take the rest): the schedule's unlock goes ahead at its time
                self.st[leg] = 2
                continue
            kc |= bit                                       # keep it locked for now
            self.held_ms += 1
            if s == F.DOUBLE_STANCE:
                self.skip[leg] = 1                          # the share only grows: skip
                self.skips += 1
                continue
            self.st[leg] = 1
            w = self.wait_ms[leg] + 1
            self.wait_ms[leg] = w
            if w == WAIT_MAX_MS:
                self.timeouts += 1
                self.expired |= bit
        out[_O_KNEE_CMD] = kc
