# The AS5048A common-path kernel (firmware/kernels.py enc_read) against its plain twin
# (firmware/drivers/as5048a.py enc_read_plain), and the plain twin against a reference written
# from the fact sheet and the driver's documented rules that shares no code with it (a
# popcount for the parity, fixed.counts_to_mdeg for the angle).  Used by test_kernels.py
# (pytest, unix, wasm) and by perf_tick.py kernels (the emulated boards, which have no pytest).
#
# Each case is a state (every word at random within its range, or at an edge: age at the stale
# limit and at the cap, the frozen counter just below FROZEN_AFTER and at it, every diag bit,
# busy, not primed, a DIAG read due, counts at the +-180 degree wrap, both signs) and one MISO
# word (even parity mostly; odd parity, EF, count 0 at times).  Half the cases carry the state of
# the case before, with the same word more often than not, as a tick does.
from array import array

from firmware.drivers import as5048a as A
from firmware import fixed as FX
try:
    from tests.firmware.lcg import Lcg
except ImportError:      # the emulated boards import the case modules from their own folder
    from lcg import Lcg


class Bus:
    """cs.value / write_readinto stand-ins: the MISO word is `word`; every call is logged as a
    number (cs level 0/1, 2 + the frame sent for a transfer)."""

    def __init__(self):
        self.word = 0
        self.log = []
        self.rx = bytearray(2)
        self.t = (self.cs, self.wr, bytearray(b"\xff\xff"), self.rx)

    def cs(self, v):
        self.log.append(v)

    def wr(self, tx, rx):
        self.log.append(2 + ((tx[0] << 8) | tx[1]))
        rx[0] = self.word >> 8
        rx[1] = self.word & 0xFF


def _popcount(w):
    n = 0
    while w:
        n += w & 1
        w >>= 1
    return n


def reference(s, rx, bus):
    """enc_read's contract, written from the driver's rules (docs/drivers/as5048a.md) in the
    plainest terms; s is a list of the state words.  Returns the result and the path taken
    (bits for compare()'s coverage)."""
    s[A.S_FLAGS] &= ~(A.F_PARITY | A.F_ERROR_FLAG | A.F_LINE | A.F_BUSY)
    if s[A.S_BUSY] or not s[A.S_PRIMED] or s[A.S_LEFT] == 0:
        return -2, 1 << (0 if s[A.S_BUSY] else 1 if not s[A.S_PRIMED] else 2)
    s[A.S_LEFT] -= 1
    bus[0](0)
    bus[1](bus[2], bus[3])
    bus[0](1)
    w = rx[0] * 256 + rx[1]
    if _popcount(w) % 2:
        return -3, 1 << 3
    if w & 0x4000:
        return -3, 1 << 4
    c = w % 16384
    if c == 0:
        return -3, 1 << 5
    if s[A.S_FLAGS] & (A.F_DIAG_OCF | A.F_DIAG_COF | A.F_NO_DIAG):
        path = 1 << 6
        if s[A.S_AGE] < _AGE_CAP:
            s[A.S_AGE] += 1
        else:
            path |= 1 << 7
        if s[A.S_AGE] > A.STALE_AFTER:
            s[A.S_FLAGS] |= A.F_STALE
            path |= 1 << 8
        return -1, path
    if c == s[A.S_COUNT]:
        path = 1 << 9
        if s[A.S_SAME] < A.FROZEN_AFTER:
            s[A.S_SAME] += 1
            if s[A.S_SAME] == A.FROZEN_AFTER:
                s[A.S_FROZEN] += 1
                s[A.S_FLAGS] |= A.F_FROZEN
                path |= 1 << 10
        else:
            path |= 1 << 11
    else:
        s[A.S_SAME] = 0
        s[A.S_FLAGS] &= ~A.F_FROZEN
        s[A.S_COUNT] = c
        a = FX.counts_to_mdeg(c, s[A.S_ZERO])
        if s[A.S_SIGN] < 0 and a != -180000:
            a = -a
        s[A.S_MDEG] = a
        d = (c - s[A.S_ZERO]) % 16384
        path = 1 << (12 if d == 8192 else 13 if d > 8192 else 14)
        if a == -180000 and s[A.S_SIGN] < 0:
            path |= 1 << 15
    s[A.S_AGE] = 0
    s[A.S_FLAGS] &= ~A.F_STALE
    return c, path


_AGE_CAP = 0x3FFFFFF
_FLAG_BITS = (A.F_PARITY, A.F_ERROR_FLAG, A.F_LINE, A.F_STALE, A.F_FROZEN, A.F_BUSY,
              A.F_DIAG_OCF, A.F_DIAG_COF, A.F_DIAG_MAGNET_HIGH, A.F_DIAG_MAGNET_LOW, A.F_NO_DIAG)


