"""The bench device's app channel, tried with a client written from the ICD alone
(tests/host/icd_client.py: no firmware/protocol.py, no host_tools), as issue 11 did:

* item 7  - a SET_PARAMS chunk longer than the ICD's maximum is NAKed R_BAD_LENGTH and nothing
            changes; a maximum-size chunk is applied and its ACK echo fits the 224-byte body;
* item 10 - replies are bound to their request: reads are answered fresh (a reused SEQ never
            gets an old answer), a byte-identical resend of a write gets the cached reply and is
            applied once.
"""
import struct

import pytest

pytest.importorskip("cobs.cobs")

import icd_client as C  # noqa: E402

TEST_KEY = bytes(range(0x40, 0x60))     # docs/protocol.md s.9.4, the bench device's key
MAX_SET_PAIRS_ICD = 42                  # docs/protocol.md s.4 / s.4.6
REPLY_CACHE_MS_ICD = 2000               # docs/protocol.md s.3.2


class App:
    """The ICD client on the bench's BLE twin (app side), in virtual time."""

    def __init__(self, bench):
        self.b = bench
        self.counter = None

    def exchange(self, wire_bytes, ticks=80):
        self.b.ble_twin.app_write(wire_bytes)
        self.b.run(ticks)
        return [f for f in C.frames(self.b.ble_twin.app_read()) if f[0] >= 0x20
                and f[0] != C.TELEMETRY]

    def one(self, wire_bytes, ticks=80):
        reps = self.exchange(wire_bytes, ticks)
        assert len(reps) == 1, reps
        return reps[0]

    def signed(self, msg_type, seq, body):
        if self.counter is None:
            t, _s, info = self.one(C.wire(C.GET_AUTH, 200))
            assert t == C.AUTH_INFO
            self.counter = struct.unpack_from("<BIIIH", info)[2]
        self.counter += 1
        return C.wire(msg_type, seq, body, TEST_KEY, self.counter)

    def values(self, seq=100):
        t, _s, body = self.one(C.wire(C.GET_INFO, seq))
        assert t == C.INFO
        n_params = body[1]
        out = []
        pseq = None
        while len(out) < n_params:
            t, _s, body = self.one(C.wire(C.GET_PARAMS, seq + 1 + len(out),
                                          bytes((len(out), 0))))
            assert t == C.PARAMS
            first, pseq, vals = C.parse_params(body)
            assert first == len(out)
            out += vals[:n_params - first]
        return pseq, out

    def status_param_seq(self, seq):
        t, _s, body = self.one(C.wire(C.GET_STATUS, seq))
        assert t == C.STATUS
        return struct.unpack_from("<H", body, C.STATUS_PARAM_SEQ_OFFSET)[0]


@pytest.fixture
def app():
    from hil_bench.bench import Bench
    b = Bench(plant="ideal", seed=3)
    b.run(300)
    yield App(b)
    b.close()


def _pairs(values, n, pid=1, value=32000):
    pairs = [(i, values[i]) for i in range(n)]
    pairs[pid] = (pid, value)
    return pairs


def test_oversize_set_chunk_is_refused_before_anything_changes(app):
    pseq0, before = app.values()
    crc0 = C.table_crc(before)
    # 43 pairs: the request fits (217 bytes) but its success echo would not (225): refused
    for n, seq in ((MAX_SET_PAIRS_ICD + 1, 1), (MAX_SET_PAIRS_ICD + 2, 2)):
        body = C.set_params_body(_pairs(before, n))
        assert len(body) <= C.MAX_BODY
        t, _s, nak = app.one(app.signed(C.SET_PARAMS, seq, body))
        assert t == C.NAK and C.parse_nak(nak) == (C.SET_PARAMS, seq,
                                                   [(C.PID_FRAME, C.R_BAD_LENGTH)])
    # a 224-byte body (the largest there is) whose pair count cannot match it
    body = bytes((C.SP_FIRST, 44)) + bytes(222)
    t, _s, nak = app.one(app.signed(C.SET_PARAMS, 3, body))
    assert t == C.NAK and C.parse_nak(nak)[2] == [(C.PID_FRAME, C.R_BAD_LENGTH)]
    # an oversize FIRST chunk of a multi-chunk set stages nothing: the continuation is orphaned
    t, _s, nak = app.one(app.signed(C.SET_PARAMS, 4, C.set_params_body(
        _pairs(before, MAX_SET_PAIRS_ICD + 1), C.SP_FIRST | C.SP_MORE)))
    assert t == C.NAK and C.parse_nak(nak)[2] == [(C.PID_FRAME, C.R_BAD_LENGTH)]
    rest = [(i, before[i]) for i in range(MAX_SET_PAIRS_ICD + 1, len(before))]
    t, _s, nak = app.one(app.signed(C.SET_PARAMS, 5, C.set_params_body(rest, 0)))
    assert t == C.NAK
    # nothing changed: values, generation, table CRC, and what the device persisted
    pseq1, after = app.values(seq=150)
    assert after == before and pseq1 == pseq0 and C.table_crc(after) == crc0
    assert app.status_param_seq(199) == pseq0
    assert list(app.b.hw.store.load()[0]) == before


