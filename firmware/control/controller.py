# Per-leg hip torque controller: P in static states, PD in active states (seed Sections 4.2-4.3
# and Chapter 6: "trajectory tracking PD controllers for the active states and loosely
# regulating P controllers for the static states"), followed by the actuator's limits (seed Section 2.3:
# 100:1 harmonic drive, 41.9 N*m continuous, 152 N*m peak, hard stops at roughly 40 deg
# extension and 130 deg flexion).
#
# Units (docs/fixed-point.md): angles mdeg, rates mdeg/s, torque mN*m at the hip output,
# Kp mN*m/deg, Kd mN*m*s/deg, so torque = (Kp*err + Kd*derr) / 1000.
#
# Order of one call (once per leg per tick):
#   1. clamp the gains and inputs to the documented ranges (keeps every product < 2**30),
#   2. clamp the reference into the hip envelope, dropping reference velocity that points
#      further out,
#   3. P/PD with a split multiply (fixed.mul_milli idea, folded into one rounding),
#   4. zero any torque that pushes further into a hard stop while the measured angle is already
#      beyond the envelope,
#   5. saturate at the thermal limit (152 N*m when cool, tapering to 41.9 N*m as the RMS
#      estimate reaches the continuous rating),
#   6. update the per-leg I^2t (torque^2 leaky integrator) with the torque actually commanded.
#
# Tick-safe: no allocation, every intermediate < 2**30 (bounds below and in docs/fixed-point.md).
from array import array

from firmware.compat import const
from firmware.fixed import isqrt
from firmware import kernels as _K

LEFT = const(0)
RIGHT = const(1)

# Actuator ratings, hip output side (seed Section 2.3).
TORQUE_PEAK_MNM = const(152000)
TORQUE_CONT_MNM = const(41900)

# Hard stops (seed Section 2.3, "roughly"): medical angles, flexion +.
HARD_STOP_EXT_MDEG = const(-40000)
HARD_STOP_FLEX_MDEG = const(130000)
# Default distance kept from each hard stop by the reference (the stops are only "roughly"
# known, and Table 4.2 even allows a 135 deg bent-forward angle, past the 130 deg stop).
ENVELOPE_MARGIN_MDEG = const(2000)

# Input ranges the overflow argument relies on; inputs outside are clamped, never trusted.
GAIN_MAX = const(100000)            # Kp <= 100 N*m/deg, Kd <= 100 N*m*s/deg (far above use)
ANGLE_IN_MAX_MDEG = const(360000)   # measured angle (wrapped encoders give +-180000)
RATE_IN_MAX_MDEG_S = const(1000000) # 1000 deg/s; the drive tops out near 300 deg/s

# Thermal (I^2t) envelope.  Torque is squared in units of 8 mN*m so that the peak squares to
# (152000/8)**2 = 3.61e8 < 2**30.  The estimate E is a first-order low-pass of that square with
# time constant 2**13 ticks = 8.192 s (a winding-scale constant; the seed gives none):
#     E += (s - E) / 8192   (rounded)       RMS estimate = 8*sqrt(E) mN*m
THERMAL_SHIFT = const(13)
THERMAL_TAU_MS = const(8192)
_TQ_SHIFT = const(3)
# (41900 / 8)**2 = 27431406: the continuous rating in E units.
THERMAL_E_CONT = const(27431406)
# The limit tapers linearly from peak to continuous while E rises over the last 2**22 units below
# the rating (RMS 38.6 -> 41.9 N*m).  Tapering *below* the rating is what makes a sustained
# over-request settle at the continuous rating (the equilibrium limit(E)**2 == E is E_CONT); a
# taper that starts only above the rating would settle above it.
_TAPER_BITS = const(22)
THERMAL_E_TAPER = const(23237102)   # THERMAL_E_CONT - 2**22
_TAPER_TO_Q15 = const(7)            # 2**22 >> 7 == 2**15
_TAPER_SPAN = const(110100)         # TORQUE_PEAK_MNM - TORQUE_CONT_MNM

# Status bits, per leg, in Controller.flags at bit offset FLAG_SHIFT*leg.  They describe the
# latest call for that leg (the supervisor latches what it needs).
FLAG_SHIFT = const(8)
F_SATURATED = const(0x01)   # requested torque exceeded the present limit
F_THERMAL = const(0x02)     # thermal derating active (limit below peak)
F_REF_EXT = const(0x04)     # reference clamped at the extension side of the envelope
F_REF_FLEX = const(0x08)    # reference clamped at the flexion side of the envelope
F_STOP_EXT = const(0x10)    # measured beyond extension envelope: extension torque zeroed
F_STOP_FLEX = const(0x20)   # measured beyond flexion envelope: flexion torque zeroed
F_INPUT_CLAMP = const(0x40) # a gain, angle or rate was outside its documented range


