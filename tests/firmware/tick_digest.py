# The first TICKS ticks of the default (walking) session with Loop.tick() under heap_lock(), and
# the running digest of every tick's outputs at checkpoints, so a runtime can be compared with
# CPython tick range by tick range (tests/host/test_three_runtimes.py, the emulated Cortex-M):
#
#   python|micropython tests/firmware/tick_digest.py STACK TICKS      STACK: loopback | drivers
#   -> digest stack=S ticks=N boot=B locked=N alloc_bytes=A state=F steps=K at=500:c,1000:c,...
#
# loopback: session.Session (the firmware on the loopback hardware); every step under the lock.
# drivers:  stub_hw.StubSession (the real drivers on the chip stubs), bring-up first; only
#           Loop.tick() under the lock, as in `make alloc-check`; boot ticks count as ticks.
# alloc_bytes: any allocation inside a locked tick raises MemoryError (reported as FAIL); in
# addition gc.mem_alloc() is read around every 64th tick (gc disabled, so nothing is freed).
import sys
import gc

if "." not in sys.path:
    sys.path.insert(0, ".")

from firmware.compat import heap_lock, heap_unlock, mem_alloc

CHECK_EVERY = 500


def run_loopback(n_ticks):
    from hil_bench.stand_ins.session import Session

    s = Session()
    marks = []
    alloc = 0
    n = 0
    gc.collect()
    gc.disable()
    while n < n_ticks:
        sample = (n & 63) == 0
        a0 = mem_alloc() if sample else 0
        heap_lock()
        try:
            s.step()
        finally:
            heap_unlock()
        if sample:
            alloc += mem_alloc() - a0
        n += 1
        if n % CHECK_EVERY == 0:
            marks.append("%d:%d" % (n, s.hw.checksum))
            gc.enable()
            gc.collect()
            gc.disable()
    gc.enable()
    return s, n, 0, alloc, marks, s.hw.checksum


def run_drivers(n_ticks):
    from hil_bench.stand_ins.stub_hw import StubSession

    s = StubSession(boot=False)
    loop = s.loop
    marks = []
    alloc = 0
    n = 0
    boot = -1
    gc.collect()
    gc.disable()
    while n < n_ticks:
        if boot < 0 and s.is_up():
            boot = n
            s.start_pilot(n)
        s.pre_tick()
        sample = (n & 63) == 0
        a0 = mem_alloc() if sample else 0
        heap_lock()
        try:
            loop.tick()
        finally:
            heap_unlock()
        if sample:
            alloc += mem_alloc() - a0
        s.post_tick()
        loop.background()   # may allocate, as on the board (BLE, SD, CAN bring-up)
        n += 1
        if n % CHECK_EVERY == 0:
            marks.append("%d:%d" % (n, s.checksum))
        if (n & 255) == 0:
            gc.enable()
            gc.collect()     # outside the tick: background garbage does not pile up
            gc.disable()
    gc.enable()
    return s, n, boot, alloc, marks, s.checksum


def main(argv):
    stack = argv[1] if len(argv) > 1 else "loopback"
    n_ticks = int(argv[2]) if len(argv) > 2 else 2000
    if stack not in ("loopback", "drivers"):
        print("usage: tick_digest.py loopback|drivers TICKS")
        return 2
    try:
        if stack == "loopback":
            s, n, boot, alloc, marks, h = run_loopback(n_ticks)
        else:
            s, n, boot, alloc, marks, h = run_drivers(n_ticks)
    except MemoryError as e:    # (the finally clauses have unlocked the heap already)
        print("digest stack=%s alloc_bytes=FAIL (allocation inside the tick)" % stack)
        sys.print_exception(e) if hasattr(sys, "print_exception") else None
        return 1
    print("digest stack=%s ticks=%d boot=%d locked=%d alloc_bytes=%d state=%d steps=%d at=%s "
          "checksum=%d" % (stack, n, boot, n, alloc, s.loop.fsm.state, s.loop.fsm.steps,
                           ",".join(marks), h))
    return 0


sys.exit(main(sys.argv))
