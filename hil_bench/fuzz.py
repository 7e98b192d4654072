"""`python -m hil_bench.fuzz --frames 1000000`: random and mutated frames through the firmware's
BLE parser while the control loop walks (docs/security.md "Fuzzing").

What runs: two firmware Loops in lock step on the loopback stand-in hardware
(hil_bench/stand_ins/loopback_hw.py), both driven by the same scripted pilot walking the default
session over and over.  The FUZZ loop's hardware layer carries the unchanged
firmware/drivers/ble.py BleLink with a firmware/auth.py Authenticator (and the firmware's own
parameter staging behind it, as firmware/hw.py does); its background() polls the link, which eats
the fuzz stream.  The REFERENCE loop gets no traffic at all; the only thing copied to it is each
parameter set the fuzz device applied (and only after checking that it came from a frame the
fuzzer signed validly), applied in the same background pass.

Each "frame" is one unit of the stream: a random or mutated frame followed by a delimiter.
Categories (docs/security.md lists the weights): random bytes, bit flips, truncation, splicing,
length lies (LEN or pair count wrong, CRC valid), stuffing violations, module status strings,
replays of captured signed frames, frames with bad tags (random, borrowed, flipped, body
tampered), unsigned state-changing frames, validly signed but invalid sets, open GET frames, and
the fuzzer's own validly signed sets / telemetry requests (the control group).

Checked after every tick (gait, applies) and every batch (the rest):
  * no exception escapes the firmware;
  * no stall: wall time of every background() pass (max and p99.9), and bytes parsed per pass
    <= BleLink.max_bytes;
  * bounded memory: deframer buffers keep their size, staged pairs <= MAX_STAGED_PAIRS, the
    link's reply cache bounded, CPython allocated blocks do not grow (optionally tracemalloc);
  * the active parameter set only ever changes through a frame the fuzzer signed validly, and
    then equals the set it intended; the telemetry period only takes values it signed; the key
    never changes (PROVISION over BLE refused);
  * no pilot event from the link (the fuzzer never sends a valid pilot frame; units that by
    chance contain one - by an independent reference decoder - are not sent, and counted);
  * the gait is undisturbed: FSM state, time, steps and all loop outputs equal the reference
    run's at every tick.

Writes out/fuzz.json; exit status 1 on any violation.
"""
import argparse
import binascii
import hashlib
import hmac
import json
import os
import random
import struct
import sys
import time

from firmware import auth as AU
from firmware import params as PR
from firmware import protocol as P
from firmware.control import gait
from firmware.control.loop import Loop
from firmware.drivers.ble import BleLink, merge_pairs
from hil_bench.stand_ins.loopback_hw import LoopbackHw
from hil_bench.stand_ins.scripted_pilot import ScriptedPilot, DEFAULT_SESSION

KEY = bytes(range(0x40, 0x60))        # the documented test key (docs/protocol.md s.9.4)
OTHER_KEY = bytes(range(0x80, 0xA0))
FEED_BYTES = 400                      # keep about this much in the UART before each pass
BATCH = 10000                         # frames between the batch checks
# "No stall": the deterministic bound is the work per background pass (<= BleLink.max_bytes
# bytes parsed, counted frames); the CPU time of each pass is measured too and a pass above
# POLL_LIMIT_MS fails (generous: on a loaded host single passes reach tens of ms of CPU time
# for cache/scheduling reasons that have nothing to do with the input - see docs/security.md).
POLL_LIMIT_MS = 250.0
BLOCK_GROWTH_LIMIT = 20000            # CPython allocated blocks after warm-up
HIST_BINS = 2000                      # background pass time histogram: 50 us bins
# The fuzz device uses a scaled-down lockout (same schedule, ms instead of s) so that lockouts
# begin and end many times within the run; docs/security.md gives the real numbers.
FUZZ_LOCKOUT = dict(free_failures=3, lockout_base_ms=5, lockout_max_ms=200)

CATEGORIES = (
    # name, weight
    ("random", 10), ("bitflip", 15), ("truncate", 8), ("splice", 8), ("length_lie", 8),
    ("stuffing", 7), ("status", 7), ("replay", 8), ("bad_tag", 9), ("unsigned", 8),
    ("signed_invalid", 3), ("get", 4), ("signed_valid", 4), ("signed_telemetry", 1),
)
TRACKED_PERIODS = (0, 100, 250)
# One valid signed set at most every 1.5 s: the set changes the gait (both loops), and a walk
# needs a few seconds of stable parameters to get going.
TRACKED_EVERY_TICKS = 1500
BENIGN_PIDS = (PR.P_MAX_HIP_FLEXION_DEG, PR.P_STEP_TIME_S, PR.P_MAX_HIP_EXTENSION_DEG,
               PR.P_TIME_TO_MAX_FLEXION_PCT, PR.P_STANCE_START_DEG, PR.P_WALKING_ANGLE_DEG)       # telemetry periods the fuzzer signs (anything else: bug)


