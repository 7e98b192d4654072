"""Property tests of the BLE frame parser (hypothesis) and the docs/protocol.md worked examples.

Reference implementation for the wire format: the `cobs` package (PyPI) and binascii.crc_hqx
(CRC-16/CCITT-FALSE = crc_hqx(data, 0xFFFF), fact sheet ble_uart.md section 6) plus the
three-byte stuffing rule of docs/protocol.md section 2 - none of it from firmware/protocol.py.
"""

import binascii
import pathlib
import re
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

cobs = pytest.importorskip("cobs.cobs")

from byte_uart import ByteUart  # noqa: E402
from firmware import params  # noqa: E402
from firmware import protocol as P  # noqa: E402
from firmware.drivers.ble import BleLink, merge_pairs  # noqa: E402

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def ref_stuff(b):
    out = bytearray()
    for x in b:
        if x in (0x24, 0x25, 0x7D):
            out += bytes((0x7D, x ^ 0x20))
        else:
            out.append(x)
    return bytes(out)


def ref_wire(raw):
    return ref_stuff(cobs.encode(raw)) + b"\x00"


def ref_raw(vf, t, seq, body):
    f = bytes((vf, t, seq, len(body))) + body
    return f + struct.pack(">H", binascii.crc_hqx(f, 0xFFFF))


def feed_all(d, data, cuts):
    """Feed `data` in pieces at the given cut points; collect ready items."""
    got = []
    edges = sorted(set(c % (len(data) + 1) for c in cuts)) + [len(data)]
    start = 0
    for end in edges:
        piece = data[start:end]
        start = end
        i = 0
        while i < len(piece):
            i = d.feed(piece, i, len(piece))
            if d.ready == P.READY_FRAME:
                got.append(("F", bytes(d.frame[:d.length])))
            elif d.ready == P.READY_STATUS:
                got.append(("S", bytes(d.status[:d.status_len])))
    return got


class Handler:
    def __init__(self):
        self.pset = params.ParamSet()

    def on_get_params(self):
        return self.pset.generation, self.pset.values

    def on_set_params(self, pairs):
        return self.pset.stage(merge_pairs(self.pset.values, pairs))

    def on_get_status(self):
        return dict([(f[0], 0) for f in P.STATUS_FIELDS])


frames_st = st.lists(
    st.tuples(st.sampled_from(sorted(P.TYPE_NAMES)), st.integers(0, 255),
              st.binary(max_size=P.MAX_BODY)),
    min_size=1, max_size=6)
status_st = st.sampled_from([b"%CONNECT,0,001EC0A1B2C3%", b"%STREAM_OPEN%", b"%REBOOT%",
                             b"%DISCONNECT%"])


@SETTINGS
@given(frames_st)
def test_encoder_matches_reference_and_avoids_special_bytes(frames):
    for t, seq, body in frames:
        raw = P.frame_bytes(t, seq, body)
        assert raw == ref_raw(0x10, t, seq, body)
        wire = P.encode_frame(t, seq, body)
        assert wire == ref_wire(raw)
        assert 0x24 not in wire and 0x25 not in wire and b"$$$" not in wire
        assert wire.count(0) == 1 and wire[-1] == 0


@SETTINGS
@given(frames_st, st.lists(st.tuples(st.integers(0, 10**6), status_st), max_size=4),
       st.lists(st.integers(0, 10**6), max_size=30))
def test_round_trip_through_fragments_and_injected_status(frames, injections, cuts):
    wires = [ref_wire(ref_raw(0x10, t, s, b)) for t, s, b in frames]
    stream = bytearray(b"".join(wires))
    # status strings injected at arbitrary byte positions of the original stream (also inside
    # frames; a status string itself is atomic), last position first
    positions = []
    for pos, text in sorted(((pos % (len(stream) + 1), text) for pos, text in injections),
                            reverse=True):
        stream[pos:pos] = text
        positions.append(text[1:-1])
    got = feed_all(P.Deframer(), bytes(stream), cuts)
    assert [g[1] for g in got if g[0] == "F"] == [ref_raw(0x10, t, s, b) for t, s, b in frames]
    assert sorted(g[1] for g in got if g[0] == "S") == sorted(positions)


@SETTINGS
@given(st.binary(max_size=3000), st.lists(st.integers(0, 10**6), max_size=40))
def test_any_bytes_never_break_the_parser(junk, cuts):
    d = P.Deframer()
    sizes = (len(d.enc), len(d.frame), len(d.status))
    feed_all(d, junk, cuts)                       # must not raise
    assert (len(d.enc), len(d.frame), len(d.status)) == sizes  # bounded memory
    # and it resynchronises: after a delimiter the next good frame is received
    good = ref_raw(0x10, P.T_BUTTON, 7, b"\x01\x01\x01")
    got = feed_all(d, b"\x00" + ref_wire(good), [])
    assert got and got[-1] == ("F", good)


