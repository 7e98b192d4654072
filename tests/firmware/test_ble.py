# BLE link: framing against the fact sheet (ble_uart.md sections 5-7) and the worked examples of
# docs/protocol.md (computed there with the `cobs` package and binascii.crc_hqx, not with
# firmware/protocol.py), the incremental parser on hostile input, the pilot channel (events,
# duplicates, watchdog, disconnect) and the app channel (parameters all-or-nothing, echo, NAK
# reasons, no motion).  CPython + both MicroPython ports.
from array import array

from firmware.compat import heap_lock, heap_unlock, mem_alloc
from firmware import protocol as P
from firmware import params
from firmware.fixed import crc16_ccitt
from firmware.drivers.ble import BleLink, merge_pairs


def _h(s):
    return bytes([int(x, 16) for x in s.split()])


from fakebus import FakeUart  # noqa: E402  (shared with the other link tests)


from fake_link import Handler  # noqa: E402  (shared with the other link tests)


def _rig(accept=P.CH_MASK_ALL):
    u = FakeUart()
    h = Handler()
    return u, h, BleLink(u, h, accept)


from fake_link import replies as _replies  # noqa: E402


def _events(link):
    out = []
    e = link.pop_event()
    while e:
        out.append(e)
        e = link.pop_event()
    return out


def _send(u, link, wire, chunk=20):
    for i in range(0, len(wire), chunk):
        u.feed(wire[i:i + chunk])
        link.poll()


# --- fact sheet ------------------------------------------------------------------------------
def test_crc16_ccitt_false_check_value_and_residue():
    assert crc16_ccitt(b"123456789", 0, 9) == 0x29B1          # ble_uart.md section 6
    assert crc16_ccitt(b"123456789\x29\xb1", 0, 11) == 0x0000  # residue, CRC big-endian
    assert crc16_ccitt(b"\x01\x02\x00\x03", 0, 4) == 0xAC77    # section 5 example


def test_cobs_fact_sheet_examples():
    cases = (("00", "01 01"), ("00 00", "01 01 01"), ("11 22 00 33", "03 11 22 02 33"),
             ("11 00 22 00", "02 11 02 22 01"), ("", "01"))
    for raw, enc in cases:
        assert P.cobs_encode(_h(raw)) == _h(enc), raw
        assert P.cobs_decode(_h(enc)) == _h(raw), enc


def test_fact_sheet_frame_example():
    # payload 01 02 00 03, CRC 0xAC77, wire 03 01 02 04 03 AC 77 00 (section 5 and 7)
    wire = _h("03 01 02 04 03 AC 77 00")
    assert P.wrap(_h("01 02 00 03 AC 77")) == wire
    d = P.Deframer()
    i = d.feed(wire, 0, len(wire))
    assert i == len(wire) and d.ready == P.READY_FRAME
    assert bytes(d.frame[0:d.length]) == _h("01 02 00 03 AC 77")
    # as a message it is not ours (VF 0x01 = version 0, type 0x02): counted, not acted on
    u, h, link = _rig()
    u.feed(wire)
    link.poll()
    assert link.unknown_types == 1 and _events(link) == [] and u.tx == bytearray()


# --- docs/protocol.md worked examples ----------------------------------------------------------
def test_doc_example_button_press_and_ack():
    u, h, link = _rig()
    u.feed(_h("0A 10 10 05 03 01 01 01 70 9A 00"))   # BUTTON forward press, seq 5
    link.poll()
    assert _events(link) == [P.EV_FWD_PRESS] and link.held == P.HELD_FWD
    assert bytes(u.tx) == _h("03 10 1F 06 02 10 05 48 81 00")  # PILOT_ACK, device seq 0
    assert link.pilot_age_ms == 0
    u.feed(_h("06 10 10 06 03 01 01 03 BD 58 00"))   # release, seq 6
    link.poll()
    assert _events(link) == [P.EV_FWD_RELEASE] and link.held == 0


def test_doc_example_heartbeats():
    u, h, link = _rig()
    u.feed(_h("05 10 11 07 02 04 57 AF C0 00"))
    link.poll()
    assert link.crutch_battery == 87 and link.pilot_age_ms == 0 and u.tx == bytearray()
    u.feed(_h("09 10 11 08 02 01 7D 05 16 CA 00"))   # battery 37 = 0x25, sent stuffed
    link.poll()
    assert link.crutch_battery == 37 and link.deframer.frames == 2


