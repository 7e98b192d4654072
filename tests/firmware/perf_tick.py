# `make bench`, runtime side: timing of Loop.tick() and friends.  Runs under the MicroPython unix
# port (the reference) and CPython (comparison); hil_bench/perf.py orchestrates and aggregates.
#
#   micropython tests/firmware/perf_tick.py MODE [REPEATS]   MODE: ticks | profile | background | calib
#
# Prints one line "PERF {json}".  Methods (docs/performance.md "Method"):
#   ticks       the default scripted session on the drivers stack (stub_hw: real drivers on
#               byte-level chip stubs) and on the loopback stack, REPEATS times each; every
#               Loop.tick() timed with time.ticks_us() (1 us resolution), under heap_lock() on
#               MicroPython.  Per repeat: percentiles; over repeats: the per-tick minimum (the
#               session is deterministic, so that is tick k's cost without preemption).  The stubs'
#               share of each tick is removed with a cost model: the cost of one bus transaction
#               of each kind on the stubs (microbenchmarked first, minus the cost of the same
#               number of native calls, so the firmware keeps its own call overhead) times the
#               per-tick transaction counts the fake buses keep anyway.
#   profile     the same session with the loop's / DriverHw's stored bound methods replaced by
#               timing wrappers: mean us per stage and per driver, stub share removed the same way.
#   background  worst single background() call, gait.build() and stage_params() after a
#               parameter push, allocation per tick and heap high-water.
#   calib       misc_pystone: a fixed integer / attribute / call / array workload, for rescaling.
#   kernels     each viper kernel against its plain twin on this runtime: [cases, mismatches]
#               (the emulated boards' bit-for-bit check; test_kernels.py does it under pytest).
#   residue     the cost model's error per driver call (IMU poll, resting clutch poll, encoder
#               read): the model's firmware share against the same calls on a null bus.
#   logparts    the log stage and its parts (DriverHw.log, SdLog.append, the kernels) timed alone
#               on a booted session, ns per call (docs/performance.md 10.11).
#   glue        DriverHw.read()'s own cost per call, its child calls swapped for native no-ops
#               (no profile wrappers or proxies): the figure of docs/performance.md 10.10.
#   clock       consecutive ticks_us() reads: steps back and jumps (the qemu port's SysTick race).
#
# A last argument "plain" runs with the viper kernels switched off (firmware/kernels.py): the
# plain twins only, as on the WebAssembly port, so the kernels' gain is measured in one run.
#
# "short" (after MODE [REPEATS]) is the measurement path for one change at a time on the
# emulated MCU (a few minutes instead of ~19): SHORT_SESSION below (seated -> bent -> standing
# -> first step -> 3 continuous steps -> split stance, about 9 000 ticks: chair, transition,
# static and walking ticks, IMU packets, clutch moves), drivers stack only, no loopback run.
#   python -m hil_bench.mcu run PYBV11-3M tests.firmware.perf_tick ticks 1 short
import sys
import gc
from array import array

if "." not in sys.path:
    sys.path.insert(0, ".")
try:
    import json
except ImportError:  # pragma: no cover
    import ujson as json

import firmware.compat

if sys.argv[-1] == "plain":
    firmware.compat.HAVE_VIPER = False   # before any module that picks a kernel is imported

from firmware.compat import ticks_us, ticks_diff, IS_MICROPYTHON, HAVE_VIPER
from firmware import kernels as K
from firmware import params as P
from firmware.control import gait
from firmware.drivers import as5048a as ENC
from hil_bench.stand_ins.stub_hw import StubSession, imu_packet, PITCH_MDEG
from hil_bench.stand_ins.session import Session
from hil_bench.stand_ins.scripted_pilot import DEFAULT_SESSION, ANY
from firmware.control import fsm as F
from firmware.control.loop import EV_FWD_PRESS, EV_FWD_RELEASE

try:
    import micropython

    _lock = micropython.heap_lock
    _unlock = micropython.heap_unlock
except (ImportError, AttributeError):
    def _lock():
        return 0

    def _unlock():
        return 0

IMU_PKT = imu_packet(PITCH_MDEG)
MAX_TICKS = 120000
MIN_TICKS = 20000

# The short measurement session ("short"): every kind of tick of the default session but the
# sit-down, in about a quarter of its ticks.
SHORT_SESSION = (
    (F.SEATED, 100, EV_FWD_PRESS, 0),
    (ANY, 50, EV_FWD_RELEASE, 0),
    (F.BENT_FORWARD, 100, EV_FWD_PRESS, 0),
    (ANY, 50, EV_FWD_RELEASE, 0),
    (F.STANDING, 200, EV_FWD_PRESS, 0),
    (ANY, 50, EV_FWD_RELEASE, 0),
    (F.STATIC_SPLIT_STANCE, 200, EV_FWD_PRESS, 0),
    (F.SINGLE_STANCE, 0, EV_FWD_RELEASE, 4),
    (F.STATIC_SPLIT_STANCE, 200, 0, 0),   # end marker
)
SESSION = DEFAULT_SESSION


def _min_ticks():
    return MIN_TICKS if SESSION is DEFAULT_SESSION else 0


def runtime_name():
    if not IS_MICROPYTHON:
        return "cpython-%d.%d" % (sys.version_info[0], sys.version_info[1])
    return "micropython-wasm32" if sys.maxsize < (1 << 32) else "micropython-unix"


def summary(values):
    """p50 / p90 / p99 / max / mean of a sequence of numbers (nearest-rank percentiles).  A list
    is sorted in place, anything else copied once: in the 2 MiB heap of the background figures
    sorted()'s growing copy may not fit."""
    if isinstance(values, list):
        v = values
    else:
        v = [0] * len(values)     # one exact-size allocation (a growing list needs twice that)
        for i in range(len(values)):
            v[i] = values[i]
    v.sort()
    n = len(v)
    if n == 0:
        return {"n": 0}

    def q(p):
        k = int(p * n + 0.999999) - 1
        return v[min(max(k, 0), n - 1)]

    return {"n": n, "p50": q(0.50), "p90": q(0.90), "p99": q(0.99), "max": v[-1],
            "mean": sum(v) / n, "pct": [q(k / 100) for k in range(1, 101)]}


# ------------------------------------------------------------------ stub cost model
TRIALS = 7   # microbenchmarks: the minimum over trials (robust against a busy machine)


def _loop_cost_ns(fn, n):
    best = None
    for _ in range(TRIALS):
        t0 = ticks_us()
        fn(n)
        d = ticks_diff(ticks_us(), t0) * 1000 // n
        if best is None or d < best:
            best = d
    return best


def _min_trials(fn, n):
    best = None
    for _ in range(TRIALS):
        r = fn(n)
        if best is None or r < best:
            best = r
    return best