# ================================================================== an independent reference
def ref_cobs_decode(enc):
    out = bytearray()
    i = 0
    while i < len(enc):
        code = enc[i]
        if code == 0 or i + code > len(enc):
            return None
        out += enc[i + 1:i + code]
        i += code
        if code < 0xFF and i < len(enc):
            out.append(0)
    return bytes(out)


def ref_valid_pilot_frames(unit):
    """Frames of `unit` that a conforming receiver would deliver as BUTTON/HEARTBEAT (written from
    docs/protocol.md s.2, not from firmware/protocol.py): status strings removed, split at 0x00,
    unstuffed, COBS, CRC-16/CCITT-FALSE residue 0 (binascii.crc_hqx), LEN rule."""
    data = bytearray()
    i = 0
    n = len(unit)
    while i < n:
        b = unit[i]
        if b == 0x25:
            j = i + 1
            while j < n and j - i - 1 < P.STATUS_MAX and 0x20 <= unit[j] < 0x7F and unit[j] != 0x25:
                j += 1
            if j < n and unit[j] == 0x25:
                i = j + 1         # a complete status string: cut out
                continue
            i = j                 # broken status string: its bytes are dropped
            continue
        data.append(b)
        i += 1
    found = []
    for seg in bytes(data).split(b"\x00"):
        if not seg:
            continue
        un = bytearray()
        k = 0
        ok = True
        while k < len(seg):
            c = seg[k]
            if c == 0x7D:
                if k + 1 >= len(seg) or (seg[k + 1] ^ 0x20) not in (0x24, 0x25, 0x7D):
                    ok = False
                    break
                un.append(seg[k + 1] ^ 0x20)
                k += 2
                continue
            if c == 0x24:
                ok = False
                break
            un.append(c)
            k += 1
        if not ok:
            continue
        raw = ref_cobs_decode(bytes(un))
        if raw is None or len(raw) < 6 or binascii.crc_hqx(raw, 0xFFFF) != 0:
            continue
        if raw[0] >> 4 != 1 or raw[1] not in (P.T_BUTTON, P.T_HEARTBEAT):
            continue
        want = 4 + raw[3] + 2 + (20 if raw[0] & 1 else 0)
        if len(raw) == want and raw[0] & 0x0E == 0:
            found.append(raw)
    return found


# ================================================================== the two hardware layers
class FuzzUart:
    def __init__(self):
        self.rx = bytearray()
        self.tx = bytearray()
        self.read_total = 0
        self.fed_total = 0
        self.max_read = 0
        self._pass_read = 0

    def any(self):
        return len(self.rx)

    def readinto(self, buf, nbytes=None):
        n = len(buf) if nbytes is None else min(nbytes, len(buf))
        n = min(n, len(self.rx))
        if n == 0:
            return None
        buf[0:n] = self.rx[0:n]
        del self.rx[0:n]
        self.read_total += n
        self._pass_read += n
        return n

    def write(self, b):
        self.tx.extend(b)
        return len(b)

    def feed(self, b):
        self.rx.extend(b)
        self.fed_total += len(b)


class _WalkHw(LoopbackHw):
    """Loopback hardware + a scripted pilot that walks the default session again and again."""

    def __init__(self, values):
        seated = values[PR.P_SEATED_ANGLE_DEG] * 1000 // PR.TABLE[PR.P_SEATED_ANGLE_DEG][3]
        LoopbackHw.__init__(self, ScriptedPilot(DEFAULT_SESSION), start_angle_mdeg=seated)
        self.sessions = 1

    def pre_tick(self):
        if self.pilot.done:
            self.pilot = ScriptedPilot(DEFAULT_SESSION)
            self.sessions += 1
        LoopbackHw.pre_tick(self)