def test_maximum_size_set_chunk_is_applied_and_its_echo_fits(app):
    pseq0, before = app.values()
    pairs = _pairs(before, MAX_SET_PAIRS_ICD)
    body = C.set_params_body(pairs)
    t, seq, ack = app.one(app.signed(C.SET_PARAMS, 9, body))
    assert t == C.ACK and ack[0] == C.SET_PARAMS and ack[1] == 9
    assert len(ack) <= C.MAX_BODY - 2          # room kept for one more u16 in the tail
    pseq, crc, echo = C.parse_applied_ack(ack)
    assert echo == pairs and pseq == (pseq0 + 1) & 0xFFFF
    pseq1, after = app.values(seq=150)
    want = list(before)
    want[1] = 32000
    assert after == want and pseq1 == pseq and crc == C.table_crc(want)


def test_reads_are_answered_fresh_even_with_a_reused_seq(app):
    pseq0, values = app.values()
    # GET_PARAMS(0,5) then GET_PARAMS(10,5) with the same SEQ: the second gets its own answer
    t, _s, body = app.one(C.wire(C.GET_PARAMS, 7, bytes((0, 5))))
    assert C.parse_params(body) == (0, pseq0, values[0:5])
    t, _s, body = app.one(C.wire(C.GET_PARAMS, 7, bytes((10, 5))))
    assert C.parse_params(body) == (10, pseq0, values[10:15])
    # an app restarted 1.2 s later, reusing the SEQ of its predecessor's GET_STATUS, after the
    # parameter set changed: the status it gets is the current one
    assert app.status_param_seq(42) == pseq0
    t, _s, ack = app.one(app.signed(C.SET_PARAMS, 43, C.set_params_body([(1, 33000)])))
    assert t == C.ACK
    app.b.run(1200)
    assert app.status_param_seq(42) == (pseq0 + 1) & 0xFFFF


def test_a_resent_write_gets_the_cached_reply_and_is_applied_once(app):
    pseq0, _v = app.values()
    w = app.signed(C.SET_PARAMS, 60, C.set_params_body([(1, 34000)]))
    t, _s, ack = app.one(w)
    assert t == C.ACK and C.parse_applied_ack(ack)[0] == (pseq0 + 1) & 0xFFFF
    # a read in between, then the app's retry of the very same bytes: the same ACK, no new set
    assert app.status_param_seq(61) == (pseq0 + 1) & 0xFFFF
    t, _s, ack2 = app.one(w)
    assert t == C.ACK and ack2 == ack
    assert app.status_param_seq(62) == (pseq0 + 1) & 0xFFFF
    # the same SEQ with other content is another request, not a retry
    t, _s, ack3 = app.one(app.signed(C.SET_PARAMS, 60, C.set_params_body([(1, 35000)])))
    assert t == C.ACK and C.parse_applied_ack(ack3)[0] == (pseq0 + 2) & 0xFFFF
    # past the cache's lifetime the old bytes are a replay: refused, nothing applied
    app.b.run(REPLY_CACHE_MS_ICD)
    t, _s, nak = app.one(w)
    assert t == C.NAK and C.parse_nak(nak)[2] == [(C.PID_FRAME, C.R_REPLAY)]
    pseq, values = app.values(seq=150)
    assert pseq == (pseq0 + 2) & 0xFFFF and values[1] == 35000


def test_info_table_id_is_the_one_the_icd_defines_from_the_parameter_page(app):
    # docs/protocol.md s.4.4: CRC-32 of "<pid> <name> <unit> <scale>" rows joined by ';',
    # computed here from docs/parameters.md's table (units with '*' for the page's '·')
    import binascii
    import pathlib
    import re
    doc = (pathlib.Path(__file__).resolve().parents[2] / "docs" / "parameters.md").read_text(
        encoding="utf-8")
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \| ([^|]+) \| (\d+) \|", doc, re.M)
    text = ";".join("%s %s %s %s" % (p, n, u.strip().replace("·", "*"), s) for p, n, u, s in rows)
    t, _s, info = app.one(C.wire(C.GET_INFO, 1))
    assert t == C.INFO
    n_params, table_id = struct.unpack_from("<BI", info, 1)
    assert n_params == len(rows)
    assert table_id == binascii.crc32(text.encode("ascii")) & 0xFFFFFFFF
