# The knee gate's kinematics kernel (firmware/kernels.py gate_eval) against its plain twin
# (firmware/control/knee_gate.py gate_eval_plain), and the twin against KneeGate.evaluate() as it
# was before the kernel (10.14), written here over lists.  Used by test_kernels.py (pytest, unix,
# wasm) and by perf_tick.py kernels (the emulated boards).
from array import array

from firmware.control import knee_gate as G
try:
    from tests.firmware.lcg import Lcg
except ImportError:      # the emulated boards import the case modules from their own folder
    from lcg import Lcg


def reference(meas, g):
    # KneeGate.evaluate() as it was before the kernel (10.14), over attributes and lists: the
    # results in K_* order and the feet-up bits (knee_gate.feet_up's test)
    pitch = meas[4]
    lt, ls = g[0], g[1]
    heel = g[2] * 220 // 1000
    toe = g[2] - heel
    com = 678 * ((g[3] * G.sin_q15(pitch)) >> 15)
    ankle_x = [0, 0]
    low_z = [0, 0]
    for leg in range(2):
        at = meas[leg] - pitch
        ash = at - meas[2 + leg]
        st = G.sin_q15(at)
        ss = G.sin_q15(ash)
        kx = (lt * st) >> 15
        kz = -((lt * G.cos_q15(at)) >> 15)
        ax = kx + ((ls * ss) >> 15)
        az = kz - ((ls * G.cos_q15(ash)) >> 15)
        ankle_x[leg] = ax
        tz = az + ((toe * ss) >> 15)
        hz = az - ((heel * ss) >> 15)
        low_z[leg] = tz if tz < hz else hz
        com += 100 * ((lt * 433 // 1000 * st) >> 15)
        com += 61 * (kx + ((ls * 606 // 1000 * ss) >> 15))
    com_x = com // 1000
    d = ankle_x[0] - ankle_x[1]
    share = [500, 500]
    lift = [0, 0]
    for leg in range(2):
        other = 1 - leg
        lift[leg] = low_z[leg] - low_z[other]
        if d >= 80 or d <= -80:
            s = (com_x - ankle_x[other]) * 1000 // (ankle_x[leg] - ankle_x[other])
            share[leg] = 0 if s < 0 else (1000 if s > 1000 else s)
    up = (1 if lift[0] >= 5 else 0) | (2 if lift[1] >= 5 else 0)
    return ankle_x + low_z + [com_x] + share + lift, up


def gate_cases(n, seed=11):
    """n (meas, lengths) cases for gate_eval: walking angles, and every third one anywhere in
    +-360 deg (the wraps of sin_q15), lengths of 0.3-0.6 m segments."""
    rng = Lcg(seed)
    for i in range(n):
        meas = array("i", [0] * 16)
        for j in range(5):
            meas[j] = rng.span(-360000, 360000) if i % 3 == 0 else rng.span(-60000, 60000)
        g = array("i", [rng.span(300, 600), rng.span(350, 650), rng.span(150, 300),
                        rng.span(300, 700)])
        yield meas, g


def compare(n, seed, kern):
    """n cases: the twin against reference(), and kern (the viper kernel, or None) against
    both.  Returns (cases, mismatches)."""
    bad = 0
    k = 0
    for meas, g in gate_cases(n, seed):
        want, up = reference(meas, g)
        ka = array("i", [-9] * G.K_WORDS)
        ok = G.gate_eval_plain(meas, g, ka, G._SIN) == up and list(ka[:G.K_SCRATCH]) == want
        if kern is not None:
            kb = array("i", [-9] * G.K_WORDS)
            ok = ok and kern(meas, g, kb, G._SIN) == up and list(kb[:G.K_SCRATCH]) == want
        bad += not ok
        k += 1
    return k, bad