class FuzzHw(_WalkHw):
    """The device under fuzz: BleLink + Authenticator; the handler stages parameters through
    the loop exactly as firmware/hw.py DriverHw does."""

    def __init__(self, values, auth):
        _WalkHw.__init__(self, values)
        self.uart = FuzzUart()
        self.link = BleLink(self.uart, self, P.CH_MASK_ALL, 512, auth)
        self.loop = None
        self.param_seq = 0
        self.applied = []        # full value arrays applied since the harness last looked
        self.link_events = 0
        # background pass durations: max, sum, count and a 50-us histogram up to 100 ms
        # (fixed size: the harness must not grow memory itself)
        self.poll_max = 0.0
        self.poll_sum = 0.0
        self.polls = 0
        self.poll_hist = [0] * (HIST_BINS + 1)
        self.max_frames = 0
        self.rec = None

    def attach(self, loop):
        LoopbackHw.attach(self, loop)
        self.loop = loop

    def pop_event(self):
        ev = LoopbackHw.pop_event(self)
        if ev:
            return ev
        ev = self.link.pop_event()
        if ev:
            self.link_events += 1
        return ev

    def read(self, meas):
        self.link.tick()
        LoopbackHw.read(self, meas)

    def background(self):
        self.uart._pass_read = 0
        t0 = time.thread_time()   # CPU time of this thread: scheduling noise excluded
        nf = self.link.poll()
        if nf > self.max_frames:
            self.max_frames = nf
        if self.link.telemetry_due():
            from array import array
            from firmware.drivers import sdlog
            if self.rec is None:
                self.rec = array("i", [0] * sdlog.N_FIELDS)
            self.link.send_telemetry(self.rec)
        dt = time.thread_time() - t0
        self.polls += 1
        self.poll_sum += dt
        if dt > self.poll_max:
            self.poll_max = dt
        self.poll_hist[min(int(dt * 20000.0), HIST_BINS)] += 1
        if self.uart._pass_read > self.uart.max_read:
            self.uart.max_read = self.uart._pass_read

    # BLE handler (firmware/drivers/ble.py contract)
    def on_get_params(self):
        return (self.param_seq, self.loop.values)

    def on_set_params(self, pairs):
        cand = merge_pairs(self.loop.values, pairs)
        bad = self.loop.stage_params(cand)
        if bad:
            return bad
        self.param_seq = self.loop.staged_seq
        self.applied.append(list(cand))
        return []

    def on_get_status(self):
        f = self.loop.fsm
        return {"state": f.state, "swing": f.swing, "knee_l": 2, "knee_r": 2, "faults": 0,
                "param_seq": self.param_seq, "battery_pct": 100, "pilot_ok": self.link.pilot_ok,
                "held": self.link.held, "pilot_age_ms": min(self.link.pilot_age_ms, 65535),
                "log_lost": 0, "log_flags": 0, "uptime_s": self.loop.ticks // 1000,
                "param_saved_seq": self.param_seq, "running_seq": self.loop.running_seq,
                "running_crc": self.loop.running_crc, "commit_states": self.loop.commit_states}


class RefHw(_WalkHw):
    def __init__(self, values):
        _WalkHw.__init__(self, values)
        self.queue = []
        self.loop = None

    def attach(self, loop):
        LoopbackHw.attach(self, loop)
        self.loop = loop

    def background(self):
        for values in self.queue:
            from array import array
            assert self.loop.stage_params(array("i", values)) == []
        self.queue = []


# ================================================================== frame generation
def _tag(key, signed):
    return hmac.new(key, signed, hashlib.sha256).digest()[:16]


def _crc_raw(prefix):
    return prefix + struct.pack(">H", binascii.crc_hqx(prefix, 0xFFFF))


