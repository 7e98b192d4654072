# The supervisor's check kernels (firmware/kernels.py sup_pre / sup_post) against their plain
# twins (firmware/control/supervisor.py pre_checks_plain / post_checks_plain) on random ticks,
# each side with its own state array carried from tick to tick.  Used by test_kernels.py (pytest,
# unix, wasm) and by perf_tick.py kernels (the emulated boards, which have no pytest).
#
# The inputs walk like a session and break like one: hip angles that drift, jump and leave the
# plausible range, drive positions that follow the hip with an offset and then disagree, drive
# torques that follow the commands or not, sensor flags that stay set for a while (so that the
# debouncers run out), overruns, battery values out of range, every FSM state, latched trips or
# none, and the reset's clear.  Drive positions and torques stay within +-2**30, as can_drive
# bounds them (the word ranges of pre_checks_plain); hip, pitch, battery and tick-time words
# take any int32 value at times.
from array import array

from firmware.control import supervisor as S
from firmware.control import loop as L
try:
    from tests.firmware.lcg import Lcg
except ImportError:      # the emulated boards import the case modules from their own folder
    from lcg import Lcg


# The layout words this file touches (supervisor.py _S_*, _L_*: MicroPython drops underscore
# consts from the module, so they are repeated here; test_kernels checks them on CPython).
LAYOUT = {"_S_ST": 0, "_S_ENV_LO": 1, "_S_ENV_HI": 2, "_S_LOCK_LIM": 3, "_S_TRIPS": 4,
          "_S_RAW": 5, "_S_NOTE": 14, "_S_SEEN": 15, "_S_POST_LIVE": 16, "_S_USE_DRIVE": 17,
          "_S_OV_N": 23, "_S_PST": 27, "_S_SWING": 28, "_S_LEG": 32, "_S_LEGW": 16,
          "_S_WORDS": 80, "_L_JUMPS": 2, "_L_XC_MS": 7, "_L_TQF_MS": 9, "_L_TRACK_MS": 10,
          "_L_ENV_MS": 11, "_L_LOCK_MS": 12, "_L_REF_OK": 14, "_L_SAT_MS": 15}
_S_ST = 0
_S_ENV_LO = 1
_S_ENV_HI = 2
_S_LOCK_LIM = 3
_S_TRIPS = 4
_S_RAW = 5
_S_NOTE = 14
_S_SEEN = 15
_S_POST_LIVE = 16
_S_USE_DRIVE = 17
_S_OV_N = 23
_S_PST = 27
_S_SWING = 28
_S_LEG = 32
_S_LEGW = 16
_S_WORDS = 80
_CLEARED = (2, 7, 10, 11, 9, 15, 12, 14)   # _L_JUMPS, _XC_MS, _TRACK_MS, _ENV_MS, _TQF_MS,
#                                            _SAT_MS, _LOCK_MS, _REF_OK: what _clear() zeroes
_FLAG_BITS = 23
_ACTIVE_STATES = (1, 3, 4, 6, 7, 9, 10, 11)          # SF_* occupy bits 0..22
_WILD = (0x7FFFFFFF, -0x80000000, -1, 0, 135001, -45001, 135000, -45000)


def _clear(s):
    # Supervisor._clear()'s words
    for i in (_S_SEEN, _S_USE_DRIVE, _S_POST_LIVE, _S_OV_N):
        s[i] = 0
    for leg in range(2):
        b = _S_LEG + leg * _S_LEGW
        for o in _CLEARED:
            s[b + o] = 0