def stub_costs(n=2000):
    """ns per operation spent inside the stand-ins, per kind of bus operation.  Measured on a
    session that is up (drives operational), each minus the same calls into native methods."""
    s = StubSession()
    s.run(300)
    b = s.board
    c1 = [].count          # native bound method, 1 argument (like Pin.value(v))
    c2 = {}.get            # native bound method, 2 arguments (like SPI.write_readinto(w, r))
    rx2 = bytearray(2)
    tx2 = bytearray(b"\xff\xff")
    rx5 = bytearray(5)
    tx5 = bytearray(b"\x35\x00\x00\x00\x00")
    tx3 = bytearray(b"\xf2\x00\x00")
    rx3 = bytearray(3)
    tx29 = bytearray(29)
    tx29[0] = 0xF4
    rx29 = bytearray(29)

    def native3(k):
        x = rx2
        for _ in range(k):
            c1(0)
            c2(0, x)
            c1(1)

    def native1(k):
        for _ in range(k):
            c1(0)

    def native2(k):
        x = rx2
        for _ in range(k):
            c2(0, x)

    def txn(cs, wr, t, r):
        def f(k):
            for _ in range(k):
                cs(0)
                wr(t, r)
                cs(1)
        return f

    st = b.imu
    st._head = 0           # an empty FIFO (the session may have left part of a packet in it)
    st._n = 0
    base3 = _loop_cost_ns(native3, n)
    base1 = _loop_cost_ns(native1, n)
    base2 = _loop_cost_ns(native2, n)
    enc = _loop_cost_ns(txn(b.enc_cs[0].value, b.enc_spi.write_readinto, tx2, rx2), n) - base3
    stp = _loop_cost_ns(txn(b.stp_cs[0].value, b.stp_spi.write_readinto, tx5, rx5), n) - base3
    imu3 = _loop_cost_ns(txn(b.imu_cs.value, b.imu_spi.write_readinto, tx3, rx3), n) - base3
    imu29 = _loop_cost_ns(txn(b.imu_cs.value, b.imu_spi.write_readinto, tx29, rx29), n) - base3
    imu_byte = (imu29 - imu3) // 26
    imu_txn = imu3 - 3 * imu_byte
    # A FIFO byte that pops a packet byte costs the stub more than one read from an empty FIFO
    # (the 29-byte burst above): the extra per popped byte, from bursts that each read one
    # whole packet pushed (untimed) before it.  Without it ~60 k instructions per DMP packet
    # of the stub's work stayed in the firmware share (docs/performance.md §10.7).
    pkt = b.imu_pkt
    imu_cs = b.imu_cs.value
    imu_wr = b.imu_spi.write_readinto

    def pops_timed(k):
        tot = 0
        for _ in range(k):
            st.push(pkt, 28)
            t0 = ticks_us()
            imu_cs(0)
            imu_wr(tx29, rx29)
            imu_cs(1)
            tot += ticks_diff(ticks_us(), t0)
        return tot

    def empty_burst_timed(k):
        tot = 0
        for _ in range(k):
            t0 = ticks_us()
            imu_cs(0)
            imu_wr(tx29, rx29)
            imu_cs(1)
            tot += ticks_diff(ticks_us(), t0)
        return tot

    imu_pop = (_min_trials(pops_timed, n) - _min_trials(empty_burst_timed, n)) * 1000 // (n * 28)
    # CAN: RPDO sends (the drive stub stores the command), SYNC (each drive stub answers with
    # TPDO1 + TPDO2 into the RX FIFO), recv of one frame, any(), state()
    can = b.can
    send = can.send
    recv = can.recv
    anyf = can.any
    state = can.state
    master = s.hw.drives
    rpdo = bytearray(b"\x0f\x00\x00\x00")
    sync = bytearray(0)
    lst = master._rx
    mv = master._rxmv

    def sends_rpdo(k):
        for _ in range(k):
            send(rpdo, 0x201)

    def drain():
        while anyf(0):
            lst[3] = mv
            recv(0, lst)

    rpdo_ids = master._rpdo_id

    def sync_and_drain_untimed(k):
        # the SYNC as a tick sends it: after both drives' RPDO1 (sent untimed here), so each
        # drive stub applies its controlword and torque at the SYNC as it does in the session
        # (a SYNC alone leaves ~6.5 k per tick of that stub work in the firmware share: 10.5)
        tot = 0
        for _ in range(k):
            send(rpdo, rpdo_ids[0])
            send(rpdo, rpdo_ids[1])
            t0 = ticks_us()
            send(sync, 0x080)
            tot += ticks_diff(ticks_us(), t0)
            drain()
        return tot

    def recv_timed(k):
        tot = 0
        frames = 0
        for _ in range(k):
            send(sync, 0x080)
            t0 = ticks_us()
            while anyf(0):
                lst[3] = mv
                recv(0, lst)
                frames += 1
            tot += ticks_diff(ticks_us(), t0)
        return tot, frames

    def empty_timed(k):
        tot = 0
        for _ in range(k):
            t0 = ticks_us()
            tot += ticks_diff(ticks_us(), t0)
        return tot

    def anys(k):
        for _ in range(k):
            anyf(0)

    def states(k):
        for _ in range(k):
            state()

    drain()
    rpdo_ns = _loop_cost_ns(sends_rpdo, n) - base2
    empty_ns = _min_trials(empty_timed, n) * 1000 // n
    sync_ns = _min_trials(sync_and_drain_untimed, n) * 1000 // n - empty_ns - base2
    tot, frames = _min_trials(recv_timed, n)
    any_ns = _loop_cost_ns(anys, n) - base1
    recv_ns = (tot * 1000 // n - empty_ns - any_ns) * n // frames - any_ns - base2
    state_ns = _loop_cost_ns(states, n) - base1
    out = {"enc_txn": enc, "stp_txn": stp, "imu_txn": imu_txn, "imu_byte": imu_byte,
           "imu_pop": imu_pop,
           "can_rpdo": rpdo_ns, "can_sync": sync_ns, "can_recv": recv_ns, "can_any": any_ns,
           "can_state": state_ns, "native_call3": base3}
    for k in out:
        if out[k] < 0:
            out[k] = 0
    return out


class Counters:
    """Snapshot of the fake buses' own counters (they count every transfer anyway)."""

    def __init__(self, s):
        self.s = s
        self.v = [0] * 8
        self.take(self.v)

    def take(self, v):
        b = self.s.board
        m = self.s.hw.drives
        v[0] = b.enc_spi.transfers
        v[1] = b.stp_spi.transfers
        v[2] = b.imu_spi.transfers
        v[3] = b.imu_spi.bytes
        v[4] = b.can.sent
        v[5] = m.sync_count
        v[6] = m.rx_frames
        v[7] = b.imu.pops


def stub_ns(c, a, b):
    """The stand-ins' ns between two counter snapshots a -> b."""
    n_sync = b[5] - a[5]
    n_sent = b[4] - a[4]
    n_rx = b[6] - a[6]
    ns = (b[0] - a[0]) * c["enc_txn"] + (b[1] - a[1]) * c["stp_txn"]
    ns += (b[2] - a[2]) * c["imu_txn"] + (b[3] - a[3]) * c["imu_byte"]
    ns += (b[7] - a[7]) * c["imu_pop"]
    ns += n_sync * (c["can_sync"] + c["can_state"]) + (n_sent - n_sync) * c["can_rpdo"]
    ns += n_rx * c["can_recv"] + (n_rx + 1) * c["can_any"]
    return ns


# ------------------------------------------------------------------ cost-model residue
def _timed_calls(fn, prep, n):
    """Sum of the ticks_us of n calls of fn() (heap locked), prep(k) run untimed before call k."""
    tot = 0
    for k in range(n):
        prep(k)
        _lock()
        t0 = ticks_us()
        fn()
        tot += ticks_diff(ticks_us(), t0)
        _unlock()
    return tot


def _record(call, rx, spi, n):
    """n calls of a driver's call() on the stub bus (heap locked), each reply its receive buffer
    rx held afterwards recorded: (replies, raw us summed, bus transfers)."""
    reps = [bytearray(len(rx)) for _ in range(n)]
    t0 = spi.transfers
    raw = 0
    for i in range(n):
        _lock()
        a = ticks_us()
        call()
        raw += ticks_diff(ticks_us(), a)
        _unlock()
        reps[i][:] = rx
    return reps, raw, spi.transfers - t0


def _null_replay(dev, wr_attr, call, rx, reps, n):
    """The same n calls on a null bus: dev's chip select and transfer (attribute wr_attr)
    swapped for native no-op calls, each recorded reply put back into rx untimed; ns per call."""
    wr = getattr(dev, wr_attr)
    cs = dev._cs
    setattr(dev, wr_attr, {}.get)
    dev._cs = [].count

    def replay(i):
        rx[:] = reps[i]

    null = _timed_calls(call, replay, n) * 1000 // n
    setattr(dev, wr_attr, wr)
    dev._cs = cs
    return null


def residue(costs, n=400):
    """The cost model's error, per driver call: the firmware share by the model (raw minus
    transfers x the microbenchmarked stub costs) against the same calls on a null bus, where
    chip select and write_readinto are native no-op calls ([].count, {}.get: what the model
    leaves in the firmware share) and the reply buffers hold the replies the stub gave,
    replayed untimed before each call.  ns per call: model, null, residue = model - null."""
    s = StubSession()
    b = s.board
    hw = s.hw
    c1 = [].count
    c2 = {}.get
    out = {}

    def nothing(k):
        return None

    # --- IMU poll with a DMP packet, and without one (FIFO count only)
    imu = hw.imu
    st = b.imu
    spi = b.imu_spi
    pkt = b.imu_pkt
    st._head = 0
    st._n = 0
    imu.set_poll_ms(0)                 # no ageing into F_STALE while the test polls

    def push(k):
        st.push(pkt, 28)

    for with_pkt in (1, 0):
        prep = push if with_pkt else nothing
        p0 = imu.packets
        t0 = spi.transfers
        y0 = spi.bytes
        q0 = st.pops
        raw = _timed_calls(imu.poll, prep, n)
        got = imu.packets - p0
        txn = spi.transfers - t0
        nb = spi.bytes - y0
        model = (raw * 1000 - txn * costs["imu_txn"] - nb * costs["imu_byte"]
                 - (st.pops - q0) * costs["imu_pop"]) // n
        pitch = imu.pitch_mdeg
        bus = imu._bus                 # (10.15: the poll kernel's buses are in this tuple)
        imu._bus = (c1, c2) + bus[2:]
        r3 = imu._r3
        r3[0] = 0
        r3[1] = 0
        r3[2] = 28 if with_pkt else 0
        rp = imu._rp
        for i in range(28):
            rp[1 + i] = pkt[i]
        p1 = imu.packets
        null = _timed_calls(imu.poll, nothing, n) * 1000 // n
        same = (imu.packets - p1 == got) and imu.pitch_mdeg == pitch
        imu._bus = bus
        out["imu_poll_packet" if with_pkt else "imu_poll_empty"] = {
            "model_ns": model, "null_ns": null, "residue_ns": model - null, "same_work": same,
            "stub_txn_per_call": txn / n, "stub_bytes_per_call": nb / n,
            "raw_ns": raw * 1000 // n}

    # --- resting clutch poll (LOCKED after bring-up): the stub's replies recorded, replayed
    k = hw.knees[0]
    reps, raw, txn = _record(k.poll, k._r, b.stp_spi, n)
    model = (raw * 1000 - txn * costs["stp_txn"]) // n
    st0 = k.lock_state
    f0 = k.flags
    null = _null_replay(k, "_xfer_spi", k.poll, k._r, reps, n)
    out["clutch_poll_resting"] = {"model_ns": model, "null_ns": null, "residue_ns": model - null,
                                  "same_work": k.lock_state == st0 and k.flags == f0,
                                  "stub_txn_per_call": txn / n, "raw_ns": raw * 1000 // n}

    # --- encoder read, common path (no DIAG frame: the interleave pushed out of the test)
    e = hw.enc[2]
    e._s[ENC.S_LEFT] = 1 << 20
    reps, raw, txn = _record(e.read, e._rx, b.enc_spi, n)
    model = (raw * 1000 - txn * costs["enc_txn"]) // n
    m0 = e.mdeg
    bus = e._bus                       # what the enc_read kernel sends the frame with
    e._bus = (c1, c2, bus[2], bus[3])
    null = _null_replay(e, "_wr", e.read, e._rx, reps, n)
    e._bus = bus
    out["encoder_read"] = {"model_ns": model, "null_ns": null, "residue_ns": model - null,
                           "same_work": e.mdeg == m0, "stub_txn_per_call": txn / n,
                           "raw_ns": raw * 1000 // n}
    return out


# ------------------------------------------------------------------ log path, by part
def _batch_ns(fn, prep, k, args, nb=301):
    """Median over nb batches of k calls of fn(*args) (0 to 4 arguments, spelled out: no
    wrapper call in the window; heap locked, prep() untimed between batches), minus an empty
    window, in ns per call.  A median, so a clock glitch (below) in one batch does not count;
    1 ns = 1 instruction on the emulated boards."""
    t = array("i", [0] * nb)
    e = array("i", [0] * nb)
    n = len(args)
    a = args[0] if n > 0 else None
    b = args[1] if n > 1 else None
    c = args[2] if n > 2 else None
    d = args[3] if n > 3 else None
    for i in range(nb):
        prep()
        _lock()
        t0 = ticks_us()
        if n == 0:
            for _ in range(k):
                fn()
        elif n == 1:
            for _ in range(k):
                fn(a)
        elif n == 3:
            for _ in range(k):
                fn(a, b, c)
        else:
            for _ in range(k):
                fn(a, b, c, d)
        t[i] = ticks_diff(ticks_us(), t0)
        t0 = ticks_us()
        if n == 0:
            pass
        e[i] = ticks_diff(ticks_us(), t0)
        _unlock()
    return (summary(t)["p50"] - summary(e)["p50"]) * 1000 // k


def log_parts():
    """The log stage (DriverHw.log) and its parts, each timed alone on a booted drivers-stack
    session (no profile wrappers, no proxies): ns per call (1 ns = 1 instruction on the emulated
    boards).  Calls are batched by 6, one SD block's worth, and the ring is drained
    (sd.background(), untimed) between batches."""
    s = StubSession(session=SESSION)
    s.run(300)
    hw = s.hw
    loop = s.loop
    sd = hw.sd
    rec = hw.rec
    meas = loop.meas
    outv = loop.out
    bg = sd.background
    log = hw.log
    app = sd.append
    sup = loop.sup
    out = {}

    def nothing():
        pass

    class _E:
        def m1(self, a):
            return a

    m1 = _E().m1

    def drain():
        while bg():
            pass

    out["log"] = _batch_ns(log, drain, 6, (loop,))
    out["sd_append"] = _batch_ns(app, drain, 6, (rec,))
    if hasattr(sd, "pending"):
        out["sd_pending"] = _batch_ns(sd.pending, nothing, 6, ())
    out["faults_word"] = _batch_ns(sup.faults_word, nothing, 6, ())
    from firmware import hw as HW
    mp = HW._LOG_MAP
    gl = getattr(K, "gather_log", None)
    if gl is not None:
        out["gather_log_kernel"] = _batch_ns(gl, nothing, 6, (rec, meas, outv, mp))
    put = getattr(hw, "_sd_put", None)
    if put is not None:
        src = (meas, outv, mp)
        out["sd_put"] = _batch_ns(put, drain, 6, (sd.ring, sd._t, rec, src))
        # the call and the gather alone: a state array whose _T_GO (word 3) is 0
        t0 = array("i", [0] * len(sd._t))
        out["sd_put_gather_only"] = _batch_ns(put, nothing, 6, (sd.ring, t0, rec, src))

    class _O:
        def __init__(self):
            self.a = 1

    def fields10(o):
        # ten record fields filled from instance attributes, as DriverHw.log fills its own
        r = rec
        r[0] = o.a
        r[1] = o.a
        r[2] = o.a
        r[3] = o.a
        r[4] = o.a
        r[5] = o.a
        r[6] = o.a
        r[7] = o.a
        r[8] = o.a
        r[9] = o.a

    out["python_call_10_fields"] = _batch_ns(fields10, nothing, 6, (_O(),))
    buf = bytearray(512)
    pr = K.pack_record
    if pr is not None:
        out["pack_record_kernel"] = _batch_ns(pr, nothing, 6, (buf, 16, rec))
    out["python_call_1arg"] = _batch_ns(m1, nothing, 6, (rec,))
    out["python_call_0arg"] = _batch_ns(nothing, nothing, 6, ())
    return out


# ------------------------------------------------------------------ ticks
# The qemu port's ticks_us() (ports/qemu/mcu/arm/ticks.c) reads the SysTick ms count, then the
# SysTick counter, with no check that the 1 ms interrupt did not come in between: a read at the
# wrap can be ~1000 us off, low or high ("perf_tick.py clock" counts both kinds).  A tick window
# with such an end looked 1 M instructions dearer (the "1.3 M ticks" of docs/performance.md
# 10.4).  Each end of the window is therefore checked against two reads next to it, outside the
# window (a, b before t0; c, d after t1): glitches are 1 ms apart, so of three reads a few us
# apart at most one is off; when the two neighbours agree and the window's end differs from
# the nearer one by more than 500 us, the end is corrected by 1000 us.  The window is unchanged.
GLITCHES = [0]


def _off(ref, t):
    """The correction of read t against a good read ref a few us away: 0, +1000 or -1000."""
    d = ticks_diff(ref, t)
    if d > 500:
        GLITCHES[0] += 1
        return 1000
    if d < -500:
        GLITCHES[0] += 1
        return -1000
    return 0


def _glitch_fix(a, b, t0, t1, c, d):
    """Correction (us) of the window t1 - t0 read between a, b (before) and c, d (after)."""
    fix = 0
    if -500 <= ticks_diff(b, a) <= 500:
        fix -= _off(b, t0)
    if -500 <= ticks_diff(d, c) <= 500:
        fix += _off(c, t1)
    return fix


def clock_check(n=300000):
    """Consecutive ticks_us() reads: how many step back and how many jump more than 500 us,
    with the largest step each way (the race above; 0 / 0 on a correct port)."""
    back = jump = 0
    lo = hi = 0
    prev = ticks_us()
    for _ in range(n):
        t = ticks_us()
        d = ticks_diff(t, prev)
        if d < 0:
            back += 1
            if d < lo:
                lo = d
        elif d > 500:
            jump += 1
            if d > hi:
                hi = d
        prev = t
    return {"reads": n, "steps_back": back, "largest_back_us": lo, "jumps_over_500us": jump,
            "largest_jump_us": hi}


def time_drivers(costs, repeats):
    """The drivers-stack session `repeats` times in this process.  The session is deterministic
    (same work at tick k in every repeat), so besides the per-repeat percentiles the per-tick
    minimum over the repeats is kept: the cost of tick k without preemption by other processes.
    Returns the summaries; the stub share per tick comes from the cost model (same every repeat)."""
    per_repeat = []
    mins = None
    stub = None
    n = 0
    for rep in range(repeats):
        s = StubSession(session=SESSION)
        loop = s.loop
        pilot = s.pilot
        raw = array("i")
        if stub is None:
            stub_l = array("i")
        cnt = Counters(s)
        a = [0] * 8
        bb = [0] * 8
        n = 0
        gc.collect()
        while n < MAX_TICKS and not (pilot.done and n >= _min_ticks()):
            s.pre_tick()
            cnt.take(a)
            _lock()
            ca = ticks_us()
            cb = ticks_us()
            t0 = ticks_us()
            loop.tick()
            t1 = ticks_us()
            cc = ticks_us()
            cd = ticks_us()
            _unlock()
            cnt.take(bb)
            raw.append(ticks_diff(t1, t0) + _glitch_fix(ca, cb, t0, t1, cc, cd))
            if stub is None:
                stub_l.append(stub_ns(costs, a, bb))
            s.post_tick()
            loop.background()
            n += 1
        visited = s.visited & 0xFFF
        calls = {"enc_frames": s.board.enc_spi.transfers / n, "imu_packets": s.hw.imu.packets / n,
                 "sd_records": 1.0}
        if stub is None:
            stub = stub_l
        sm = _fw_summaries(raw, stub)
        sm["worst_ticks"] = _worst(raw, stub, 16)
        if SESSION is not DEFAULT_SESSION:
            # the short session: its dearest 2 % (the p99's neighbourhood), to locate them
            sm["top_ticks"] = _worst(raw, stub, n // 50)
        sm["clock_glitches_corrected"] = GLITCHES[0]
        GLITCHES[0] = 0
        sm["misc_pystone_us"] = misc_pystone()[0]   # the machine's speed during this repeat
        per_repeat.append(sm)
        if mins is None:
            mins = raw
        else:
            for i in range(min(len(mins), len(raw))):
                if raw[i] < mins[i]:
                    mins[i] = raw[i]
        raw = None
        gc.collect()
    best = _fw_summaries(mins, stub)
    return {"ticks": n, "repeats": repeats, "per_repeat": per_repeat, "per_tick_min": best,
            "visited": visited, "all_states_visited": visited == 0xFFF,
            "kernels": kernel_share(calls)}


def kernel_share(calls):
    """Time per tick inside the viper kernels (per-call cost, call included, times the session's
    calls per tick: every encoder frame gets one parity check, an upper bound), so the board
    estimate can scale that share by the viper factor instead of the bytecode one."""
    out = {"have_viper": HAVE_VIPER and K.parity_even is not None, "calls_per_tick": calls}
    if not out["have_viper"]:
        out["viper_us_per_tick"] = 0.0
        return out
    buf = bytearray(512)
    rec = array("i", range(26))
    per = {}
    n = 2000
    for name in ("parity_even", "pack_record", "atan2_mdeg"):
        best = 1 << 30
        for trial in range(5):
            t0 = ticks_us()
            i = 0
            if name == "parity_even":
                f = K.parity_even
                while i < n:
                    f(0x1234)
                    i += 1
            elif name == "pack_record":
                f = K.pack_record
                while i < n:
                    f(buf, 16, rec)
                    i += 1
            else:
                f = K.atan2_mdeg
                while i < n:
                    f(123456789, -98765432)
                    i += 1
            d = ticks_diff(ticks_us(), t0)
            if d < best:
                best = d
        per[name] = best * 1000 // n
    out["per_call_ns"] = per
    out["viper_us_per_tick"] = (per["parity_even"] * calls["enc_frames"]
                                + per["pack_record"] * calls["sd_records"]
                                + per["atan2_mdeg"] * calls["imu_packets"]) / 1000
    return out


def _worst(raw, stub, k):
    """The k dearest ticks by firmware share: [session tick index, instructions (ns)]."""
    best = []
    for i in range(len(raw)):
        v = raw[i] * 1000 - stub[i]
        if len(best) < k or v > best[-1][1]:
            best.append([i, v])
            best.sort(key=lambda e: -e[1])
            if len(best) > k:
                best.pop()
    return best


def _fw_summaries(raw, stub):
    fw = array("i", [0] * len(raw))
    for i in range(len(raw)):
        fw[i] = raw[i] * 1000 - stub[i]
    out = {"raw_us": summary(raw), "firmware_us": _scaled(summary(fw))}
    for i in range(len(raw)):
        fw[i] = stub[i]
    out["stub_us"] = _scaled(summary(fw))
    return out


def _scaled(sm, div=1000.0):
    for k in ("p50", "p90", "p99", "max", "mean"):
        sm[k] = sm[k] / div
    sm["pct"] = [x / div for x in sm["pct"]]
    return sm


def time_loopback(repeats):
    per_repeat = []
    mins = None
    n = 0
    for rep in range(repeats):
        s = Session()
        loop = s.loop
        hw = s.hw
        pilot = s.pilot
        raw = array("i")
        n = 0
        gc.collect()
        while n < MAX_TICKS and not (pilot.done and n >= _min_ticks()):
            hw.pre_tick()
            _lock()
            ca = ticks_us()
            cb = ticks_us()
            t0 = ticks_us()
            loop.tick()
            t1 = ticks_us()
            cc = ticks_us()
            cd = ticks_us()
            _unlock()
            raw.append(ticks_diff(t1, t0) + _glitch_fix(ca, cb, t0, t1, cc, cd))
            s.visited |= 1 << loop.fsm.state
            n += 1
        visited = s.visited & 0xFFF
        per_repeat.append({"raw_us": summary(raw), "clock_glitches_corrected": GLITCHES[0]})
        GLITCHES[0] = 0
        if mins is None:
            mins = raw
        else:
            for i in range(min(len(mins), len(raw))):
                if raw[i] < mins[i]:
                    mins[i] = raw[i]
    return {"ticks": n, "repeats": repeats, "per_repeat": per_repeat,
            "per_tick_min": {"raw_us": summary(mins)}, "visited": visited,
            "all_states_visited": visited == 0xFFF}


# ------------------------------------------------------------------ calibration
class _Rec:
    def __init__(self):
        self.a = 1
        self.b = 2

    def step(self, x):
        self.a = (self.a + x) & 0xFFFF
        return self.a ^ self.b


def misc_pystone(n=200000):
    """A fixed mix of what the tick does: small-int arithmetic, attribute get/set, method calls,
    array('i') indexing, branches.  Returns us for n iterations."""
    from array import array
    arr = array("i", [0] * 16)
    r = _Rec()
    step = r.step
    t0 = ticks_us()
    acc = 0
    for i in range(n):
        j = i & 15
        v = arr[j] + (i >> 3) - j * 7
        if v > 1000:
            v -= 1000
        arr[j] = v
        acc = (acc + step(v)) & 0x3FFFFFFF
        r.b = acc & 0xFF
    us = ticks_diff(ticks_us(), t0)
    return us, acc


def calib(repeats=5):
    """misc_pystone: the minimum over repeats (the machine's speed, not its load) and all runs."""
    runs = [misc_pystone()[0] for _ in range(repeats)]
    return {"misc_pystone_iterations": 200000, "misc_pystone_us": min(runs),
            "misc_pystone_us_median": sorted(runs)[len(runs) // 2], "misc_pystone_us_all": runs}


# ------------------------------------------------------------------ profile by stage
class _Acc:
    def __init__(self, names):
        self.names = names
        self.us = [0] * len(names)
        self.calls = [0] * len(names)


class _Timed:
    """Timing wrapper around a callable.  Its bound methods are what gets stored (a bound
    method call passes its arguments on the C stack; a closure with several arguments and
    closed-over variables would allocate them on the heap on MicroPython)."""

    def __init__(self, acc, k, fn):
        self.acc = acc
        self.k = k
        self.fn = fn

    def w0(self):
        t0 = ticks_us()
        r = self.fn()
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r

    def w1(self, a):
        t0 = ticks_us()
        r = self.fn(a)
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r

    def w2(self, a, b):
        t0 = ticks_us()
        r = self.fn(a, b)
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r

    def w3(self, a, b, c):
        t0 = ticks_us()
        r = self.fn(a, b, c)
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r

    def w4(self, a, b, c, d):
        t0 = ticks_us()
        r = self.fn(a, b, c, d)
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r

    def w5(self, a, b, c, d, e):
        t0 = ticks_us()
        r = self.fn(a, b, c, d, e)
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r

    def w7(self, a, b, c, d, e, f, g):
        t0 = ticks_us()
        r = self.fn(a, b, c, d, e, f, g)
        self.acc.us[self.k] += ticks_diff(ticks_us(), t0)
        self.acc.calls[self.k] += 1
        return r


def _wrap(acc, k, fn):
    t = _Timed(acc, k, fn)
    return t.w0, t.w1, t.w2, t.w4, t.w5, t.w7, t.w3


STAGES = ("events", "sensors", "sensors.link_tick", "sensors.encoders", "sensors.imu",
          "sensors.knees", "fsm", "spline", "controller", "actuators", "actuators.can_drives",
          "actuators.cue", "log", "log.sdlog", "supervisor.pre", "supervisor.post", "knee_gate")


PREEMPTED_US = 1000


def profile(costs):
    s = StubSession(session=SESSION)
    loop = s.loop
    hw = s.hw
    acc = _Acc(STAGES)
    ix = dict((STAGES[i], i) for i in range(len(STAGES)))
    loop._hw_pop = _wrap(acc, ix["events"], hw.pop_event)[0]
    loop._hw_read = _wrap(acc, ix["sensors"], hw.read)[1]
    loop._fsm_step = _wrap(acc, ix["fsm"], loop.fsm.step)[3]
    loop._hw_actuate = _wrap(acc, ix["actuators"], hw.actuate)[1]
    loop._hw_log = _wrap(acc, ix["log"], hw.log)[1]
    loop._sample = _wrap(acc, ix["spline"], loop._sample)[3]
    loop._torque = _wrap(acc, ix["controller"], loop._torque)[3]
    loop._sup_pre = _wrap(acc, ix["supervisor.pre"], loop._sup_pre)[6]
    loop._sup_post = _wrap(acc, ix["supervisor.post"], loop._sup_post)[6]
    loop._gate = _wrap(acc, ix["knee_gate"], loop._gate)[6]
    if hw._link_tick is not None:
        hw._link_tick = _wrap(acc, ix["sensors.link_tick"], hw._link_tick)[0]
    if hasattr(hw, "_imu_poll"):
        hw._imu_poll = _wrap(acc, ix["sensors.imu"], hw._imu_poll)[0]
    if hasattr(hw, "_imu_k"):
        # 10.15: DriverHw.read calls the IMU's poll kernel itself (mpu9250.imu_poll)
        hw._imu_k = _wrap(acc, ix["sensors.imu"], hw._imu_k)[3]
    hw._drive_tick = _wrap(acc, ix["actuators.can_drives"], hw._drive_tick)[2]
    if hasattr(hw, "_sd_put"):
        # the SD store is one kernel call (sdlog.sd_put, 10.11): gather + pack + ring
        hw._sd_put = _wrap(acc, ix["log.sdlog"], hw._sd_put)[3]
    else:
        hw._sd_append = _wrap(acc, ix["log.sdlog"], hw._sd_append)[1]
    # The drivers' read() / poll() / tick() are wrapped in place: an instance attribute
    # shadows the method, so DriverHw reads every other attribute (mdeg, flags, lock_state,
    # current) from the driver itself.  (A proxy object with properties for those, as before
    # 10.10, put one Python call per attribute read into DriverHw's own stages: ~10 k of the
    # `sensors` stage's self time was the proxies', docs/performance.md 10.10.)
    for e in hw.enc:
        e.read = _wrap(acc, ix["sensors.encoders"], e.read)[0]
        if hasattr(e, "resume"):
            e.resume = _wrap(acc, ix["sensors.encoders"], e.resume)[1]
    if hasattr(hw, "_read_fold"):
        # 10.13: DriverHw.read calls the encoders' common path itself, in one kernel call with
        # the fold of every summary bit and the drive feedback (hw.read_fold); the stage is that
        # call plus the drivers' full paths (resume)
        hw._read_fold = _wrap(acc, ix["sensors.encoders"], hw._read_fold)[3]
    for k in hw.knees:
        k.poll = _wrap(acc, ix["sensors.knees"], k.poll)[0]
    if hasattr(hw, "_stp_poll"):
        # 10.15: DriverHw.read calls the clutches' poll kernel itself (stepper.stp_poll)
        hw._stp_poll = _wrap(acc, ix["sensors.knees"], hw._stp_poll)[3]
    if hw.cue is not None:
        hw.cue.tick = _wrap(acc, ix["actuators.cue"], hw.cue.tick)[0]
    # wrapper overhead: the same wrapper around an empty function
    e_acc = _Acc(("e",))
    ew = _wrap(e_acc, 0, _empty)[0]
    m = 20000
    t0 = ticks_us()
    for _ in range(m):
        ew()
    wrapped_ns = ticks_diff(ticks_us(), t0) * 1000 // m
    t0 = ticks_us()
    for _ in range(m):
        _empty()
    plain_ns = ticks_diff(ticks_us(), t0) * 1000 // m
    inside_ns = e_acc.us[0] * 1000 // m
    # per-bus counters, to take the stubs' share out of the driver stages
    cnt = Counters(s)
    a = [0] * 8
    bb = [0] * 8
    cnt.take(a)
    total = 0
    n = 0
    pilot = s.pilot
    # A tick preempted by another process (a scheduler slice is ~4 ms) would put milliseconds
    # into whichever stage was running: such ticks (> PREEMPTED_US; quiet ticks stay below
    # ~300 us even with the wrappers) are taken out of the profile, stage sums restored.
    snap_us = [0] * len(STAGES)
    snap_calls = [0] * len(STAGES)
    excluded = 0
    kept = 0
    ns = len(STAGES)
    worst_d = 0
    worst_at = -1
    worst_st = [0] * ns
    while n < MAX_TICKS and not (pilot.done and n >= _min_ticks()):
        s.pre_tick()
        for i in range(ns):
            snap_us[i] = acc.us[i]
            snap_calls[i] = acc.calls[i]
        _lock()
        t0 = ticks_us()
        loop.tick()
        d = ticks_diff(ticks_us(), t0)
        _unlock()
        if d > worst_d and d <= PREEMPTED_US:
            # the dearest tick so far: its stages (raw, stubs included), for locating it
            worst_d = d
            worst_at = n
            for i in range(ns):
                worst_st[i] = acc.us[i] - snap_us[i]
        if d > PREEMPTED_US:
            excluded += 1
            for i in range(ns):
                acc.us[i] = snap_us[i]
                acc.calls[i] = snap_calls[i]
        else:
            total += d
            kept += 1
        s.post_tick()
        loop.background()
        n += 1
    cnt.take(bb)
    enc_stub = (bb[0] - a[0]) * costs["enc_txn"]
    stp_stub = (bb[1] - a[1]) * costs["stp_txn"]
    imu_stub = (bb[2] - a[2]) * costs["imu_txn"] + (bb[3] - a[3]) * costs["imu_byte"]
    imu_stub += (bb[7] - a[7]) * costs["imu_pop"]
    z = [0] * 8
    can_stub = stub_ns(costs, z, [0, 0, 0, 0, bb[4] - a[4], bb[5] - a[5], bb[6] - a[6], 0])
    stub_by_stage = {"sensors.encoders": enc_stub, "sensors.knees": stp_stub,
                     "sensors.imu": imu_stub, "actuators.can_drives": can_stub}
    # the bus counters ran over all ticks: their per-tick mean applies to the kept ones
    k = kept if kept else 1
    res = {}
    for i in range(len(STAGES)):
        name = STAGES[i]
        fw = acc.us[i] * 1000 / k - stub_by_stage.get(name, 0) / n
        res[name] = {"raw_us_per_tick": acc.us[i] / k, "firmware_us_per_tick": fw / 1000.0,
                     "calls_per_tick": acc.calls[i] / k}
    # parents contain their children's stub share as well
    sens_stub = (enc_stub + stp_stub + imu_stub) / n
    res["sensors"]["firmware_us_per_tick"] = (acc.us[ix["sensors"]] * 1000 / k - sens_stub) / 1000.0
    res["actuators"]["firmware_us_per_tick"] = (acc.us[ix["actuators"]] * 1000 / k
                                                - can_stub / n) / 1000.0
    return {"ticks": n, "ticks_kept": kept, "ticks_excluded_preempted": excluded,
            "stages": res, "tick_total_us_per_tick": total / k,
            "worst_tick": {"at": worst_at, "us": worst_d,
                           "stages_raw_us": dict((STAGES[i], worst_st[i]) for i in range(ns))},
            "all_states_visited": s.all_states_visited(),
            "wrapper_ns": {"wrapped_call": wrapped_ns, "plain_call": plain_ns,
                           "inside_window": inside_ns}}


def _empty():
    return None


# ------------------------------------------------------------------ DriverHw.read's own cost
def glue(warm=3000, m=500):
    """DriverHw.read()'s own work (the glue: copy-out, flag folding, meas[] stores), without
    its children and without the profile's wrappers and proxies: the short session run for
    `warm` ticks (standing: drives enabled, clutches locked), then every child call of read()
    swapped for a native no-op (gc.isenabled, {}.get: a call, no work, no allocation) and
    read() called 10 * m
    times in a row (m frames of the slot schedule, heap locked), minus the same loop without
    the call.  ns per call (the call of read() itself included)."""
    s = StubSession(session=SHORT_SESSION)
    loop = s.loop
    hw = s.hw
    n = 0
    while n < warm and not s.pilot.done:
        s.step()
        n += 1
    c0 = gc.isenabled
    c1 = {}.get
    for e in hw.enc:
        e.read = c0                  # an instance attribute shadows the method
    if hasattr(hw, "_rf_tab"):
        # 10.13: the encoders' frames are sent from read_fold: a null bus for each (the reply
        # buffer keeps the stub's last answer, so the common path runs as in the session)
        t = list(hw._rf_tab)
        for i in range(4):
            b = t[2 * i + 1]
            t[2 * i + 1] = ([].count, {}.get, b[2], b[3])
        hw._rf_tab = tuple(t)
    for k in hw.knees:
        k.poll = c0
    if hasattr(hw, "_imu_poll"):
        hw._imu_poll = c0
    if hasattr(hw, "_imu_k"):
        # 10.15: read() calls the clutch and IMU poll kernels itself (a Python no-op here:
        # not native, so its call is in this figure)
        hw._imu_k = _zero4
        hw._stp_poll = _zero4
    if hw._link_tick is not None:
        hw._link_tick = c0
    if hw._bat_tick is not None:
        hw._bat_tick = c1
    meas = loop.meas
    rd = hw.read
    calls = 10 * m
    _lock()
    t0 = ticks_us()
    for _ in range(calls):
        rd(meas)
    t1 = ticks_us()
    for _ in range(calls):
        pass
    t2 = ticks_us()
    _unlock()
    loop_ns = ticks_diff(t2, t1) * 1000 // calls
    return {"warm_ticks": n, "calls": calls, "state": loop.fsm.state,
            "knee_lock_states": [k.lock_state for k in hw.knees],
            "read_ns_per_call": ticks_diff(t1, t0) * 1000 // calls - loop_ns,
            "empty_loop_ns": loop_ns}


def _zero4(a, b, c, d):
    return 0


# ------------------------------------------------------------------ background, heap
def _bg_session(heap0, heap):
    """One drivers-stack session with every background() call timed (boot and session) and,
    when `heap`, the heap sampled.  Returns (session, boot calls, session calls, mem high-water,
    live high-water, ticks run under heap_lock)."""
    s = StubSession(boot=False)
    loop = s.loop
    boot = array("i")
    n = 0
    while not s.is_up() and n < 5000:
        s.pre_tick()
        loop.tick()
        s.post_tick()
        t0 = ticks_us()
        loop.background()
        boot.append(ticks_diff(ticks_us(), t0))
        n += 1
    s.start_pilot(n)
    bg = array("i")
    peak = 0
    live_peak = 0
    pilot = s.pilot
    n = 0
    locked_ticks = 0
    while n < MAX_TICKS and not (pilot.done and n >= _min_ticks()):
        s.pre_tick()
        _lock()
        loop.tick()
        _unlock()
        locked_ticks += 1
        s.post_tick()
        t0 = ticks_us()
        loop.background()
        bg.append(ticks_diff(ticks_us(), t0))
        n += 1
        if heap and IS_MICROPYTHON and (n & 255) == 0:
            a = gc.mem_alloc()
            if a > peak:
                peak = a
            if (n & 4095) == 0:     # live data high-water (after a collection, background time)
                gc.collect()
                a = gc.mem_alloc() - 4 * (len(bg) + len(boot))   # minus this script's arrays
                if a > live_peak:
                    live_peak = a
    return s, boot, bg, peak, live_peak, locked_ticks


def _min_into(dst, src):
    for i in range(min(len(dst), len(src))):
        if src[i] < dst[i]:
            dst[i] = src[i]


def background_and_heap(repeats=3):
    """Background figures from `repeats` sessions: background() does the same work at call k in
    every repeat, so the per-call minimum over repeats removes preemption by other processes
    (a 4 ms scheduler slice would otherwise be "the worst background call")."""
    gc.collect()
    heap0 = gc.mem_alloc() if IS_MICROPYTHON else 0
    s, boot, bg, peak, live_peak, locked_ticks = _bg_session(heap0, True)
    raw_worst = max(bg)
    raw_worst_boot = max(boot)
    for _ in range(repeats - 1):
        gc.collect()
        s2, boot2, bg2, p2, l2, lt2 = _bg_session(heap0, False)
        _min_into(boot, boot2)
        _min_into(bg, bg2)
        locked_ticks += lt2
        s2 = boot2 = bg2 = None
    worst = max(bg)
    worst_at = 0
    for i in range(len(bg)):
        if bg[i] == worst:
            worst_at = i
            break
    worst_boot = max(boot)
    loop = s.loop
    # allocation per tick, directly: gc.mem_alloc() across ticks alone (no background)
    per_tick = 0
    if IS_MICROPYTHON:
        gc.collect()
        gc.disable()
        b0 = gc.mem_alloc()
        for _ in range(2000):
            s.pre_tick()
            loop.tick()
            s.post_tick()
        per_tick = (gc.mem_alloc() - b0) / 2000.0
        gc.enable()
    gc.collect()
    live = gc.mem_alloc() if IS_MICROPYTHON else 0
    heap_total = (gc.mem_alloc() + gc.mem_free()) if IS_MICROPYTHON else 0
    # spline banks after a parameter push: gait.build into a GaitPlan, and the whole
    # stage_params (validate + build + gain tables)
    values = P.defaults()
    pid = P.P_STEP_TIME_S
    values[pid] = values[pid] + 100
    plan = gait.GaitPlan()
    builds = []
    stages = []
    for _ in range(5):
        t0 = ticks_us()
        gait.build(values, plan)
        builds.append(ticks_diff(ticks_us(), t0))
        t0 = ticks_us()
        bad = loop.stage_params(values)
        stages.append(ticks_diff(ticks_us(), t0))
        assert not bad
    builds.sort()
    stages.sort()
    return {"worst_background_us": worst, "worst_background_boot_us": worst_boot,
            "worst_background_at_session_tick": worst_at, "repeats": repeats,
            "worst_background_us_single_run": raw_worst,
            "worst_background_boot_us_single_run": raw_worst_boot,
            "background_us": summary(bg), "gait_build_us": builds[2],
            "gait_build_us_all": builds, "stage_params_us": stages[2],
            "alloc_bytes_per_tick": per_tick, "ticks_under_heap_lock": locked_ticks,
            "heap_peak_bytes": peak - heap0 if peak else 0, "heap_peak_abs_bytes": peak,
            "heap_live_peak_bytes": live_peak,
            "heap_live_after_session_bytes": live, "heap_total_bytes": heap_total,
            "heap_before_session_bytes": heap0}


# ------------------------------------------------------------------ kernels on this runtime
def kernels_equal():
    """Each viper kernel against its plain twin on this runtime (the emulated boards have no
    pytest; tests/firmware/test_kernels.py is the same check on unix and CPython): counts of
    compared cases and of mismatches per kernel."""
    from firmware.drivers import as5048a as ENC
    from firmware.control import spline
    from firmware.control import controller as C
    out = {}
    if K.enc_read is None:
        return {"have_viper": False}
    bad = n = 0
    for zero in (0, 5000, 16383):
        for sign in (1, -1):
            for c in range(0, 16384, 3):
                n += 1
                if K.counts_mdeg(c, zero, sign) != ENC.counts_mdeg_plain(c, zero, sign):
                    bad += 1
    out["counts_mdeg"] = [n, bad]
    plan = gait.GaitPlan()
    gait.build(P.defaults(), plan)
    ref = array("i", [0, 0])
    io = array("i", [0, 0])
    bad = n = 0
    for k in range(len(plan.traj) // 2):
        off = plan.traj[k * 2]
        m = plan.traj[k * 2 + 1]
        if not m:
            continue
        for t in range(-20, 4000, 13):
            spline.sample(plan.coef, off, m, t, ref)
            io[0] = t
            K.spline_sample(plan.coef, off, m, io)
            n += 1
            if io[0] != ref[0] or io[1] != ref[1]:
                bad += 1
    out["spline_sample"] = [n, bad]
    ia = array("i", [0] * C.IO_WORDS)
    ib = array("i", [0] * C.IO_WORDS)
    sa = [array("i", [0, 0]), array("i", [C.TORQUE_PEAK_MNM] * 2), array("i", [0, 0])]
    sb = [array("i", [0, 0]), array("i", [C.TORQUE_PEAK_MNM] * 2), array("i", [0, 0])]
    for x in (ia, ib):
        x[C.IO_EXT] = C.HARD_STOP_EXT_MDEG + C.ENVELOPE_MARGIN_MDEG
        x[C.IO_FLEX] = C.HARD_STOP_FLEX_MDEG - C.ENVELOPE_MARGIN_MDEG
    seed = 7
    bad = 0
    for i in range(3000):
        for j in range(1, 7):
            seed = (seed * 1103515245 + 12345) & 0x3FFFFFFF
            v = (seed >> 8) % 900000 - 450000 if j != 1 and j != 2 else (seed >> 8) % 120000 - 10000
            ia[j] = v
            ib[j] = v
        ia[0] = ib[0] = i & 1
        ta = C.torque_io(ia, sa[0], sa[1], sa[2])
        tb = K.pd_torque(ib, sb[0], sb[1], sb[2])
        if ta != tb or ia[C.IO_FLAGS] != ib[C.IO_FLAGS] or sa[0][i & 1] != sb[0][i & 1]:
            bad += 1
    out["pd_torque"] = [3000, bad]
    # the CAN master's kernels on random frames / states (tests/firmware/test_kernels.py has
    # the edge cases): the same state words on both sides, carried along
    from firmware.drivers import can_drive as CAN

    class _Bus:
        def send(self, data, id):
            pass

        def recv(self, fifo, lst):
            return lst

        def any(self, fifo):
            return 0

    sts = []
    for i in range(2):
        m = CAN.CanMaster(_Bus(), (5, 6))
        m._set_scaling(419)
        sts.append(m._st)
    sa, sb = sts
    from hil_bench.stand_ins.chips.stub_cia402 import FakeCAN
    cans = [FakeCAN(depth=32), FakeCAN(depth=32)]
    rxd = [bytearray(8), bytearray(8)]
    rxl = [[0, False, 0, memoryview(x)] for x in rxd]
    rxio = [(cans[k].any, cans[k].recv, rxl[k][3]) for k in (0, 1)]
    d = bytearray(8)
    ba = bytearray(8)
    bb = bytearray(8)
    cobs = (0x185, 0x186, 0x285, 0x286, 0x185, 0x285, 0x705, 0x086, 0x587, 0x187)
    bad = [0, 0, 0]
    for i in range(4000):
        for j in range(8):
            seed = (seed * 1103515245 + 12345) & 0x3FFFFFFF
            d[j] = (seed >> 11) & 0xFF
        cob = cobs[i % len(cobs)]
        dlc = 8 if i % 7 else (seed >> 5) % 9
        for c in cans:
            c.deliver(cob, d, dlc)
        if i % 5 == 4:                     # 5 frames a round, then both sides drain
            res = []
            for k in (0, 1):
                st = sts[k]
                c = cans[k]
                st[CAN.S_NRX] = 0
                drain = CAN.can_drain_plain if k == 0 else K.can_drain
                h = 0
                r = 1
                while r > 0:
                    r = drain(st, rxd[k], rxl[k], rxio[k])
                    h = (h * 31 + r) & 0xFFFFFF
                res.append(h)
            if res[0] != res[1] or list(sa) != list(sb):
                bad[0] += 1
        leg = i & 1
        for st in sts:
            st[CAN.S_ENREQ] = (seed >> 3) % 3
            st[CAN.S_FR + leg] = 1 if (seed >> 7) % 9 == 0 else 0
            st[CAN.S_CWX + leg] = (0, 6, 7, 15, 0x80)[(seed >> 9) % 5] if (seed >> 13) % 4 == 0 else CAN.CW_NONE
            st[CAN.S_GOT + leg] &= (seed >> 15) & 3
        sr = (seed >> 17) & 1
        hbt = (0, 150, 3)[(seed >> 18) % 3]
        er = (seed >> 20) % 3
        if CAN.can_post_plain(sa, sr, hbt, er) != K.can_post(sb, sr, hbt, er) or list(sa) != list(sb):
            bad[1] += 1
        t0 = (seed >> 2) - 0x8000000
        t1 = 150000 - (seed >> 11)
        if (CAN.rpdo_pack_plain(sa, t0, t1, ba) != K.rpdo_pack(sb, t0, t1, bb) or ba != bb
                or list(sa) != list(sb)):
            bad[2] += 1
    out["can_drain"] = [800, bad[0]]
    out["can_post"] = [4000, bad[1]]
    out["rpdo_pack"] = [4000, bad[2]]
    from firmware.drivers import mpu9250 as IMU
    r = bytearray(1 + IMU.PACKET_LEN)
    qa = array("i", [0] * 4)
    qb = array("i", [0] * 4)
    na = array("i", [0, 0])
    nb = array("i", [0, 0])
    bad = n = bad_p = 0
    for i in range(3000):
        for j in range(1, 17):
            seed = (seed * 1103515245 + 12345) & 0x3FFFFFFF
            r[j] = (seed >> 11) & 0xFF
        if i & 1:
            # a valid packet: the stand-in's (5 deg pitch) with its low bytes varied
            p = IMU_PKT
            for j in range(16):
                r[1 + j] = p[j] if (j & 3) < 2 else r[1 + j]
        for mount in (0, 1):
            n += 1
            a = IMU.dmp_quat_plain(r, mount, qa, na)
            if (a != K.dmp_quat(r, mount, qb, nb) or list(qa) != list(qb)
                    or list(na) != list(nb)):
                bad += 1
            if K.dmp_pitch is not None:
                # 10.13: decode and pitch in one call, against the twin
                pa = IMU.dmp_pitch_plain(r, mount, qa, na)
                if (pa != K.dmp_pitch(r, mount, qb, nb) or list(qa) != list(qb)
                        or list(na) != list(nb)):
                    bad_p += 1
    out["dmp_quat"] = [n, bad]
    if K.dmp_pitch is not None:
        out["dmp_pitch"] = [n, bad_p]
    # sd_put (the log record gathered and stored in the SD ring, block opened and closed there)
    # against sdlog.sd_put_plain: two logs fed the same records, drained the same way (a ring
    # left full now and then, so the 0 return is taken too), each falling back to append()
    from firmware import hw as HW
    from firmware.control import loop as L
    from firmware.drivers import sdlog as SDL
    from hil_bench.stand_ins.chips.ramdisk import RamBlockDev
    meas = array("i", [0] * L.N_MEAS)
    outv = array("i", [0] * L.N_OUT)
    src = (meas, outv, HW._LOG_MAP)
    recs = [array("i", [0] * SDL.N_FIELDS), array("i", [0] * SDL.N_FIELDS)]
    devs = [RamBlockDev(64, fill=0), RamBlockDev(64, fill=0)]
    logs = [SDL.SdLog(d, ring_blocks=4) for d in devs]
    puts = (SDL.sd_put_plain, K.sd_put)
    bad = 0
    for i in range(1200):
        for j in range(L.N_MEAS):
            seed = (seed * 1103515245 + 12345) & 0x3FFFFFFF
            meas[j] = (seed >> 2) - (1 << 26)
        for j in range(L.N_OUT):
            seed = (seed * 1103515245 + 12345) & 0x3FFFFFFF
            outv[j] = (seed >> 2) - (1 << 26)
        rets = []
        for k in (0, 1):
            r = recs[k]
            r[SDL.I_TICK] = i
            r[SDL.I_TICK_US] = (seed >> 9) - 20000
            r[SDL.I_FAULTS] = seed
            got = puts[k](logs[k].ring, logs[k]._t, r, src)
            rets.append(got if got else -logs[k].append(r))
            if (seed >> 5) % 7 < 3:
                logs[k].background()
        if rets[0] != rets[1] or list(recs[0]) != list(recs[1]):
            bad += 1
    for k in (0, 1):
        logs[k].close()
    if devs[0].data != devs[1].data or list(logs[0]._t) != list(logs[1]._t):
        bad += 1
    out["sd_put"] = [1200, bad]
    try:
        from tests.firmware import sup_cases
    except ImportError:
        import sup_cases
    n, bad, seen = sup_cases.compare(3000, 1, K.sup_pre, K.sup_post)
    out["sup_pre_post"] = [n, bad]
    try:
        from tests.firmware import enc_cases
    except ImportError:
        import enc_cases
    n, bad, seen = enc_cases.compare(4000, 1, K.enc_read)
    out["enc_read"] = [n, bad, seen]        # seen: enc_cases' path bits, 0xffff = every path
    out["enc_read_words"] = list(enc_cases.every_word(K.enc_read))
    if K.read_fold is not None:
        try:
            from tests.firmware import glue_cases
        except ImportError:
            import glue_cases
        n, bad, bad_ref, neg = glue_cases.compare_read_fold(1500, 1, K.read_fold)
        out["read_fold"] = [n, bad + bad_ref, neg]     # neg: cases left for the full path
    if K.can_tick is not None:
        try:
            from tests.firmware import glue_cases
        except ImportError:
            import glue_cases
        n, bad, seen = glue_cases.compare_can_tick(1500, 1, K.can_tick)
        out["can_tick"] = [n, bad, seen]               # seen: 31 = every kind of result
    if K.gate_eval is not None:
        # 10.15: the knee gate's kinematics, kernel against twin and the old evaluate()
        try:
            from tests.firmware import gate_cases
        except ImportError:
            import gate_cases
        out["gate_eval"] = list(gate_cases.compare(1500, 11, K.gate_eval))
    if K.stp_poll is not None:
        # 10.15: the clutch poll, kernel against twin on test_stepper's scripted replies
        try:
            from tests.firmware import stp_cases
        except ImportError:
            import stp_cases
        out["stp_poll"] = list(stp_cases.compare(6000, 7))
    if K.imu_poll is not None:
        # 10.15: the IMU poll, kernel against twin on a scripted FIFO
        try:
            from tests.firmware import imu_cases
        except ImportError:
            import imu_cases
        out["imu_poll"] = list(imu_cases.compare(6000, 3))
    return out


def main(argv):
    global SESSION
    if argv[-1] == "plain":
        argv = argv[:-1]
    short = "short" in argv
    if short:
        SESSION = SHORT_SESSION
        argv = [a for a in argv if a != "short"]
    mode = argv[1] if len(argv) > 1 else "ticks"
    out = {"runtime": runtime_name(), "mode": mode, "viper_kernels": K.parity_even is not None}
    if mode == "ticks":
        repeats = int(argv[2]) if len(argv) > 2 else 5
        out["calibration"] = calib()
        costs = stub_costs()
        out["stub_costs_ns"] = costs
        out["drivers"] = time_drivers(costs, repeats)
        if not short:
            out["loopback"] = time_loopback(repeats)
        out["session"] = "short" if short else "default"
    elif mode == "profile":
        costs = stub_costs()
        out["stub_costs_ns"] = costs
        out["profile"] = profile(costs)
    elif mode == "background":
        out["background"] = background_and_heap()
    elif mode == "kernels":
        out["kernels_equal"] = kernels_equal()
    elif mode == "residue":
        costs = stub_costs()
        out["stub_costs_ns"] = costs
        out["residue"] = residue(costs)
    elif mode == "logparts":
        out["log_parts_ns"] = log_parts()
    elif mode == "glue":
        out["glue"] = glue()
    elif mode == "clock":
        out["clock"] = clock_check()
    elif mode == "calib":
        out["calibration"] = calib()
    else:
        print("unknown mode %s" % mode)
        return 2
    print("PERF " + json.dumps(out))
    return 0


sys.exit(main(sys.argv))
