"""Bad input: the fuzz command (20,000-frame version of `make fuzz`) and hypothesis properties
that the existing suites do not already cover.

Already covered elsewhere, not repeated here: the raw parser on any bytes, fragments and status
strings, single-bit errors and the unsecured app channel never causing motion
(test_ble_parser_properties.py); validate() on any input, cross-rules, stage all-or-nothing,
serialisation and the A/B store (test_params_properties.py).  Added here:

* parser + authentication gate: arbitrary streams of unsigned, wrongly signed, replayed,
  re-signed-with-a-fixed-CRC and random frames through a BleLink WITH an Authenticator never
  change the parameters, the telemetry period or the key;
* a validly signed frame with any one byte changed (and the CRC fixed, as an attacker would) is
  refused; the counter model (strictly increasing) holds for any counter sequence;
* parameter validation through the signed link: any pairs either apply exactly (every value
  within the TABLE row's [min, max]) or change nothing;
* the SD log decoder (host_tools/logfmt.py): any bytes never raise; any corruption of a valid
  image never yields a record that was not written.

Tags are computed with Python's hmac module, independent of firmware/auth.py.
"""
import binascii
import hashlib
import hmac
import pathlib
import struct
import sys

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from byte_uart import ByteUart  # noqa: E402
from firmware import auth as AU
from firmware import params as PR
from firmware import protocol as P
from firmware.drivers import sdlog as S
from firmware.drivers.ble import BleLink, merge_pairs
from hil_bench import fuzz
from host_tools import logfmt

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from test_host_log import image_of, walk  # noqa: E402  (the log suite's image builder)

SETTINGS = settings(max_examples=120, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])
KEY = fuzz.KEY
OTHER = fuzz.OTHER_KEY


def tag(key, signed):
    return hmac.new(key, signed, hashlib.sha256).digest()[:16]


def signed_wire(key, t, seq, body, counter):
    sb = P.signing_bytes(t, seq, body, counter)
    return P.encode_frame(t, seq, body, P.F_AUTH, counter, tag(key, sb))


class Handler:
    def __init__(self):
        self.pset = PR.ParamSet()
        self.applied = 0

    def on_get_params(self):
        return self.pset.generation, self.pset.values

    def on_set_params(self, pairs):
        errs = self.pset.stage(merge_pairs(self.pset.values, pairs))
        if not errs:
            self.applied += 1
        return errs

    def on_get_status(self):
        return dict([(f[0], 0) for f in P.STATUS_FIELDS])


def rig(counter=0):
    u = ByteUart()
    h = Handler()
    au = AU.Authenticator(key=KEY)
    au.counter = counter
    return u, h, au, BleLink(u, h, P.CH_MASK_ALL, 512, au)


def feed(u, link, wire):
    u.rx += wire
    while u.rx:
        link.poll()
        link.tick()


# ---------------------------------------------------------------- the fuzz command, small
def test_fuzz_command_20000_frames():
    rep = fuzz.run(frames=20000, seed=3, quiet=True)
    assert rep["ok"], rep["violations"]
    assert rep["frames"] == 20000
    sent = rep["sent"]
    assert all(sent[name] > 0 for name, _w in fuzz.CATEGORIES), sent
    dev = rep["device"]
    # every kind of refusal happened, and yet nothing but the fuzzer's own valid sets applied
    for reason in ("auth", "replay", "locked"):
        assert dev["auth_refused"].get(reason, 0) > 0, dev["auth_refused"]
    assert dev["auth"]["bad_tags"] > 0 and dev["auth"]["lockouts"] > 0
    assert dev["link"]["provision_refused"] > 0
    assert rep["tracked"]["unexpected_applies"] == 0
    assert rep["gait"]["ticks_equal"] == rep["gait"]["ticks_compared"] == rep["ticks"]
    assert rep["timing"]["max_bytes_per_pass"] <= 512
    assert rep["memory"]["deframer_buffers"] == [P.MAX_COBS, P.MAX_FRAME, P.STATUS_MAX]


# ---------------------------------------------------------------- parser + authentication gate
def _set_body(data):
    pairs = data.draw(st.lists(st.tuples(st.integers(0, 255), st.integers(-2**31, 2**31 - 1)),
                               min_size=1, max_size=6))
    return P.set_params_body(pairs, data.draw(st.sampled_from((P.SP_FIRST, 0, P.SP_MORE, 3))))