@SETTINGS
@given(st.binary(max_size=2000), st.lists(st.integers(0, 10**6), max_size=20))
def test_any_bytes_through_blelink(junk, cuts):
    u = ByteUart()
    link = BleLink(u, Handler())
    edges = sorted(set(c % (len(junk) + 1) for c in cuts)) + [len(junk)]
    start = 0
    for e in edges:
        u.rx += junk[start:e]
        start = e
        link.poll()
        link.tick()
    while link.pop_event():
        pass
    u.rx += b"\x00" + P.encode_frame(P.T_BUTTON, 99, P.button_body(1, 1, 1))
    for _ in range(P.DEDUP_WINDOW_MS):   # a junk pilot frame may have set a recent seq
        link.tick()
    link.poll()
    evs = []
    e = link.pop_event()
    while e:
        evs.append(e)
        e = link.pop_event()
    assert P.EV_FWD_PRESS in evs


@SETTINGS
@given(st.lists(st.tuples(st.integers(0x20, 0x5F), st.integers(0, 255),
                          st.binary(max_size=P.MAX_BODY)), min_size=1, max_size=20),
       st.integers(0, 3))
def test_app_channel_never_causes_motion(msgs, flags):
    u = ByteUart()
    link = BleLink(u, Handler())
    for t, seq, body in msgs:
        if t == P.T_SET_PARAMS and body:
            body = bytes((flags,)) + body[1:]
        u.rx += P.encode_frame(t, seq, body)
        link.poll()
        link.tick()
    assert link.pop_event() == 0 and link.held == 0 and link._ev_head == link._ev_tail


@SETTINGS
@given(st.sampled_from(sorted(P.TYPE_NAMES)), st.integers(0, 255), st.binary(max_size=60),
       st.integers(0, 10**6), st.integers(0, 7))
def test_single_bit_error_never_delivers_a_wrong_frame(t, seq, body, where, bit):
    raw = ref_raw(0x10, t, seq, body)
    wire = bytearray(ref_wire(raw))
    k = where % len(wire)
    wire[k] ^= 1 << bit
    got = feed_all(P.Deframer(), bytes(wire) + b"\x00", [])
    assert all(g[1] == raw for g in got if g[0] == "F")


# --- the ICD's worked examples ------------------------------------------------------------------
def _doc_examples():
    text = DOC.read_text()
    out = []
    for m in re.finditer(r"```frame\n(.*?)```", text, re.S):
        fields = dict(re.findall(r"^(\w+):\s*(.*)$", m.group(1), re.M))
        out.append((fields["name"], bytes.fromhex(fields["raw"]), bytes.fromhex(fields["wire"])))
    return out


def test_docs_have_an_example_for_every_message_type():
    types = {raw[1] for name, raw, wire in _doc_examples() if raw[0] >> 4 == P.VERSION}
    assert set(P.TYPE_NAMES) <= types


@pytest.mark.parametrize("name,raw,wire", _doc_examples())
def test_doc_example(name, raw, wire):
    # the documented bytes agree with the reference encoder and CRC ...
    assert binascii.crc_hqx(raw, 0xFFFF) == 0
    assert ref_wire(raw) == wire
    # ... and the firmware parser decodes the wire bytes back to the frame
    got = feed_all(P.Deframer(), wire, [])
    assert got == [("F", raw)]
    if raw[0] >> 4 != P.VERSION:
        return
    t = raw[1]
    body = raw[4:4 + raw[3]]
    if t == P.T_SET_PARAMS:
        assert P.parse_set_params(body) is not None
    elif t == P.T_NAK:
        assert P.parse_nak(body) is not None
    elif t == P.T_PARAMS:
        assert P.parse_params(body) is not None
    elif t == P.T_STATUS:
        assert len(body) == P.STATUS_LEN
    elif t == P.T_INFO:
        assert len(body) == struct.calcsize(P.INFO_FMT)


def test_doc_stream_example():
    text = DOC.read_text()
    block = text.split("### 9.3")[1].split("```")[1]
    data = bytes.fromhex(" ".join(re.findall(r"^((?:[0-9A-F]{2} )+[0-9A-F]{2})", block, re.M)))
    got = feed_all(P.Deframer(), data, [])
    assert [g[0] for g in got] == ["S", "S", "F", "F"]
    assert got[0][1] == b"CONNECT,0,001EC0A1B2C3" and got[1][1] == b"STREAM_OPEN"
    assert got[2][1][1] == P.T_BUTTON and got[3][1][1] == P.T_HEARTBEAT
