# firmware/control/controller.py against hand-computed float references and the actuator
# figures of seed Section 2.3 (100:1 harmonic drive, 41.9 N*m continuous, 152 N*m peak, hard
# stops at roughly 40 deg extension and 130 deg flexion).  Runs under CPython and MicroPython.
import math

from firmware.control import controller as C
from firmware.control.controller import Controller
from firmware.compat import heap_lock, heap_unlock

L = C.LEFT
R = C.RIGHT


def _leg_flags(c, leg):
    return (c.flags() >> (C.FLAG_SHIFT * leg)) & 0xFF


def _ref_torque_mnm(kp, kd, ref, vref, meas, vmeas):
    # Float reference: Kp [N*m/deg] * err [deg] + Kd [N*m*s/deg] * derr [deg/s], in mN*m.
    return ((kp / 1000.0) * ((ref - meas) / 1000.0)
            + (kd / 1000.0) * ((vref - vmeas) / 1000.0)) * 1000.0


def test_seed_figures():
    assert C.TORQUE_PEAK_MNM == 152000
    assert C.TORQUE_CONT_MNM == 41900
    assert C.HARD_STOP_EXT_MDEG == -40000
    assert C.HARD_STOP_FLEX_MDEG == 130000
    # The thermal constants are the documented squares in (8 mN*m)^2 units.
    assert abs(C.THERMAL_E_CONT - (41900 / 8.0) ** 2) < 1
    assert C.THERMAL_E_TAPER == C.THERMAL_E_CONT - (1 << 22)
    assert C.THERMAL_TAU_MS == 1 << C.THERMAL_SHIFT


def test_p_control_hand_computed():
    c = Controller()
    # 1.5 N*m/deg * (10 - 3.2) deg = 10.2 N*m
    assert c.torque(L, 1500, 0, 10000, 0, 3200, 0) == 10200
    # 0.8 N*m/deg * (90 - 95.5) deg = -4.4 N*m (seated set point, pilot leaning back)
    assert c.torque(R, 800, 0, 90000, 0, 95500, 0) == -4400
    # P ignores rates entirely when kd == 0
    assert c.torque(L, 800, 0, 90000, 123456, 95500, -54321) == -4400
    # 0.333 N*m/deg * 1.5 deg = 0.4995 N*m
    assert c.torque(L, 333, 0, 1500, 0, 0, 0) == 500
    # sub-mN*m rounding, half away from zero: 0.333 mN*m -> 0, 0.999 -> 1, +-0.5 -> +-1
    assert c.torque(L, 333, 0, 1, 0, 0, 0) == 0
    assert c.torque(L, 333, 0, 3, 0, 0, 0) == 1
    assert c.torque(L, 500, 0, 1, 0, 0, 0) == 1
    assert c.torque(L, 500, 0, 0, 0, 1, 0) == -1
    assert c.torque(L, 1000, 0, 500, 0, 0, 0) == 500
    assert c.torque(L, 0, 0, 50000, 0, 0, 0) == 0


def test_pd_control_hand_computed():
    c = Controller()
    # 2 N*m/deg * 5.5 deg + 0.05 N*m*s/deg * (100 - 30) deg/s = 11 + 3.5 = 14.5 N*m
    assert c.torque(L, 2000, 50, 20500, 100000, 15000, 30000) == 14500
    # 1.2 * (-3) + 0.2 * (-40 - 25) = -3.6 - 13 = -16.6 N*m
    assert c.torque(R, 1200, 200, 7000, -40000, 10000, 25000) == -16600
    # opposing terms: 3 * 2 + 0.1 * (-50) = 6 - 5 = 1 N*m
    assert c.torque(L, 3000, 100, 2000, -50000, 0, 0) == 1000


def test_pd_matches_float_reference_over_ranges():
    c = Controller()
    x = 987654321
    n = 0
    while n < 600:
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        kp = x % 6000
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        kd = (x % 1500) if n % 3 else 0
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        ref = (x % 160000) - 37000
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        meas = ref + (x % 40001) - 20000
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        vref = (x % 600001) - 300000
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        vmeas = vref + (x % 200001) - 100000
        exp = _ref_torque_mnm(kp, kd, ref, vref, meas, vmeas)
        c.reset()
        got = c.torque(L, kp, kd, ref, vref, meas, vmeas)
        if abs(exp) < 150000 and -37000 < meas < 127000:
            assert abs(got - exp) <= 0.5 + 1e-6, (kp, kd, ref, vref, meas, vmeas, got, exp)
        n += 1


def test_saturation_at_peak():
    c = Controller()
    # 5 N*m/deg * 100 deg = 500 N*m -> 152 N*m
    assert c.torque(L, 5000, 0, 100000, 0, 0, 0) == 152000
    assert _leg_flags(c, L) & C.F_SATURATED
    c.reset()
    assert c.torque(R, 5000, 0, -30000, 0, 70000, 0) == -152000
    assert _leg_flags(c, R) & C.F_SATURATED
    assert not (_leg_flags(c, L) & C.F_SATURATED)
    # worst documented inputs still saturate correctly (no overflow, see docs/fixed-point.md)
    c.reset()
    assert c.torque(L, C.GAIN_MAX, C.GAIN_MAX, 128000, 10 ** 6, -360000, -10 ** 6) == 152000
    c.reset()
    assert c.torque(L, C.GAIN_MAX, C.GAIN_MAX, -38000, -10 ** 6, 110000, 10 ** 6) == -152000