def test_doc_example_set_params_applied_and_rejected():
    u, h, link = _rig()
    u.feed(_h("0A 10 22 03 0C 01 02 01 B8 88 01 04 03 B0 04 01 03 94 CD 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert t == P.T_ACK
    ack = P.parse_set_ack(body)
    assert ack["acked_type"] == P.T_SET_PARAMS and ack["acked_seq"] == 3
    assert ack["result"] == P.ACK_APPLIED and ack["echo"] == [(1, 35000), (3, 1200)]
    assert h.pset.values[params.P_MAX_HIP_FLEXION_DEG] == 35000
    assert h.pset.values[params.P_STEP_TIME_S] == 1200
    assert ack["param_seq"] == h.pset.generation == 1
    assert ack["table_crc"] == P.table_crc(h.pset.values)
    # 45 deg is above Table 4.2's 40 deg maximum: NAK (pid 1, R_ABOVE_MAX), nothing applied
    u.feed(_h("0A 10 22 04 07 01 01 01 C8 AF 01 03 CD 18 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert t == P.T_NAK and P.parse_nak(body) == (P.T_SET_PARAMS, 4, [(1, params.R_ABOVE_MAX)])
    assert body == _h("22 04 01 01 03")  # the NAK body of the docs example
    assert h.pset.values[params.P_MAX_HIP_FLEXION_DEG] == 35000 and h.pset.generation == 1


def test_doc_example_chunked_set():
    u, h, link = _rig()
    u.feed(_h("07 10 22 05 07 03 01 03 88 13 01 03 09 8B 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert t == P.T_ACK and body == _h("22 05 01 01")  # staged, 1 pair
    assert h.calls == 0                                 # nothing applied yet
    u.feed(_h("05 10 22 06 07 05 01 02 10 27 01 03 E2 F7 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    ack = P.parse_set_ack(body)
    assert t == P.T_ACK and ack["result"] == P.ACK_APPLIED and ack["echo"] == [(2, 10000)]
    assert h.pset.values[0] == 5000 and h.pset.values[2] == 10000 and h.calls == 1


def test_doc_example_get_info_params_status_telemetry():
    u, h, link = _rig()
    u.feed(_h("04 10 20 01 03 2A 90 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert t == P.T_INFO and body[0] == P.VERSION and body[1] == params.N_PARAMS
    u.feed(_h("05 10 21 02 02 04 0A 94 33 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    first, pseq, vals = P.parse_params(body)
    assert t == P.T_PARAMS and first == 0 and vals == [h.pset.values[i] for i in range(10)]
    u.feed(_h("04 10 23 07 03 D9 66 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    st = P.parse_status(body)
    assert t == P.T_STATUS and st["state"] == 5 and st["uptime_s"] == 3600
    u.feed(_h("06 10 26 08 02 64 03 FD E8 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert t == P.T_ACK and body == _h("26 08 64 00") and link.telemetry_period_ms == 100


def test_doc_example_auth_trailer_is_parsed():
    u, h, link = _rig()
    u.feed(_h("04 11 23 09 02 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 03 51 E3 00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert t == P.T_STATUS and link.auth_frames == 1
    seen = []
    link.auth_verify = lambda signed, ctr, tag: seen.append((len(signed), ctr, tag)) or False
    u.feed(_h("04 11 23 0A 02 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 01 03 51 E3 00"))
    link.poll()  # CRC now wrong (seq changed): dropped before any auth check
    assert link.deframer.crc_errors == 1 and seen == []
    u.feed(P.encode_frame(P.T_GET_STATUS, 0x0A, b"", P.F_AUTH, 7, b"\xAA" * 16))
    link.poll()
    assert seen == [(4 + 4, 7, b"\xAA" * 16)] and link.auth_failures == 1
    (t, seq, body), = _replies(u)
    assert t == P.T_NAK


# --- parser robustness -----------------------------------------------------------------------
def test_fragments_merges_garbage_status_strings():
    u, h, link = _rig()
    press = P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1))
    release = P.encode_frame(P.T_BUTTON, 2, P.button_body(1, 0, 0))
    back = P.encode_frame(P.T_BUTTON, 3, P.button_body(2, 1, 2))
    # one byte at a time
    _send(u, link, press, 1)
    assert _events(link) == [P.EV_FWD_PRESS]
    # garbage (no delimiter) then a merged write of two frames with a status string inside one
    stream = b"\x13\x37\xfe\x81" + b"\x00" + release[:4] + b"%STREAM_OPEN%" + release[4:] + back
    _send(u, link, stream, 20)
    assert _events(link) == [P.EV_FWD_RELEASE, P.EV_BACK_PRESS]
    assert link.stream_opens == 1 and link.deframer.crc_errors + link.deframer.cobs_errors >= 1


def test_truncated_wrong_crc_oversize_and_unknown_frames_are_counted():
    u, h, link = _rig()
    good = P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1))
    bad_crc = bytearray(P.frame_bytes(P.T_BUTTON, 2, P.button_body(2, 1, 2)))
    bad_crc[4] ^= 0x01
    u.feed(good[:5] + b"\x00")                 # truncated
    u.feed(P.wrap(bytes(bad_crc)))             # wrong CRC
    u.feed(b"\x05" * 600 + b"\x00")            # oversize
    u.feed(P.encode_frame(0x7E, 1))            # unknown type (no channel)
    u.feed(P.encode_frame(0x3F, 1))            # unknown app type: NAK R_UNKNOWN
    u.feed(P.encode_frame(P.T_BUTTON, 9, b"\x01"))  # pilot frame of the wrong length
    u.feed(good)
    link.poll()
    link.poll()
    d = link.deframer
    assert d.crc_errors + d.cobs_errors + d.runts >= 2 and d.oversize == 1
    assert link.unknown_types == 2 and link.length_errors == 1
    assert _events(link) == [P.EV_FWD_PRESS]
    reps = _replies(u)
    assert (P.T_NAK, 0, _h("3F 01 01 FF 01")) in reps


def test_bad_version_is_naked_on_app_channel():
    u, h, link = _rig()
    raw = bytearray(P.frame_bytes(P.T_GET_STATUS, 3))
    raw[0] = 0x20                                # version 2
    crc = crc16_ccitt(raw, 0, 4)
    raw[4] = crc >> 8
    raw[5] = crc & 0xFF
    u.feed(P.wrap(bytes(raw)))
    link.poll()
    assert link.version_errors == 1
    assert _replies(u) == [(P.T_NAK, 0, bytes((P.T_GET_STATUS, 3, 1, 0xFF, params.R_BAD_VERSION)))]


def test_encoded_stream_never_contains_dollar_or_percent():
    body = bytes([0x24, 0x25, 0x7D, 0x00, 0x24, 0x24, 0x24, 0x25] * 20)
    wire = P.encode_frame(P.T_TELEMETRY, 0x24, body)
    assert 0x24 not in wire and 0x25 not in wire
    assert [i for i in range(len(wire)) if wire[i] == 0] == [len(wire) - 1]
    d = P.Deframer()
    d.feed(wire, 0, len(wire))
    assert d.ready == P.READY_FRAME and bytes(d.frame[4:4 + d.frame[3]]) == body


# --- pilot channel semantics -------------------------------------------------------------------
def test_duplicate_button_frames_queue_one_event():
    u, h, link = _rig()
    press = P.encode_frame(P.T_BUTTON, 40, P.button_body(1, 1, 1))
    u.feed(press + press + press)               # resent twice: ACK lost
    link.poll()
    assert _events(link) == [P.EV_FWD_PRESS] and link.pilot_dups == 2
    assert len(_replies(u)) == 3                 # every copy is ACKed
    # an old press resent after its release must not press again
    u.feed(P.encode_frame(P.T_BUTTON, 41, P.button_body(1, 0, 0)) + press)
    link.poll()
    assert _events(link) == [P.EV_FWD_RELEASE]
    # after the dedup window any seq is new again (e.g. a rebooted crutch)
    for _ in range(P.DEDUP_WINDOW_MS):
        link.tick()
    u.feed(press)
    link.poll()
    assert _events(link) == [P.EV_FWD_PRESS]


def test_heartbeat_watchdog_releases_held_buttons():
    u, h, link = _rig()
    assert link.pilot_ok == 0                   # no crutch yet: not ok
    link.tick()
    assert link.pilot_ok == 0
    u.feed(P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1)))
    link.poll()
    link.tick()
    assert link.pilot_ok == 1 and _events(link) == [P.EV_FWD_PRESS]
    for i in range(3):                          # heartbeats keep it alive
        for _ in range(P.HEARTBEAT_PERIOD_MS):
            link.tick()
        u.feed(P.encode_frame(P.T_HEARTBEAT, 2 + i, P.heartbeat_body(1, 90)))
        link.poll()
    assert link.pilot_ok == 1 and link.held == P.HELD_FWD and _events(link) == []
    for _ in range(P.PILOT_TIMEOUT_MS - 1):
        link.tick()
    assert link.pilot_ok == 1
    link.tick()
    assert link.pilot_ok == 0 and link.pilot_timeouts == 1
    assert _events(link) == [P.EV_FWD_RELEASE] and link.held == 0


def test_status_strings_are_not_trusted_heartbeat_level_and_watchdog_release():
    # docs/protocol.md s.2.2, docs/security.md T10: a status string arrives in band and the
    # remote peer of a transparent UART can send the same bytes, so %DISCONNECT% / %CONNECT%
    # do not release a held button, reset the pilot sequence or stop telemetry.
    u, h, link = _rig()
    u.feed(b"%CONNECT,0,001EC0A1B2C3%")
    u.feed(P.encode_frame(P.T_BUTTON, 1, P.button_body(2, 1, 2)))
    link.poll()
    assert link.connects == 1 and _events(link) == [P.EV_BACK_PRESS]
    link.telemetry_period_ms = 100
    u.feed(b"%DISCONNECT%%CONNECT,0,F0D5BF112233%")
    u.feed(P.encode_frame(P.T_BUTTON, 1, P.button_body(2, 1, 2)))    # the same frame again
    link.poll()
    assert link.disconnects == 1 and link.connects == 2
    assert _events(link) == [] and link.held == P.HELD_BACK and link.pilot_dups == 1
    assert link.telemetry_period_ms == 100
    # a real crutch loss: no pilot frame for PILOT_TIMEOUT_MS releases it, not earlier
    for _ in range(P.PILOT_TIMEOUT_MS - 1):
        link.tick()
        assert _events(link) == []
    link.tick()
    assert _events(link) == [P.EV_BACK_RELEASE] and link.held == 0
    # a release frame lost: the next heartbeat's level releases it; a level never presses
    u.feed(P.encode_frame(P.T_BUTTON, 5, P.button_body(1, 1, 1)))
    u.feed(P.encode_frame(P.T_HEARTBEAT, 7, P.heartbeat_body(0)))
    u.feed(P.encode_frame(P.T_HEARTBEAT, 8, P.heartbeat_body(P.HELD_BACK)))
    link.poll()
    assert _events(link) == [P.EV_FWD_PRESS, P.EV_FWD_RELEASE]


def test_status_string_mid_frame_keeps_the_frame():
    u, h, link = _rig()
    w = P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1))
    u.feed(w[:3] + b"%STREAM_OPEN%" + w[3:])
    link.poll()
    assert _events(link) == [P.EV_FWD_PRESS] and link.stream_opens == 1


# --- app channel semantics -------------------------------------------------------------------
def test_app_channel_never_produces_events():
    u, h, link = _rig()
    bodies = (b"", b"\x01", b"\x01\x01\x01", b"\x10\x05\x01\x01\x01", bytes(range(40)),
              P.set_params_body([(0, 5000)]), b"\xff" * 224)
    for t in range(0x20, 0x60):
        for body in bodies:
            u.feed(P.encode_frame(t, t + len(body), body))
            link.poll()
    assert _events(link) == [] and link.held == 0 and link._ev_head == link._ev_tail
    assert len(_replies(u)) > 0


def test_app_set_is_all_or_nothing_with_reasons():
    u, h, link = _rig()
    before = array("i", h.pset.values)
    pairs = [(params.P_MAX_HIP_FLEXION_DEG, 30000), (params.P_SEATED_ANGLE_DEG, 80000),
             (99, 1), (params.P_STEP_TIME_S, 1000), (params.P_STEP_TIME_S, 1100)]
    u.feed(P.encode_frame(P.T_SET_PARAMS, 1, P.set_params_body(pairs)))
    link.poll()
    (t, seq, body), = _replies(u)
    # protocol-level problems first: unknown pid 99, pid 3 given twice
    assert t == P.T_NAK
    assert sorted(P.parse_nak(body)[2]) == [(params.P_STEP_TIME_S, params.R_INCONSISTENT),
                                            (99, params.R_UNKNOWN)]
    assert h.calls == 0 and list(h.pset.values) == list(before)
    pairs = pairs[:2]                            # seated 80 deg < Table 4.2 minimum 85 deg
    u.feed(P.encode_frame(P.T_SET_PARAMS, 2, P.set_params_body(pairs)))
    link.poll()
    (t, seq, body), = _replies(u)
    assert P.parse_nak(body)[2] == [(params.P_SEATED_ANGLE_DEG, params.R_BELOW_MIN)]
    assert list(h.pset.values) == list(before)   # flexion 30000 not applied either
    # a bad length
    u.feed(P.encode_frame(P.T_SET_PARAMS, 3, b"\x01\x02\x00"))
    link.poll()
    (t, seq, body), = _replies(u)
    assert P.parse_nak(body)[2] == [(0xFF, params.R_BAD_LENGTH)]


def test_full_table_set_in_chunks_and_duplicate_request():
    u, h, link = _rig()
    vals = params.defaults()
    vals[params.P_MAX_HIP_FLEXION_DEG] = 32000
    chunks = P.set_params_chunks([(i, vals[i]) for i in range(params.N_PARAMS)])
    assert len(chunks) == 2
    for k in range(len(chunks)):
        u.feed(P.encode_frame(P.T_SET_PARAMS, 10 + k, chunks[k]))
        link.poll()
    reps = _replies(u)
    assert reps[0][2] == bytes((P.T_SET_PARAMS, 10, P.ACK_STAGED, P.MAX_SET_PAIRS))
    ack = P.parse_set_ack(reps[1][2])
    assert ack["result"] == P.ACK_APPLIED and ack["table_crc"] == P.table_crc(vals)
    assert list(h.pset.values) == list(vals)
    # the app missed the ACK and resends the last chunk: same reply, not applied twice
    u.feed(P.encode_frame(P.T_SET_PARAMS, 11, chunks[1]))
    link.poll()
    assert _replies(u)[0][2] == reps[1][2] and link.app_dups == 1 and h.calls == 1
    # a continuation without its first chunk
    u.feed(P.encode_frame(P.T_SET_PARAMS, 12, chunks[1]))
    link.poll()
    assert P.parse_nak(_replies(u)[0][2])[2] == [(0xFF, params.R_INCONSISTENT)]


def test_accept_mask_separates_modules():
    u, h, link = _rig(P.CH_MASK_APP)  # a UART wired to the tablet's module only
    u.feed(P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1)))
    link.poll()
    assert _events(link) == [] and link.wrong_channel == 1


def test_two_module_link_keeps_each_channel_on_its_uart():
    # docs/protocol.md s.1: the crutch's module on its own UART (BleLink pilot_uart=...)
    ua, up, h = FakeUart(), FakeUart(), Handler()
    link = BleLink(ua, h, pilot_uart=up)
    press = P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1))
    ua.feed(press)                                  # a "button" from the tablet's module
    up.feed(P.encode_frame(P.T_GET_INFO, 2))        # an app request from the crutch's module
    link.poll()
    assert _events(link) == [] and link.wrong_channel == 2
    assert _replies(ua) == [] and _replies(up) == []
    up.feed(press)
    ua.feed(P.encode_frame(P.T_GET_INFO, 3))
    link.poll()
    assert _events(link) == [P.EV_FWD_PRESS]
    assert [r[0] for r in _replies(up)] == [P.T_PILOT_ACK]     # the ACK only to the crutch
    assert [r[0] for r in _replies(ua)] == [P.T_INFO]          # the reply only to the tablet
    up.feed(b"%DISC")                                          # each UART has its own parser
    ua.feed(b"%CONNECT%")
    up.feed(b"ONNECT%")
    link.poll()
    assert link.connects == 1 and link.disconnects == 1


def test_telemetry_frame_carries_a_log_record():
    from firmware.drivers import sdlog
    u, h, link = _rig()
    u.feed(P.encode_frame(P.T_SET_TELEMETRY, 1, b"\x05\x00"))  # 5 ms -> clamped to 20 ms
    link.poll()
    assert link.telemetry_period_ms == P.TELEMETRY_MIN_PERIOD_MS
    _replies(u)
    assert not link.telemetry_due()
    for _ in range(20):
        link.tick()
    assert link.telemetry_due()
    rec = array("i", [0] * sdlog.N_FIELDS)
    rec[sdlog.I_TICK] = 4242
    rec[sdlog.I_HIP_L] = -12345
    link.send_telemetry(rec)
    (t, seq, body), = _replies(u)
    import struct
    got = struct.unpack(sdlog.RECORD_FORMAT, body[1:])
    assert t == P.T_TELEMETRY and body[0] == sdlog.SCHEMA_VERSION
    assert got[sdlog.I_TICK] == 4242 and got[sdlog.I_HIP_L] == -12345
    assert not link.telemetry_due()


def test_tick_and_pop_event_allocation_free():
    import gc
    u, h, link = _rig()
    u.feed(P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1)))
    u.feed(P.encode_frame(P.T_BUTTON, 2, P.button_body(2, 1, 3)))
    link.poll()
    tick = link.tick
    pop = link.pop_event
    gc.collect()
    before = mem_alloc()
    heap_lock()
    try:
        n = 0
        i = 0
        while i < 2000:  # includes the watchdog expiry and its synthetic releases
            tick()
            e = pop()
            while e:
                n += 1
                e = pop()
            i += 1
    finally:
        heap_unlock()
    assert mem_alloc() - before == 0
    assert n == 4 and link.held == 0