def _pick(rng, edges, n):
    # an edge value one time in three, else a random value below n
    if rng.below(3) == 0:
        return edges[rng.below(len(edges))]
    return rng.below(n)


def _state(rng, s, word):
    f = 0
    for b in _FLAG_BITS:
        if rng.below(3) == 0:
            f |= b
    if rng.below(3) == 0:
        f &= ~(A.F_DIAG_OCF | A.F_DIAG_COF | A.F_NO_DIAG)   # valid diag more often
    s[A.S_FLAGS] = f
    r = rng.below(4)
    s[A.S_COUNT] = (word & 0x3FFF) if r < 2 else -1 if r == 2 else rng.below(16384)
    s[A.S_MDEG] = rng.below(360001) - 180000
    s[A.S_AGE] = _pick(rng, (0, 4, 5, 6, _AGE_CAP - 1, _AGE_CAP), 100)
    s[A.S_LEFT] = _pick(rng, (0, 1, 49, 0x3FFFFFFF), 50)
    s[A.S_PRIMED] = 0 if rng.below(8) == 0 else 1
    s[A.S_BUSY] = 1 if rng.below(8) == 0 else 0
    s[A.S_SAME] = _pick(rng, (0, 1, 498, 499, 500), 501)
    s[A.S_ZERO] = _pick(rng, (0, 1, 8191, 8192, 8193, 16383), 16384)
    s[A.S_SIGN] = -1 if rng.below(2) else 1
    s[A.S_FROZEN] = rng.below(1000)


def _word(rng, zero):
    r = rng.below(16)
    if r == 0:
        c = 0
    elif r < 4:
        c = (zero + 8192 + rng.below(3) - 1) & 0x3FFF      # the +-180 degree wrap
    else:
        c = rng.below(16384)
    w = c
    if rng.below(8) == 0:
        w |= 0x4000                                      # EF
    if _popcount(w) % 2:
        w |= 0x8000                                      # even parity
    if rng.below(10) == 0:
        w ^= 1 << rng.below(16)                          # one bit flipped: odd parity
    return w


def compare(n, seed, kern, check_reference=True):
    """n cases through kern and enc_read_plain (and the reference): counts of cases, of
    mismatches, and the union of the reference's path bits (coverage)."""
    rng = Lcg(seed)
    ba = Bus()
    bb = Bus()
    sa = array("i", [0] * A.S_WORDS)
    sb = array("i", [0] * A.S_WORDS)
    word = 0
    bad = 0
    seen = 0
    for i in range(n):
        if i == 0 or rng.below(2) == 0:
            word = _word(rng, rng.below(16384))
            _state(rng, sa, word)
            if rng.below(4) == 0:
                word = _word(rng, sa[A.S_ZERO])
        elif rng.below(3) == 0:
            word = _word(rng, sa[A.S_ZERO])
        for k in range(A.S_WORDS):
            sb[k] = sa[k]
        ref = list(sa)
        for b in (ba, bb):
            b.word = word
            b.log = []
            b.rx[0] = 0xA5
            b.rx[1] = 0x5A
        ra = kern(sa, ba.rx, ba.t)
        rb = A.enc_read_plain(sb, bb.rx, bb.t)
        ok = ra == rb and list(sa) == list(sb) and ba.log == bb.log and ba.rx == bb.rx
        if check_reference:
            br = Bus()
            br.word = word
            br.rx[0] = 0xA5
            br.rx[1] = 0x5A
            rr, path = reference(ref, br.rx, br.t)
            seen |= path
            ok = ok and rr == rb and ref == list(sb) and br.log == bb.log
        if not ok:
            bad += 1
    return n, bad, seen


def every_word(kern):
    """Every MISO word through kern and enc_read_plain from a primed, valid state with no count
    yet: the result must be the frame fields' verdict (FS §2/§3: R_BAD_WORD for odd parity, EF
    or count 0, else the count) and both sides must leave the same state.  (cases, mismatches)"""
    ba = Bus()
    bb = Bus()
    sa = array("i", [0] * A.S_WORDS)
    sb = array("i", [0] * A.S_WORDS)
    bad = 0
    for w in range(0x10000):
        for s in (sa, sb):
            for k in range(A.S_WORDS):
                s[k] = 0
            s[A.S_COUNT] = -1
            s[A.S_LEFT] = 10
            s[A.S_PRIMED] = 1
            s[A.S_SIGN] = 1
            s[A.S_ZERO] = 77
        ba.word = w
        bb.word = w
        ba.log = []
        bb.log = []
        if _popcount(w) % 2 or w & 0x4000 or w & 0x3FFF == 0:
            want = A.R_BAD_WORD
        else:
            want = w & 0x3FFF
        ra = kern(sa, ba.rx, ba.t)
        rb = A.enc_read_plain(sb, bb.rx, bb.t)
        if ra != want or rb != want or list(sa) != list(sb) or ba.log != bb.log:
            bad += 1
    return 0x10000, bad