def test_input_clamps_are_flagged():
    c = Controller()
    assert c.torque(L, -100, 0, 10000, 0, 0, 0) == 0          # negative gain -> 0
    assert _leg_flags(c, L) & C.F_INPUT_CLAMP
    # absurd rate measurement clamped to 1000 deg/s: 0.01 * (0 - 1000) = -10 N*m
    assert c.torque(L, 0, 10, 10000, 0, 10000, 5 * 10 ** 8) == -10000
    assert _leg_flags(c, L) & C.F_INPUT_CLAMP
    c.torque(L, 100, 10, 10000, 0, 10000, 0)
    assert not (_leg_flags(c, L) & C.F_INPUT_CLAMP)


def test_reference_clamped_into_envelope():
    c = Controller()
    flex = C.HARD_STOP_FLEX_MDEG - C.ENVELOPE_MARGIN_MDEG
    ext = C.HARD_STOP_EXT_MDEG + C.ENVELOPE_MARGIN_MDEG
    # Table 4.2 allows a 135 deg bent-forward angle: past the 130 deg stop -> clamped.
    assert c.torque(L, 1000, 0, 135000, 0, 120000, 0) == (flex - 120000)
    assert _leg_flags(c, L) & C.F_REF_FLEX
    assert c.torque(L, 1000, 0, -45000, 0, -30000, 0) == (ext + 30000)
    assert _leg_flags(c, L) & C.F_REF_EXT
    # A clamped reference keeps no velocity pointing further out: 0.1 * (0 - 0) = 0
    assert c.torque(L, 0, 100, 140000, 50000, 120000, 0) == 0
    # ... but velocity back inside the envelope is kept: 0.1 * (-50 - 0) = -5 N*m
    assert c.torque(L, 0, 100, 140000, -50000, 120000, 0) == -5000
    # Within the envelope nothing is flagged
    c.torque(L, 1000, 0, 100000, 0, 90000, 0)
    assert _leg_flags(c, L) & (C.F_REF_FLEX | C.F_REF_EXT) == 0
    # custom margin
    c2 = Controller(5000)
    assert c2.torque(R, 1000, 0, 130000, 0, 120000, 0) == 5000


def test_never_pushes_further_into_a_stop():
    c = Controller()
    flex = C.HARD_STOP_FLEX_MDEG - C.ENVELOPE_MARGIN_MDEG
    ext = C.HARD_STOP_EXT_MDEG + C.ENVELOPE_MARGIN_MDEG
    # Beyond the flexion envelope, moving away fast: the D term alone would push back toward
    # the stop (0.5 * (0 - -60) = +30 N*m vs P 1 * -1 = -1 N*m) -> zeroed.
    assert c.torque(L, 1000, 500, flex, 0, flex + 1000, -60000) == 0
    assert _leg_flags(c, L) & C.F_STOP_FLEX
    # Beyond the envelope, torque away from the stop is allowed: 1 * -2 = -2 N*m
    assert c.torque(L, 1000, 0, flex, 0, flex + 2000, 0) == -2000
    assert not (_leg_flags(c, L) & C.F_STOP_FLEX)
    # Extension side, mirrored
    assert c.torque(R, 1000, 500, ext, 0, ext - 1000, 60000) == 0
    assert _leg_flags(c, R) & C.F_STOP_EXT
    assert c.torque(R, 1000, 0, ext, 0, ext - 3000, 0) == 3000
    # Reading past the physical stop (stop deflection / encoder offset): pulling back out is
    # allowed: ref -60000 is clamped to the envelope, 5 * (-38 - -45) = +35 N*m.
    assert c.torque(R, 5000, 0, -60000, 0, -45000, 0) == 35000
    assert _leg_flags(c, R) & C.F_REF_EXT
    assert not (_leg_flags(c, R) & C.F_STOP_EXT)
    # ... but a reference/velocity combination pushing further out gives 0, not negative.
    assert c.torque(R, 100, 1000, -38000, 0, -45000, 50000) == 0