# Layout of Controller.io, the one buffer torque_io() / kernels.pd_torque read and write.
IO_LEG = const(0)
IO_KP = const(1)
IO_KD = const(2)
IO_REF = const(3)
IO_VREF = const(4)
IO_MEAS = const(5)
IO_VMEAS = const(6)
IO_EXT = const(7)       # envelope (hard stop + margin), set at construction
IO_FLEX = const(8)
IO_FLAGS = const(9)     # out: Controller.flags
IO_TAU = const(10)      # out: the torque command
IO_WORDS = const(11)


class Controller:
    def __init__(self, margin_mdeg=ENVELOPE_MARGIN_MDEG):
        # A margin outside [0, 40 deg] would void the |err| bound used in torque().
        if margin_mdeg < 0:
            margin_mdeg = 0
        elif margin_mdeg > 40000:
            margin_mdeg = 40000
        self.ext_limit = HARD_STOP_EXT_MDEG + margin_mdeg
        self.flex_limit = HARD_STOP_FLEX_MDEG - margin_mdeg
        self.thermal_e = array("i", [0, 0])                  # I^2t state per leg
        self.thermal_limit = array("i", [TORQUE_PEAK_MNM, TORQUE_PEAK_MNM])
        self.last = array("i", [0, 0])                       # last commanded torque per leg
        # inputs, envelope, flags and result of one torque() call (IO_*), so that the kernel
        # takes four buffers instead of nine ints
        self.io = array("i", [0] * IO_WORDS)
        self.io[IO_EXT] = self.ext_limit
        self.io[IO_FLEX] = self.flex_limit
        self.kernel = _K.pd_torque or torque_io

    def reset(self):
        """Cold motors (power-up).  Background only."""
        for leg in range(2):
            self.thermal_e[leg] = 0
            self.thermal_limit[leg] = TORQUE_PEAK_MNM
            self.last[leg] = 0
        self.io[IO_FLAGS] = 0

    def rms_mnm(self, leg):
        """Present RMS torque estimate in mN*m (background / tests: 8*sqrt(E))."""
        return isqrt(self.thermal_e[leg]) << _TQ_SHIFT

    def torque(self, leg, kp, kd, ref, vref, meas, vmeas):
        """Torque command in mN*m for one leg; call once per leg per tick.

        kp mN*m/deg, kd mN*m*s/deg (kd == 0: P control, the static states), ref/meas mdeg,
        vref/vmeas mdeg/s.  Returns an int in [-152000, 152000].  (The tick fills self.io
        itself and calls self.kernel: one call instead of two.)
        """
        io = self.io
        io[IO_LEG] = leg
        io[IO_KP] = kp
        io[IO_KD] = kd
        io[IO_REF] = ref
        io[IO_VREF] = vref
        io[IO_MEAS] = meas
        io[IO_VMEAS] = vmeas
        return self.kernel(io, self.thermal_e, self.thermal_limit, self.last)

    # a method, not a property: a property slows every instance store of the class (loop.py)
    def flags(self):
        """F_* bits of the last torque() per leg: leg L in bits 0-7, leg R in bits 8-15."""
        return self.io[IO_FLAGS]