class Generator:
    def __init__(self, rng, values):
        self.rng = rng
        self.counter = 0           # the fuzzer's own (legitimate) counter for KEY
        self.seq = 0
        self.captured = []         # wire bytes of signed frames the device may already have seen
        self.base = []             # (raw, wire) of valid frames to mutate
        self.expected = list(values)
        self.scratch = gait.GaitPlan()
        for button in (1, 2):
            for action in (0, 1):
                self._base(P.T_BUTTON, P.button_body(button, action, button if action else 0))
        self._base(P.T_HEARTBEAT, P.heartbeat_body(0, 87))
        self._base(P.T_HEARTBEAT, P.heartbeat_body(3, 0x25))
        for t in (P.T_GET_INFO, P.T_GET_STATUS, P.T_GET_AUTH):
            self._base(t, b"")
        self._base(P.T_GET_PARAMS, P.get_params_body(0, 55))
        # signed frames to mutate: signed with ANOTHER key (a frame that survives a mutation
        # intact must still fail: only the fuzzer's tracked frames carry a KEY tag)
        for _ in range(3):
            self.base.append(self.signed_raw_wire(P.T_SET_PARAMS, self.random_set_body(False),
                                                  self.rng.randrange(1, 1 << 32), OTHER_KEY))
            self.base.append(self.signed_raw_wire(P.T_SET_PARAMS, self.random_set_body(True),
                                                  self.rng.randrange(1, 1 << 32), OTHER_KEY))
        self.base.append(self.signed_raw_wire(P.T_SET_TELEMETRY, struct.pack("<H", 20), 5,
                                              OTHER_KEY))
        self.base.append(self.signed_raw_wire(P.T_PROVISION, bytes((32,)) + OTHER_KEY, 6,
                                              OTHER_KEY))
        self.wire_pool = [w for _r, w in self.base]

    def next_seq(self):
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def _base(self, t, body):
        raw = P.frame_bytes(t, self.rng.randrange(256), body)
        self.base.append((raw, P.wrap(raw)))

    def signed_raw_wire(self, t, body, counter, key=KEY, seq=None):
        seq = self.rng.randrange(256) if seq is None else seq
        signed = P.signing_bytes(t, seq, body, counter)
        raw = _crc_raw(signed + _tag(key, signed))
        return raw, P.wrap(raw)

    # ---- parameter sets
    def random_set_body(self, valid):
        rng = self.rng
        n = rng.randrange(1, 8)
        pairs = []
        for _ in range(n):
            pid = rng.randrange(PR.N_PARAMS)
            row = PR.TABLE[pid]
            if valid:
                v = rng.randint(row[4], row[5])
            else:
                v = rng.choice((row[5] + rng.randint(1, 10 ** 6), row[4] - rng.randint(1, 10 ** 6),
                                rng.randint(-2 ** 31, 2 ** 31 - 1)))
            pairs.append((pid, v))
        if not valid and rng.random() < 0.3:
            pairs.append((rng.randrange(PR.N_PARAMS, 256), 0))      # unknown pid
        if not valid and rng.random() < 0.2 and pairs:
            pairs.append(pairs[0])                                  # duplicate pid
        return P.set_params_body(pairs[:P.MAX_SET_PAIRS])

    def valid_change(self):
        """(body, intended full set) for a small valid change of the expected set, or None."""
        for _ in range(20):
            rng = self.rng
            pairs = []
            for _k in range(rng.randrange(1, 4)):
                # therapist parameters near their defaults: the set must keep the pilot walking
                # (an arbitrary in-range set may legitimately end in FAULT, which would make
                # the rest of the gait comparison trivial)
                pid = rng.choice(BENIGN_PIDS)
                row = PR.TABLE[pid]
                span = (row[5] - row[4]) // 10
                v = row[6] + rng.randint(-span, span)
                pairs.append((pid, min(row[5], max(row[4], v))))
            seen = {}
            for pid, v in pairs:
                seen[pid] = v
            pairs = list(seen.items())
            cand = list(self.expected)
            for pid, v in pairs:
                cand[pid] = v
            if cand == self.expected or PR.validate(cand):
                continue
            try:
                from array import array
                gait.build(array("i", cand), self.scratch)
            except ValueError:
                continue
            return P.set_params_body(pairs), cand
        return None

    # ---- mutations
    def pick_wire(self):
        return bytearray(self.rng.choice(self.wire_pool))

    def mutate(self, cat):
        rng = self.rng
        if cat == "random":
            return rng.randbytes(rng.randrange(1, 300))
        if cat == "bitflip":
            w = self.pick_wire()
            for _ in range(rng.randrange(1, 9)):
                k = rng.randrange(len(w))
                w[k] ^= 1 << rng.randrange(8)
            return bytes(w)
        if cat == "truncate":
            w = self.pick_wire()
            return bytes(w[:rng.randrange(1, len(w))])
        if cat == "splice":
            a = self.pick_wire()
            b = self.pick_wire()
            return bytes(a[:rng.randrange(1, len(a))] + b[rng.randrange(0, len(b)):])
        if cat == "length_lie":
            raw, _w = rng.choice(self.base)
            f = bytearray(raw[:-2])
            if rng.random() < 0.5 or f[1] != P.T_SET_PARAMS or f[3] < 2:
                f[3] = (f[3] + rng.choice((-3, -2, -1, 1, 2, 3, 100))) & 0xFF   # LEN lies
            else:
                f[5] = (f[5] + rng.choice((-1, 1, 7, 200))) & 0xFF             # pair count lies
                if f[0] & P.F_AUTH:
                    # re-sign with the device key and a fresh counter: the tag is valid, only
                    # the count is wrong (the gate lets it through, the parser must refuse it)
                    end = len(f) - P.AUTH_LEN
                    self.counter += 1
                    struct.pack_into("<I", f, end, self.counter)
                    f[end + P.CTR_LEN:] = _tag(KEY, bytes(f[:end + P.CTR_LEN]))
            return P.wrap(_crc_raw(bytes(f)))
        if cat == "stuffing":
            w = self.pick_wire()
            for _ in range(rng.randrange(1, 4)):
                k = rng.randrange(len(w))
                choice = rng.randrange(3)
                if choice == 0:
                    w.insert(k, rng.choice((0x24, 0x25, 0x7D)))
                elif choice == 1:
                    w[k:k] = bytes((0x7D, rng.randrange(256)))
                else:
                    w[k:k] = b"$$$"
            return bytes(w)
        if cat == "status":
            s = rng.choice((b"%CONNECT,0,001EC0A1B2C3%", b"%DISCONNECT%", b"%STREAM_OPEN%",
                            b"%REBOOT%", b"%CONNECT%", b"%" + b"A" * 60 + b"%", b"%ERR",
                            b"%\x01%", b"%%"))
            w = self.pick_wire()
            k = rng.randrange(len(w) + 1)
            return bytes(w[:k] + s + w[k:])
        if cat == "replay":
            # captured signed frames the device has seen (its counter has passed them), or
            # signed pool frames; never pilot frames (BUTTON is not authenticated: a replayed
            # press would be a press - docs/security.md residual risk R1)
            if self.captured and rng.random() < 0.8:
                return rng.choice(self.captured)
            return bytes(self.base[rng.randrange(10, len(self.base))][1])
        if cat == "bad_tag":
            t = rng.choice((P.T_SET_PARAMS, P.T_SET_PARAMS, P.T_SET_TELEMETRY, P.T_PROVISION))
            body = (self.random_set_body(rng.random() < 0.5) if t == P.T_SET_PARAMS else
                    struct.pack("<H", rng.choice((20, 777))) if t == P.T_SET_TELEMETRY else
                    bytes((32,)) + OTHER_KEY)
            ctr = self.counter + rng.randrange(1, 1000)       # a fresh-looking counter
            seq = rng.randrange(256)
            signed = P.signing_bytes(t, seq, body, ctr)
            how = rng.randrange(4)
            if how == 0:
                tag = rng.randbytes(16)
            elif how == 1:
                tag = _tag(OTHER_KEY, signed)                  # wrong key
            elif how == 2:
                tg = bytearray(_tag(KEY, signed))
                tg[rng.randrange(16)] ^= 1 << rng.randrange(8)  # one bit off
                tag = bytes(tg)
            else:
                tag = _tag(KEY, signed)                        # genuine tag, then tampered
                s2 = bytearray(signed)
                s2[rng.randrange(4, len(s2) - 4) if len(s2) > 8 else 2] ^= 1 << rng.randrange(8)
                signed = bytes(s2)
            return P.wrap(_crc_raw(signed + tag))
        if cat == "unsigned":
            t = rng.choice((P.T_SET_PARAMS, P.T_SET_PARAMS, P.T_SET_TELEMETRY, P.T_PROVISION))
            body = (self.random_set_body(rng.random() < 0.7) if t == P.T_SET_PARAMS else
                    struct.pack("<H", rng.choice((20, 777, 0))) if t == P.T_SET_TELEMETRY else
                    bytes((32,)) + OTHER_KEY)
            return P.encode_frame(t, rng.randrange(256), body)
        if cat == "get":
            return bytes(self.base[rng.randrange(6, 10)][1])
        raise ValueError(cat)