def compare(n, seed, pre_k, post_k):
    """n ticks of pre + post through the plain twins and through (pre_k, post_k).  Returns
    (ticks compared, ticks on which a result, meas, out or a state word differed, bits of
    the trip conditions seen: how much of the checks the inputs reached)."""
    rng = Lcg(seed)
    sides = []
    for _ in range(2):
        sides.append((array("i", [0] * _S_WORDS), array("i", [0] * L.N_MEAS),
                      array("i", [0] * L.N_OUT)))
    hip = [1000, 20000]
    ref = [1000, 20000]
    offs = [7000, -123456]
    taus = [0] * 16
    bad = 0
    seen = 0
    block = None
    for t in range(n):
        if t % 64 == 0:
            # a scenario for the next 64 ticks; state, flags and pitch for ~256 ticks
            if block is None or rng.below(4) == 0:
                st = rng.below(13)
                runaway = rng.below(3) == 0                          # reference far off
                if runaway:
                    st = _ACTIVE_STATES[rng.below(len(_ACTIVE_STATES))]
                bias = rng.span(-6000, 6000) if rng.below(2) else 0  # drive vs encoder
                pitch = rng.span(-70000, 70000)
                sticky = 0                                           # flags that stay set
                if rng.below(3) == 0:
                    sticky = 1 << rng.below(_FLAG_BITS)
                    if rng.below(2):
                        sticky |= 1 << rng.below(_FLAG_BITS)
            block = (st,
                     0 if rng.below(3) else rng.below(0x8000),       # trips latched before
                     rng.span(-30000, 10000), rng.span(40000, 90000),  # envelope
                     rng.span(0, 700),                                # knee-lock limit
                     S.W_PARAMS if rng.below(4) == 0 else 0,
                     sticky,
                     rng.below(4),                                    # mode: 0 calm .. 3 wild
                     (0x01 if rng.below(3) == 0 else 0) | (0x100 if rng.below(3) == 0 else 0),
                     rng.below(4))                                    # knees read locked
            if rng.below(6) == 0:
                for s, _m, _o in sides:
                    _clear(s)
        st, trips, env_lo, env_hi, lock_lim, note, sticky, mode, ctl, kl = block
        # --- inputs ------------------------------------------------------------------------
        m = [0] * L.N_MEAS
        o = [0] * L.N_OUT
        for leg in range(2):
            hip[leg] += rng.span(-1500, 1500) + (40000 - hip[leg]) // 128
            a = hip[leg]
            r = rng.below(32)
            if mode and r == 0:
                a += rng.span(-50000, 50000)            # a jump
            elif mode >= 2 and r == 1:
                a = _WILD[rng.below(len(_WILD))]        # out of range / edge words
            elif mode == 3 and r == 2:
                a = rng.i32()
            m[L.M_HIP_L + leg] = a
            d = hip[leg] + offs[leg] + rng.span(-500, 500)
            if mode >= 1 and (t >> 6) & 1 == leg:
                d += bias                              # drive and encoder disagree
            if mode == 3 and r == 3:
                d = rng.span(-(1 << 30), 1 << 30)
            m[L.M_DRV_POS_L + leg] = d
            tq = taus[leg * 8 + (t - 3) % 8] + rng.span(-3000, 3000)
            if mode and rng.below(8) == 0:
                tq += rng.span(-200000, 200000)        # not following / beyond the drive's max
            if mode == 3 and r == 4:
                tq = rng.span(-(1 << 30), 1 << 30)
            m[L.M_DRV_TQ_L + leg] = tq
            ref[leg] += rng.span(-700, 700)
            if mode and rng.below(16) == 0:
                ref[leg] += rng.span(-60000, 60000)    # a reference step / runaway
            if ref[leg] > 200000 or ref[leg] < -200000:
                ref[leg] = hip[leg]
            if runaway and leg == 0:
                ref[leg] = hip[leg] + 60000            # a runaway: tracking lost
            o[L.O_REF_L + leg] = ref[leg]
            tau = rng.span(-152000, 152000)
            taus[leg * 8 + t % 8] = tau
            o[L.O_TAU_L + leg] = tau
        sf = sticky
        if rng.below(4) == 0 and not runaway:
            sf |= 1 << rng.below(_FLAG_BITS)       # a flag for one tick
        m[L.M_SENSOR_FLAGS] = sf
        m[L.M_PITCH] = pitch + rng.span(-5000, 5000) if mode != 3 else rng.i32()
        m[L.M_KNEE_LOCKED] = kl if rng.below(8) else rng.below(4)
        us = rng.span(300, 990)
        if mode and rng.below(6) == 0:
            us = rng.span(900, 2600)
        elif mode == 3 and rng.below(16) == 0:
            us = rng.i32()
        m[L.M_TICK_US] = us
        m[L.M_BATTERY_PCT] = rng.span(-2, 100) if mode != 3 else rng.i32()
        m[L.M_BATT_TEMP] = rng.span(-300, 700) if mode != 3 else rng.i32()
        o[L.O_KNEE_CMD] = rng.below(4)
        pst = st if rng.below(4) else rng.below(13)
        swing = rng.below(2)
        # --- both sides ----------------------------------------------------------------------
        res = []
        for side in range(2):
            s, meas, out = sides[side]
            for i in range(L.N_MEAS):
                meas[i] = m[i]
            for i in range(L.N_OUT):
                out[i] = o[i]
            s[_S_ST] = st
            s[_S_ENV_LO] = env_lo
            s[_S_ENV_HI] = env_hi
            s[_S_LOCK_LIM] = lock_lim
            s[_S_TRIPS] = trips
            s[_S_NOTE] = note
            f_pre = S.pre_checks_plain if side == 0 else pre_k
            f_post = S.post_checks_plain if side == 0 else post_k
            r1 = f_pre(meas, out, s, S._K)
            s[_S_PST] = pst
            s[_S_SWING] = swing
            r2 = f_post(out, s, S._K, ctl)
            res.append((r1, r2))
        (sa, ma, oa), (sb, mb, ob) = sides
        seen |= sa[_S_RAW] | sa[_S_POST_LIVE]
        if res[0] != res[1] or list(sa) != list(sb) or list(ma) != list(mb) or list(oa) != list(ob):
            bad += 1
    return n, bad, seen
