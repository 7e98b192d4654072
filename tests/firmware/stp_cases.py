# The clutch poll kernel (firmware/kernels.py stp_poll) against its plain twin
# (firmware/drivers/stepper.py poll_plain): two drivers on the same scripted replies (a pool of
# quiet, moving, stalled, all-ones and all-zero replies chosen by an LCG) and the same commands,
# every state word compared after every poll.  Used by test_stepper.py (pytest, unix, wasm) and
# by perf_tick.py kernels (the emulated boards).
from firmware.drivers import stepper as S


class ScriptedSpi:
    """write_readinto answers from a reply pool chosen by an LCG (both drivers see the same)."""

    POOL = (
        b"\x28\x00\x00\x06\x00", b"\x28\x80\x0a\x00\x00", b"\x28\x00\x00\x06\x00",
        b"\x28\x80\x0a\x00\x00", b"\x08\x00\x00\x04\x00", b"\x28\x84\x0a\x01\x23",
        b"\x2a\x80\x0a\x00\x00", b"\x29\x00\x00\x06\x00", b"\x28\x00\x00\x06\x40",
        b"\x28\x81\x0a\x00\x10", b"\xff\xff\xff\xff\xff", b"\x00\x00\x00\x00\x00",
        b"\x28\x82\x0a\x00\x00", b"\x20\x00\x00\x02\x00", b"\x28\x90\x0a\x00\x00",
    )

    def __init__(self, seed):
        self.s = seed

    def write_readinto(self, w, r):
        self.s = (self.s * 1103515245 + 12345) & 0x7FFFFFFF
        k = (self.s >> 16) % 40
        src = self.POOL[k] if k < len(self.POOL) else self.POOL[k & 3]   # mostly quiet
        for i in range(5):
            r[i] = src[i]


class Pin:
    def value(self, v=None):
        return 1


def run(a, b, n, before_b=None, names=None):
    """The same LCG script of commands and polls on drivers a and b (each on its own
    _ScriptedSpi of the same seed, lock/unlock/clear_seen/write_reg in between); the state
    compared after every poll: the attributes `names`, else every word of _s and the quiet
    replies.  before_b(b) runs before each of b's polls.  Returns the mismatches and how many
    of a's polls took the quiet-reply shortcut."""
    for d in (a, b):
        d.init(True)
    rng = 12345
    hits = 0
    bad = 0
    for i in range(n):
        rng = (rng * 1103515245 + 12345) & 0x7FFFFFFF
        act = (rng >> 16) % 97
        for d in (a, b):
            if act == 0:
                d.lock()
            elif act == 1:
                d.unlock()
            elif act == 2:
                d.clear_seen()
            elif act == 3:
                d.write_reg(S.XACTUAL, 0)
        if before_b is not None:
            before_b(b)
        qf = a._qf_rs if a._pending == S.RAMP_STAT else a._qf_ds
        hits += qf == a.flags
        a.poll()
        b.poll()
        if names is not None:
            for name in names:
                assert getattr(a, name) == getattr(b, name), (i, name)
        elif list(a._s) != list(b._s) or a._q != b._q:
            bad += 1
    return bad, hits


def compare(n, seed):
    """n polls, the kernel where the runtime has one (TMC5130's default) against the twin.
    Returns (polls, mismatches, quiet-reply shortcuts taken)."""
    a = S.TMC5130(ScriptedSpi(seed), Pin())
    b = S.TMC5130(ScriptedSpi(seed), Pin())
    b._poll = S.poll_plain
    bad, hits = run(a, b, n)
    return n, bad, hits