def test_thermal_sustained_overload_converges_to_continuous_rating():
    c = Controller()
    tau = C.THERMAL_TAU_MS
    # Independent I^2t model in floats: first-order low-pass of torque^2, time constant tau.
    a = 1.0 / tau
    e = 0.0
    max_e = 0.0
    max_after_tau = 0
    first = 0
    tq = 0
    n = 0
    while n < 3 * tau:
        # 1 N*m/deg * 60 deg = 60 N*m requested continuously
        tq = c.torque(L, 1000, 0, 60000, 0, 0, 0)
        if n == 0:
            first = tq
        if n >= tau and tq > max_after_tau:
            max_after_tau = tq
        e += a * (tq * tq - e)
        if e > max_e:
            max_e = e
        n += 1
    assert first == 60000
    # The RMS of what was commanded never exceeds the continuous rating (0.2 % quantisation).
    assert math.sqrt(max_e) <= 41900 * 1.002, math.sqrt(max_e)
    # Within one time constant the command has come down to the continuous rating ...
    assert max_after_tau <= 41900 * 1.01, max_after_tau
    # ... and settles there rather than far below (the motor may run at its rating).
    assert tq >= 41900 * 0.99, tq
    rms_last = math.sqrt(e)
    assert rms_last >= 41900 * 0.97, rms_last
    assert c.thermal_limit[L] < C.TORQUE_PEAK_MNM
    assert _leg_flags(c, L) & C.F_THERMAL
    assert _leg_flags(c, L) & C.F_SATURATED
    # The integer estimate tracks the float model.
    assert abs(c.rms_mnm(L) - rms_last) <= 0.01 * 41900, (c.rms_mnm(L), rms_last)
    # The other leg is untouched.
    assert c.thermal_limit[R] == C.TORQUE_PEAK_MNM
    assert c.thermal_e[R] == 0


def test_thermal_short_peak_bursts_allowed():
    c = Controller()
    # From cold, 150 N*m for half a second is delivered in full.
    n = 0
    while n < 500:
        assert c.torque(L, 5000, 0, 30000, 0, 0, 0) == 150000
        n += 1
    assert not (_leg_flags(c, L) & C.F_THERMAL)
    # Gait-like duty: 50 ms of 150 N*m every second (RMS 33.5 N*m) never derates.
    c.reset()
    cyc = 0
    while cyc < 8:
        k = 0
        while k < 1000:
            req = 30000 if k < 50 else 0
            tq = c.torque(R, 5000, 0, req, 0, 0, 0)
            assert tq == 5 * req, (cyc, k, tq)
            k += 1
        cyc += 1
    assert c.thermal_limit[R] == C.TORQUE_PEAK_MNM


def test_thermal_cools_down():
    c = Controller()
    n = 0
    while n < 2 * C.THERMAL_TAU_MS:
        c.torque(L, 1000, 0, 60000, 0, 0, 0)
        n += 1
    assert c.thermal_limit[L] <= 42000
    # Zero torque for 3 time constants: estimate decays by e**-3 -> back to full peak.
    n = 0
    while n < 3 * C.THERMAL_TAU_MS:
        c.torque(L, 0, 0, 0, 0, 0, 0)
        n += 1
    assert c.thermal_limit[L] == C.TORQUE_PEAK_MNM
    assert c.rms_mnm(L) < 41900 * 0.25


def _run_cases(c, cases):
    i = 0
    n = len(cases)
    acc = 0
    while i < n:
        k = cases[i]
        acc += c.torque(k[0], k[1], k[2], k[3], k[4], k[5], k[6])
        i += 1
    return acc


def test_torque_allocates_nothing():
    # Worst documented inputs on every path: saturation, envelopes, clamps, thermal taper.
    cases = (
        (0, C.GAIN_MAX, C.GAIN_MAX, 128000, 1000000, -360000, -1000000),
        (1, C.GAIN_MAX, C.GAIN_MAX, -38000, -1000000, 360000, 1000000),
        (0, C.GAIN_MAX, C.GAIN_MAX, 10 ** 9, 10 ** 9, -10 ** 9, -10 ** 9),
        (1, 10 ** 9, 10 ** 9, -10 ** 9, -10 ** 9, 10 ** 9, 10 ** 9),
        (0, -5, -5, 0, 0, 0, 0),
        (1, 1000, 500, 128000, 0, 129000, -60000),
        (0, 1000, 500, -38000, 0, -39000, 60000),
        (1, 1500, 0, 10000, 0, 3200, 0),
        (0, 2000, 50, 20500, 100000, 15000, 30000),
    )
    c = Controller()
    # Put leg 0 into the thermal taper band so that branch runs too.
    n = 0
    while n < 6000:
        c.torque(0, 1000, 0, 60000, 0, 0, 0)
        n += 1
    assert C.THERMAL_E_TAPER < c.thermal_e[0] or c.thermal_limit[0] < C.TORQUE_PEAK_MNM
    _run_cases(c, cases)   # warm-up (first call of a function may allocate on the 32-bit port)
    try:
        import gc

        mem = gc.mem_alloc
    except (ImportError, AttributeError):
        gc = None
        mem = None
    if gc is not None:
        gc.collect()
        gc.disable()
    m0 = mem() if mem else 0
    heap_lock()
    try:
        rep = 0
        while rep < 50:
            _run_cases(c, cases)
            rep += 1
    finally:
        heap_unlock()
    m1 = mem() if mem else 0
    if gc is not None:
        gc.enable()
    assert m1 == m0, m1 - m0