def torque_io(io, thermal_e, thermal_limit, last):
    """Controller.torque() on the io layout (IO_*): the plain twin of kernels.pd_torque, which
    the tick calls directly where the runtime has viper (test_kernels: bit for bit equal)."""
    leg = io[IO_LEG]
    kp = io[IO_KP]
    kd = io[IO_KD]
    ref = io[IO_REF]
    vref = io[IO_VREF]
    meas = io[IO_MEAS]
    vmeas = io[IO_VMEAS]
    ext_limit = io[IO_EXT]
    flex_limit = io[IO_FLEX]
    f = 0
    # 1. Input ranges (each clamp guarantees a bound used below).
    if kp < 0 or kp > GAIN_MAX or kd < 0 or kd > GAIN_MAX:
        f |= F_INPUT_CLAMP
        kp = 0 if kp < 0 else (GAIN_MAX if kp > GAIN_MAX else kp)
        kd = 0 if kd < 0 else (GAIN_MAX if kd > GAIN_MAX else kd)
    if meas > ANGLE_IN_MAX_MDEG or meas < -ANGLE_IN_MAX_MDEG:
        f |= F_INPUT_CLAMP
        meas = ANGLE_IN_MAX_MDEG if meas > 0 else -ANGLE_IN_MAX_MDEG
    if vref > RATE_IN_MAX_MDEG_S or vref < -RATE_IN_MAX_MDEG_S:
        f |= F_INPUT_CLAMP
        vref = RATE_IN_MAX_MDEG_S if vref > 0 else -RATE_IN_MAX_MDEG_S
    if vmeas > RATE_IN_MAX_MDEG_S or vmeas < -RATE_IN_MAX_MDEG_S:
        f |= F_INPUT_CLAMP
        vmeas = RATE_IN_MAX_MDEG_S if vmeas > 0 else -RATE_IN_MAX_MDEG_S

    # 2. Reference envelope: never command a set point into (or past) a hard stop.
    if ref > flex_limit:
        ref = flex_limit
        if vref > 0:
            vref = 0
        f |= F_REF_FLEX
    elif ref < ext_limit:
        ref = ext_limit
        if vref < 0:
            vref = 0
        f |= F_REF_EXT

    # 3. P / PD.  |err| <= 130000 + 360000 = 490000 (ref within the envelope, meas within
    # +-360000), |derr| <= 2e6.  Split each magnitude as q*1000 + r (0 <= r < 1000):
    #   hi = kp*qe + kd*qd      <= 1e5*490 + 1e5*2000 = 2.5e8
    #   lo = kp*re + kd*rd      <= 1e5*999 * 2       = 2.0e8
    # torque = hi + round(lo/1000), exact to 0.5 mN*m; no product reaches 2**30.
    err = ref - meas
    se = err < 0
    if se:
        err = -err
    qe = err // 1000
    re = err - qe * 1000
    hi = kp * qe
    lo = kp * re
    if se:
        hi = -hi
        lo = -lo
    if kd != 0:
        derr = vref - vmeas
        sd = derr < 0
        if sd:
            derr = -derr
        qd = derr // 1000
        rd = derr - qd * 1000
        if sd:
            hi -= kd * qd
            lo -= kd * rd
        else:
            hi += kd * qd
            lo += kd * rd
    if lo < 0:
        r = (-lo + 500) // 1000
        tq = hi - r
    else:
        r = (lo + 500) // 1000
        tq = hi + r

    # 4. Hard-stop guard: beyond the envelope, torque toward the stop is zeroed.
    if meas > flex_limit and tq > 0:
        tq = 0
        f |= F_STOP_FLEX
    elif meas < ext_limit and tq < 0:
        tq = 0
        f |= F_STOP_EXT

    # 5. Saturate at the present (thermal) limit.
    lim = thermal_limit[leg]
    if lim < TORQUE_PEAK_MNM:
        f |= F_THERMAL
    if tq > lim:
        tq = lim
        f |= F_SATURATED
    elif tq < -lim:
        tq = -lim
        f |= F_SATURATED

    # 6. I^2t update with the commanded torque.  |tq| >> 3 <= 19000, square <= 3.61e8,
    # |s - e| <= 3.61e8: all < 2**30.
    a = tq >> _TQ_SHIFT if tq >= 0 else (-tq) >> _TQ_SHIFT
    e = thermal_e[leg]
    e += (a * a - e + (1 << (THERMAL_SHIFT - 1))) >> THERMAL_SHIFT
    thermal_e[leg] = e
    if e <= THERMAL_E_TAPER:
        lim = TORQUE_PEAK_MNM
    elif e >= THERMAL_E_CONT:
        lim = TORQUE_CONT_MNM
    else:
        # (e - taper) < 2**22 -> Q15 fraction; span*frac split-multiplied like mul_q15
        # (span = 110100 < 2**17, frac <= 2**15: 110100 * 32768 = 3.6e9 would overflow).
        u = (e - THERMAL_E_TAPER) >> _TAPER_TO_Q15
        p = (_TAPER_SPAN >> 15) * u + (((_TAPER_SPAN & 0x7FFF) * u) >> 15)
        lim = TORQUE_PEAK_MNM - p
    thermal_limit[leg] = lim

    s = FLAG_SHIFT * leg
    io[IO_FLAGS] = (io[IO_FLAGS] & ~(0xFF << s)) | (f << s)
    last[leg] = tq
    io[IO_TAU] = tq
    return tq