@SETTINGS
@given(st.data())
def test_no_unauthenticated_stream_changes_state(data):
    u, h, au, link = rig(counter=1000)
    before = list(h.pset.values)
    for _ in range(data.draw(st.integers(1, 12))):
        kind = data.draw(st.sampled_from(("unsigned", "other_key", "old_counter", "random",
                                          "tampered")))
        t = data.draw(st.sampled_from((P.T_SET_PARAMS, P.T_SET_TELEMETRY, P.T_PROVISION)))
        body = (_set_body(data) if t == P.T_SET_PARAMS else
                data.draw(st.binary(min_size=2, max_size=2)) if t == P.T_SET_TELEMETRY else
                bytes((32,)) + OTHER)
        seq = data.draw(st.integers(0, 255))
        if kind == "unsigned":
            wire = P.encode_frame(t, seq, body)
        elif kind == "other_key":
            wire = signed_wire(OTHER, t, seq, body, data.draw(st.integers(1001, 2**32 - 1)))
        elif kind == "old_counter":
            wire = signed_wire(KEY, t, seq, body, data.draw(st.integers(0, 1000)))
        elif kind == "random":
            wire = data.draw(st.binary(max_size=300))
        else:
            c = data.draw(st.integers(1001, 2**32 - 1))
            sb = bytearray(P.signing_bytes(t, seq, body, c))
            tg = tag(KEY, bytes(sb))
            k = data.draw(st.integers(0, len(sb) - 1))
            sb[k] ^= data.draw(st.integers(1, 255))
            if (sb[0] >> 4) != P.VERSION or sb[0] & 0x0F != P.F_AUTH:
                continue   # not a signed frame any more: covered by "unsigned"/"random"
            raw = bytes(sb) + tg
            raw += struct.pack(">H", binascii.crc_hqx(raw, 0xFFFF))
            wire = P.wrap(raw)
        feed(u, link, wire)
    assert list(h.pset.values) == before and h.applied == 0
    assert link.telemetry_period_ms == 0 and au.key == KEY and au.accepted == 0
    assert link.pop_event() == 0


@SETTINGS
@given(st.integers(0, 300), st.integers(1, 255))
def test_any_changed_byte_of_a_signed_frame_is_refused(where, x):
    body = P.set_params_body([(PR.P_MAX_HIP_FLEXION_DEG, 30000)])
    sb = bytearray(P.signing_bytes(P.T_SET_PARAMS, 7, body, 5))
    tg = bytearray(tag(KEY, bytes(sb)))
    full = sb + tg
    k = where % len(full)
    full[k] ^= x
    if k == 0 or k == 3:     # VF / LEN: the frame no longer parses as a signed SET_PARAMS
        return
    raw = bytes(full) + struct.pack(">H", binascii.crc_hqx(bytes(full), 0xFFFF))
    u, h, au, link = rig()
    before = list(h.pset.values)
    feed(u, link, P.wrap(raw))
    assert list(h.pset.values) == before and au.accepted == 0


@SETTINGS
@given(st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=30))
def test_counter_acceptance_matches_the_strictly_increasing_model(counters):
    au = AU.Authenticator(key=KEY)
    last = 0
    for i, c in enumerate(counters):
        sb = P.signing_bytes(P.T_SET_PARAMS, i & 0xFF, b"", c)
        r = au.verify(sb, c, tag(KEY, sb), 0)
        if c > last:
            assert r == AU.A_OK
            last = c
        else:
            assert r in (AU.A_REPLAY, AU.A_DUP)
            assert r != AU.A_DUP or (c == last and counters[i - 1] == c and i > 0)


# ---------------------------------------------------------------- validation through the link
@SETTINGS
@given(st.lists(st.tuples(st.integers(0, PR.N_PARAMS + 3), st.integers(-2**31, 2**31 - 1)),
                min_size=1, max_size=8),
       st.lists(st.tuples(st.integers(0, PR.N_PARAMS - 1), st.floats(0, 1)), max_size=6))
def test_signed_sets_apply_exactly_or_not_at_all(wild, near):
    # mix wild values with in-range ones so both outcomes occur
    pairs = list(wild)
    for pid, f in near:
        r = PR.TABLE[pid]
        pairs.append((pid, int(r[4] + f * (r[5] - r[4]))))
    pairs = pairs[:P.MAX_SET_PAIRS]
    u, h, au, link = rig()
    before = list(h.pset.values)
    feed(u, link, signed_wire(KEY, P.T_SET_PARAMS, 1, P.set_params_body(pairs), 1))
    after = list(h.pset.values)
    if h.applied:
        want = list(before)
        for pid, v in pairs:
            want[pid] = v
        assert after == want
        for r in PR.TABLE:   # every value within its row's range (the table is the oracle)
            # rows whose default lies outside [min, max] take it as "derive" (0, e.g.
            # thigh_length_m from the height, Appendix A)
            assert r[4] <= after[r[0]] <= r[5] or after[r[0]] == r[6], r[1]
    else:
        assert after == before


# ---------------------------------------------------------------- SD log decoder
@SETTINGS
@given(st.binary(max_size=4 * S.BLOCK_SIZE))
def test_log_decoder_never_raises_on_garbage(data):
    records, rep = logfmt.decode(bytes(data))
    assert rep.records == len(records) <= (len(data) // S.BLOCK_SIZE) * S.RECORDS_PER_BLOCK


_IMG = None


def _image():
    global _IMG
    if _IMG is None:
        recs = walk()[:600]
        img, used = image_of(recs, blocks=200)
        _IMG = (recs, bytes(img), used)
    return _IMG


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, 10**7), st.integers(1, 255)), min_size=1, max_size=8))
def test_log_decoder_never_invents_records(damage):
    recs, img, used = _image()
    bad = bytearray(img)
    for pos, x in damage:
        bad[pos % len(bad)] ^= x
    records, rep = logfmt.decode(bytes(bad))
    written = set(tuple(r) for r in recs)
    assert all(tuple(r) in written for r in records)
    hit = set((pos % len(bad)) // S.BLOCK_SIZE for pos, _x in damage)
    assert len(records) >= len(recs) - len(hit) * S.RECORDS_PER_BLOCK
    assert set(rep.bad) | ({rep.torn_final} if rep.torn_final is not None else set()) <= hit