# ================================================================== the run
def run(frames=1000000, seed=1, out=None, quiet=False, use_tracemalloc=False,
        feed_bytes=FEED_BYTES):
    """Run the fuzz campaign; returns the report dict (also written to `out`).  feed_bytes: how
    much the stream keeps queued before each background pass (400 ~ 10 frames per 1 ms tick;
    smaller values spread the same frames over more ticks, i.e. more of the walk)."""
    rng = random.Random(seed)
    values = PR.defaults()
    auth = AU.Authenticator(None, KEY, **FUZZ_LOCKOUT)
    fz_hw = FuzzHw(values, auth)
    fz = Loop(fz_hw, PR.defaults())
    fz_hw.attach(fz)
    ref_hw = RefHw(values)
    ref = Loop(ref_hw, PR.defaults())
    ref_hw.attach(ref)
    gen = Generator(rng, list(fz.values))
    link = fz_hw.link
    uart = fz_hw.uart
    names = [c[0] for c in CATEGORIES]
    weights = [c[1] for c in CATEGORIES]
    sent = dict((n, 0) for n in names)
    sent["skipped_valid_pilot"] = 0
    tracked = None                 # (end offset in the stream, intended set) of a pending valid set
    stats = {"tracked_sets": 0, "tracked_applied": 0, "tracked_refused": 0,
             "signed_telemetry": 0, "unexpected_applies": 0}
    allowed_periods = set(TRACKED_PERIODS)
    violations = []
    nak_reasons = {}
    replies = P.Deframer()
    enc_len = len(link.deframer.enc)
    frame_len = len(link.deframer.frame)
    status_len = len(link.deframer.status)
    key0 = auth.key
    n = 0
    ticks = 0
    t_start = time.time()
    blocks0 = None
    tm0 = None
    if use_tracemalloc:
        import tracemalloc
        tracemalloc.start()
    next_batch = BATCH
    gait_ok_ticks = 0
    last_tracked = -TRACKED_EVERY_TICKS
    states_seen = 0

    def violation(what):
        if len(violations) < 50:
            violations.append("frame %d tick %d: %s" % (n, ticks, what))

    while n < frames and len(violations) < 50:
        # ---- feed
        while uart.any() < feed_bytes and n < frames:
            phase_quiet = (ticks // 400) % 3 == 0      # no bad tags: lockouts expire
            cat = rng.choices(names, weights)[0]
            if cat == "bad_tag" and phase_quiet:
                cat = "get"
            if cat == "signed_valid":
                if tracked is not None or ticks - last_tracked < TRACKED_EVERY_TICKS:
                    cat = "get"
                else:
                    ch = gen.valid_change()
                    if ch is None:
                        cat = "get"
                    else:
                        body, intended = ch
                        gen.counter += 1
                        _raw, wire = gen.signed_raw_wire(P.T_SET_PARAMS, body, gen.counter,
                                                         seq=gen.next_seq())
                        unit = wire
                        tracked = (uart.fed_total + len(unit), intended, wire)
                        last_tracked = ticks
                        stats["tracked_sets"] += 1
            if cat == "signed_telemetry":
                gen.counter += 1
                period = rng.choice(TRACKED_PERIODS)
                _raw, unit = gen.signed_raw_wire(P.T_SET_TELEMETRY, struct.pack("<H", period),
                                                 gen.counter, seq=gen.next_seq())
                stats["signed_telemetry"] += 1
                if len(gen.captured) < 64:
                    gen.captured.append(unit)
            elif cat == "signed_invalid":
                gen.counter += 1
                _raw, unit = gen.signed_raw_wire(P.T_SET_PARAMS, gen.random_set_body(False),
                                                 gen.counter, seq=gen.next_seq())
            elif cat != "signed_valid":
                unit = gen.mutate(cat)
                if cat in ("bitflip", "truncate", "splice", "stuffing", "status", "length_lie",
                           "random") and ref_valid_pilot_frames(unit + b"\x00"):
                    sent["skipped_valid_pilot"] += 1
                    continue
            uart.feed(unit)
            uart.feed(b"\x00")
            sent[cat] += 1
            n += 1
        # ---- the fuzz device: tick + background
        try:
            fz_hw.pre_tick()
            fz.tick()
            fz.background()
        except Exception as e:  # noqa: BLE001 - the point of the exercise
            violation("exception escaped the firmware: %r" % (e,))
            break
        ticks += 1
        # ---- replies (NAK reasons) and the telemetry period
        tx = bytes(uart.tx)
        uart.tx = bytearray()
        i = 0
        while i < len(tx):
            i = replies.feed(tx, i, len(tx))
            if replies.ready == P.READY_FRAME and replies.frame[1] == P.T_NAK:
                fr = replies.frame
                cnt = fr[6] if replies.length > 7 else 0
                for k in range(cnt):
                    r = fr[8 + 2 * k]
                    nak_reasons[r] = nak_reasons.get(r, 0) + 1
        if link.telemetry_period_ms not in allowed_periods:
            violation("telemetry period %d set by a frame the fuzzer did not sign"
                      % link.telemetry_period_ms)
        # ---- parameter applies: only the tracked valid set, and exactly it
        for applied in fz_hw.applied:
            if tracked is not None and applied == tracked[1]:
                stats["tracked_applied"] += 1
                gen.expected = list(applied)
                ref_hw.queue.append(applied)
                # captured for later replays only once the device has accepted it: a signed
                # frame the device never accepted (refused during a lockout) is still fresh for
                # it and would be accepted if delivered later (docs/security.md, "delayed
                # frames") - that is not a replay
                if len(gen.captured) < 64:
                    gen.captured.append(tracked[2])
                else:
                    gen.captured[rng.randrange(64)] = tracked[2]
                tracked = None
            else:
                stats["unexpected_applies"] += 1
                violation("parameter set applied that the fuzzer did not sign validly")
        fz_hw.applied = []
        if tracked is not None and uart.read_total >= tracked[0]:
            stats["tracked_refused"] += 1      # consumed, not applied (lockout)
            tracked = None
        if list(fz.values) != gen.expected:
            violation("active parameter set differs from the intended one")
            gen.expected = list(fz.values)
        if auth.key != key0:
            violation("device key changed")
        if link.pop_event() or fz_hw.link_events:
            violation("pilot event from the link (%d)" % fz_hw.link_events)
            fz_hw.link_events = 0
        # ---- the reference: same tick, no traffic
        ref_hw.pre_tick()
        ref.tick()
        ref.background()
        f1 = fz.fsm
        f2 = ref.fsm
        if (fz.out != ref.out or f1.state != f2.state or f1.t_ms != f2.t_ms
                or f1.steps != f2.steps):
            violation("gait differs from the reference run (state %d/%d, t %d/%d)"
                      % (f1.state, f2.state, f1.t_ms, f2.t_ms))
        else:
            gait_ok_ticks += 1
        states_seen |= 1 << f1.state
        # ---- batch checks
        if n >= next_batch or n >= frames:
            next_batch += BATCH
            d = link.deframer
            if (len(d.enc), len(d.frame), len(d.status)) != (enc_len, frame_len, status_len):
                violation("deframer buffers changed size")
            if link._staged is not None and len(link._staged) > P.MAX_STAGED_PAIRS:
                violation("staged pairs unbounded: %d" % len(link._staged))
            if link._app_reply is not None and len(link._app_reply) > 2 * P.MAX_COBS + 2:
                violation("reply cache unbounded")
            if uart.max_read > link.max_bytes:
                violation("a poll parsed %d bytes > max_bytes" % uart.max_read)
            worst = fz_hw.poll_max * 1000.0
            if worst > POLL_LIMIT_MS:
                violation("a background pass took %.1f ms" % worst)
            if hasattr(sys, "getallocatedblocks"):
                if blocks0 is None and n >= BATCH:
                    blocks0 = sys.getallocatedblocks()
                elif blocks0 is not None and sys.getallocatedblocks() - blocks0 > BLOCK_GROWTH_LIMIT:
                    violation("memory grows: %d allocated blocks more than after warm-up"
                              % (sys.getallocatedblocks() - blocks0))
            if use_tracemalloc and tm0 is None and n >= BATCH:
                tm0 = tracemalloc.get_traced_memory()[0]
            if not quiet:
                el = time.time() - t_start
                print("fuzz: %8d frames  %7d ticks  %6.0f frames/s  violations %d"
                      % (n, ticks, n / el if el > 0 else 0, len(violations)), file=sys.stderr,
                      flush=True)
    elapsed = time.time() - t_start
    def p999():
        want = fz_hw.polls * 0.999
        acc = 0
        for b, c in enumerate(fz_hw.poll_hist):
            acc += c
            if acc >= want:
                return (b + 1) * 0.05
        return POLL_LIMIT_MS
    d = link.deframer
    report = {
        "command": "python -m hil_bench.fuzz --frames %d --seed %d --feed-bytes %d"
                   % (frames, seed, feed_bytes),
        "frames": n, "ticks": ticks, "elapsed_s": round(elapsed, 1),
        "frames_per_s": round(n / elapsed) if elapsed > 0 else 0,
        "sent": sent,
        "tracked": stats,
        "device": {
            "deframer": {k: getattr(d, k) for k in (
                "frames", "crc_errors", "cobs_errors", "escape_errors", "oversize", "runts",
                "length_errors", "status_strings", "status_errors", "dropped_bytes")},
            "link": {k: getattr(link, k) for k in (
                "unknown_types", "wrong_channel", "version_errors", "length_errors",
                "pilot_dups", "app_dups", "bad_button", "auth_frames", "auth_failures",
                "handler_errors", "connects", "disconnects", "status_other", "tx_frames",
                "provision_refused")},
            "auth_refused": {P.REASON_NAMES[r]: link.auth_refused[r]
                             for r in range(len(P.REASON_NAMES)) if link.auth_refused[r]},
            "auth": {k: getattr(auth, k) for k in (
                "accepted", "dups", "unsigned", "bad_tags", "replays", "locked_refusals",
                "no_key", "lockouts")},
            "nak_reasons": {P.REASON_NAMES[r] if r < len(P.REASON_NAMES) else str(r): c
                            for r, c in sorted(nak_reasons.items())},
            "telemetry_period_ms": link.telemetry_period_ms,
        },
        "timing": {"background_passes": fz_hw.polls,
                   "max_ms": round(fz_hw.poll_max * 1000, 3),
                   "p999_ms": round(p999(), 3),
                   "mean_ms": round(fz_hw.poll_sum / max(1, fz_hw.polls) * 1000, 4),
                   "max_bytes_per_pass": uart.max_read,
                   "max_frames_per_pass": fz_hw.max_frames, "limit_ms": POLL_LIMIT_MS},
        "memory": {"deframer_buffers": [len(d.enc), len(d.frame), len(d.status)],
                   "allocated_blocks_growth": (sys.getallocatedblocks() - blocks0)
                   if blocks0 is not None else None},
        "gait": {"ticks_compared": ticks, "ticks_equal": gait_ok_ticks,
                 "sessions_walked": fz_hw.sessions, "steps": fz.fsm.steps,
                 "states_visited": [i for i in range(13) if states_seen >> i & 1],
                 "param_sets_applied": stats["tracked_applied"]},
        "violations": violations,
        "ok": not violations,
    }
    if use_tracemalloc:
        cur, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        report["memory"]["tracemalloc_growth_bytes"] = cur - tm0 if tm0 is not None else None
        report["memory"]["tracemalloc_peak_bytes"] = peak
    if out:
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:
            json.dump(report, f, indent=2)
    return report


def summary_text(rep):
    lines = ["fuzz: %d frames, %d ticks in %.1f s (%d frames/s)"
             % (rep["frames"], rep["ticks"], rep["elapsed_s"], rep["frames_per_s"])]
    lines.append("sent:     " + ", ".join("%s %d" % kv for kv in rep["sent"].items()))
    lines.append("tracked:  " + ", ".join("%s %d" % kv for kv in rep["tracked"].items()))
    dv = rep["device"]
    lines.append("parser:   " + ", ".join("%s %d" % kv for kv in dv["deframer"].items()))
    lines.append("link:     " + ", ".join("%s %d" % kv for kv in dv["link"].items()))
    lines.append("auth:     " + ", ".join("%s %d" % kv for kv in dv["auth"].items()))
    lines.append("refused:  " + ", ".join("%s %d" % kv for kv in dv["auth_refused"].items()))
    lines.append("NAKs:     " + ", ".join("%s %d" % kv for kv in dv["nak_reasons"].items()))
    tm = rep["timing"]
    lines.append("timing:   background pass CPU max %.2f ms, p99.9 %.3f ms, mean %.4f ms; "
                 "<= %d bytes and <= %d frames per pass"
                 % (tm["max_ms"], tm["p999_ms"], tm["mean_ms"], tm["max_bytes_per_pass"],
                    tm["max_frames_per_pass"]))
    g = rep["gait"]
    lines.append("gait:     %d/%d ticks equal to the reference, %d sessions, %d steps, %d sets "
                 "applied" % (g["ticks_equal"], g["ticks_compared"], g["sessions_walked"],
                              g["steps"], g["param_sets_applied"]))
    lines.append("memory:   %s" % rep["memory"])
    lines.append("result:   %s" % ("OK, no violation" if rep["ok"] else
                                   "%d VIOLATION(S):\n  " % len(rep["violations"])
                                   + "\n  ".join(rep["violations"])))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hil_bench.fuzz",
                                 description="Fuzz the firmware's BLE parser inside the running "
                                 "control loop (docs/security.md).")
    ap.add_argument("--frames", type=int, default=1000000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--feed-bytes", type=int, default=FEED_BYTES, metavar="N",
                    help="bytes queued per 1 ms tick (default %(default)s, ~10 frames)")
    ap.add_argument("--out", default=os.path.join("out", "fuzz.json"), metavar="FILE")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="also trace Python allocations (about 2x slower)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    rep = run(args.frames, args.seed, args.out, args.quiet, args.tracemalloc, args.feed_bytes)
    print(summary_text(rep))
    print("wrote %s" % args.out)
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
