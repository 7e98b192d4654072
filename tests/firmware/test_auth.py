# firmware/auth.py and its use by firmware/drivers/ble.py: HMAC-SHA256 against the RFC 4231 test
# vectors (the reference - not our own output), constant-time compare, counter / replay rules,
# write-ahead high-water mark and A/B key record, lockout numbers of docs/security.md, and the
# BLE gate: state-changing requests need a valid trailer, GET_* stay open, PROVISION only on the
# wired link, pilot channel only BUTTON + HEARTBEAT.  CPython + both MicroPython ports.
import struct

from firmware import auth as A
from firmware import params
from firmware import protocol as P
from firmware.drivers.ble import BleLink, merge_pairs

from ramdisk import RamBlockDev


def _h(s):
    return bytes([int(s[i:i + 2], 16) for i in range(0, len(s), 2)])


# RFC 4231 section 4: (key, data, HMAC-SHA-256); test case 5 is given truncated to 128 bits.
RFC4231 = (
    (b"\x0b" * 20, b"Hi There",
     "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"),
    (b"Jefe", b"what do ya want for nothing?",
     "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"),
    (b"\xaa" * 20, b"\xdd" * 50,
     "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe"),
    (bytes(range(1, 26)), b"\xcd" * 50,
     "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b"),
    (b"\x0c" * 20, b"Test With Truncation", "a3b6167473100ee06e0c796c2955552b"),
    (b"\xaa" * 131, b"Test Using Larger Than Block-Size Key - Hash Key First",
     "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"),
    (b"\xaa" * 131, b"This is a test using a larger than block-size key and a larger than "
     b"block-size data. The key needs to be hashed before being used by the HMAC algorithm.",
     "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"),
)

KEY = bytes(range(0x40, 0x60))        # the documented test key of docs/protocol.md s.9.4
KEY2 = bytes(range(0x80, 0xA0))


def test_hmac_sha256_rfc4231_vectors():
    for key, data, want in RFC4231:
        mac = A.hmac_sha256(key, data)
        assert len(mac) == 32
        assert mac[0:len(want) // 2] == _h(want), want


def test_authenticator_tag_is_the_truncated_hmac():
    key, data, want = RFC4231[4]                 # "Test With Truncation"
    au = A.Authenticator(key=b"\x0c" * 20 + bytes(12))   # zero padding to 32 bytes: same HMAC
    assert au.tag(data) == _h(want)


def test_ct_equal():
    assert A.ct_equal(b"abc", b"abc") and A.ct_equal(b"", b"")
    assert not A.ct_equal(b"abc", b"abd") and not A.ct_equal(b"abc", b"ab")
    assert not A.ct_equal(bytes(16), b"\x00" * 15 + b"\x01")


def test_key_id_is_sha256_prefix():
    # SHA-256 of 32 zero bytes = 66687aad f862bd77 ... (FIPS 180-4 SHA-256 of the zero block)
    assert A.key_id(bytes(32)) == 0xAD7A6866


def _signed(au_key, t, seq, body, counter, tag=None):
    sb = P.signing_bytes(t, seq, body, counter)
    if tag is None:
        tag = A.hmac_sha256(au_key, sb)[0:16]
    return sb, tag


def test_counter_must_increase_and_dup_is_recognised():
    au = A.Authenticator(key=KEY)
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 1, b"\x01\x00", 1)
    assert au.verify(sb, 1, tag, 0) == A.A_OK and au.counter == 1
    assert au.verify(sb, 1, tag, 0) == A.A_DUP           # the same frame again
    sb2, tag2 = _signed(KEY, P.T_SET_PARAMS, 2, b"\x01\x00", 1)
    assert au.verify(sb2, 1, tag2, 0) == A.A_REPLAY      # valid tag, counter reused
    sb3, tag3 = _signed(KEY, P.T_SET_PARAMS, 3, b"\x01\x00", 5)
    assert au.verify(sb3, 5, tag3, 0) == A.A_OK
    assert au.verify(sb, 1, tag, 0) == A.A_REPLAY        # older frame
    # counter 0 is never accepted (the counter starts at 0 = "nothing accepted yet")
    au0 = A.Authenticator(key=KEY)
    s0, t0 = _signed(KEY, P.T_SET_PARAMS, 1, b"", 0)
    assert au0.verify(s0, 0, t0, 0) == A.A_REPLAY
    assert au.accepted == 2 and au.dups == 1 and au.replays == 2 and au.bad_tags == 0


def test_bad_tag_wrong_key_and_tampered_body():
    au = A.Authenticator(key=KEY)
    sb, tag = _signed(KEY2, P.T_SET_PARAMS, 1, b"\x01\x00", 1)   # wrong key
    assert au.verify(sb, 1, tag, 0) == A.A_BAD_TAG
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 1, b"\x01\x00", 2)
    bad = bytearray(sb)
    bad[5] ^= 1                                                  # body changed after signing
    assert au.verify(bytes(bad), 2, tag, 0) == A.A_BAD_TAG
    assert au.verify(sb, 2, tag, 0) == A.A_OK                    # the genuine frame still works
    assert au.failures == 0 and au.bad_tags == 2


def test_no_key_fails_closed():
    au = A.Authenticator()
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 1, b"", 1)
    assert not au.has_key()
    assert au.verify(sb, 1, tag, 0) == A.A_NO_KEY
    assert au.refuse_unsigned(0) == A.A_NO_KEY


def test_lockout_schedule_numbers():
    # docs/security.md: 3 free failures, then 1 s, 2 s, 4 s ... capped at 60 s; frames during a
    # lockout (even valid ones) are refused without extending it; a success clears the count.
    au = A.Authenticator(key=KEY)
    assert (A.FREE_FAILURES, A.LOCKOUT_BASE_MS, A.LOCKOUT_MAX_MS) == (3, 1000, 60000)
    now = 1000
    bad = bytes(16)
    ctr = 1
    expect = (0, 0, 0, 1000, 2000, 4000, 8000, 16000, 32000, 60000, 60000)
    for i in range(len(expect)):
        sb = P.signing_bytes(P.T_SET_PARAMS, i, b"", ctr)
        assert au.verify(sb, ctr, bad, now) == A.A_BAD_TAG
        assert au.lockout_left_ms(now) == expect[i], (i, au.lockout_left_ms(now))
        # during the lockout a VALID frame is refused (distinct result), nothing extends it
        sb, tag = _signed(KEY, P.T_SET_PARAMS, 1, b"", ctr)
        if expect[i]:
            assert au.verify(sb, ctr, tag, now + 1) == A.A_LOCKED
            assert au.refuse_unsigned(now + 1) == A.A_LOCKED
            assert au.lockout_left_ms(now + 1) == expect[i] - 1
            now += expect[i]                 # wait it out
        assert au.lockout_left_ms(now) == 0
    assert au.failures == len(expect) and au.lockouts == len(expect) - 3
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 1, b"", ctr)
    assert au.verify(sb, ctr, tag, now) == A.A_OK and au.failures == 0
    sb = P.signing_bytes(P.T_SET_PARAMS, 2, b"", ctr + 1)
    assert au.verify(sb, ctr + 1, bad, now) == A.A_BAD_TAG and au.lockout_left_ms(now) == 0


def test_lockout_clock_wraps():
    au = A.Authenticator(key=KEY)
    now = 0x3FFFFFFF - 10                        # the link clock is 30-bit
    for i in range(4):
        au.verify(P.signing_bytes(P.T_SET_PARAMS, i, b"", i + 1), i + 1, bytes(16), now)
    assert au.lockout_left_ms(now) == 1000
    assert au.lockout_left_ms(now - 2) == 1000   # a clock a little behind: still locked
    assert au.lockout_left_ms(489) == 500        # 11 + 489 ms later, across the wrap
    assert au.lockout_left_ms(989) == 0


def test_keystore_round_trip_ab_and_damage():
    bd = RamBlockDev(16)
    ks = A.KeyStore(bd, 8)
    assert ks.load() == (None, 0)
    ks.save(KEY, 64)
    ks.save(KEY, 128)                            # goes to the other copy
    assert A.KeyStore(bd, 8).load() == (KEY, 128)
    # damage the newest copy: the older one is used
    newest = 8 + (1 if bd.data[9 * 512:9 * 512 + 4] == b"PHKY" else 0)
    assert A.KeyStore(bd, 8).load() == (KEY, 128)
    bd.corrupt(newest * 512 + 20)
    assert A.KeyStore(bd, 8).load() == (KEY, 64)
    # a torn write of the next record leaves the previous one
    ks2 = A.KeyStore(bd, 8)
    ks2.load()
    bd.write_budget = 30
    try:
        ks2.save(KEY2, 0)
        assert False, "torn write must raise"
    except OSError:
        pass
    bd.write_budget = -1
    assert A.KeyStore(bd, 8).load() == (KEY, 64)
    # the key area is not the parameter area: blocks 0..3 untouched
    assert bd.data[0:4 * 512] == b"\xff" * (4 * 512)
    ks2.erase()
    assert A.KeyStore(bd, 8).load() == (None, 0)


def test_write_ahead_mark_survives_reboot_and_limits_writes():
    bd = RamBlockDev(16)
    ks = A.KeyStore(bd, 8)
    au = A.Authenticator(ks)
    au.provision(KEY)
    w0 = ks.writes
    n = 3 * A.COUNTER_STEP
    for c in range(1, n + 1):
        sb, tag = _signed(KEY, P.T_SET_PARAMS, c & 0xFF, b"", c)
        assert au.verify(sb, c, tag, 0) == A.A_OK
    # one write per COUNTER_STEP accepted frames (write-ahead: mark raised before acting)
    assert ks.writes - w0 == 3, ks.writes - w0
    assert au.mark >= n
    # a reboot: the new instance refuses every counter up to the persisted mark
    au2 = A.Authenticator(A.KeyStore(bd, 8))
    assert au2.has_key() and au2.key_id == A.key_id(KEY)
    assert au2.counter == au2.mark and au2.mark >= n
    for c in (1, n, au2.mark):
        sb, tag = _signed(KEY, P.T_SET_PARAMS, 0, b"", c)
        assert au2.verify(sb, c, tag, 0) == A.A_REPLAY
    c = au2.mark + 1
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 0, b"", c)
    assert au2.verify(sb, c, tag, 0) == A.A_OK


def test_store_failure_refuses_the_frame():
    bd = RamBlockDev(16)
    ks = A.KeyStore(bd, 8)
    au = A.Authenticator(ks)
    au.provision(KEY)
    bd.write_budget = 0
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 0, b"", 1)
    assert au.verify(sb, 1, tag, 0) == A.A_STORE and au.counter == 0
    bd.write_budget = -1
    assert au.verify(sb, 1, tag, 0) == A.A_OK


def test_counter_near_the_top():
    au = A.Authenticator(key=KEY)
    c = A.COUNTER_MAX
    sb, tag = _signed(KEY, P.T_SET_PARAMS, 0, b"", c)
    assert au.verify(sb, c, tag, 0) == A.A_OK and au.mark == A.COUNTER_MAX


# ------------------------------------------------------------------ the BLE gate
from fakebus import FakeUart  # noqa: E402  (shared with the other link tests)


from fake_link import Handler  # noqa: E402  (shared with the other link tests)


def _rig(key=KEY, wired=False, accept=P.CH_MASK_ALL):
    u = FakeUart()
    h = Handler()
    au = A.Authenticator(A.KeyStore(RamBlockDev(16), 8))
    if key is not None:
        au.provision(key)
    return u, h, au, BleLink(u, h, accept, 512, au, wired)


from fake_link import replies as _replies  # noqa: E402


def _wire(key, t, seq, body, counter, tag=None):
    sb, tg = _signed(key, t, seq, body, counter, tag)
    return P.encode_frame(t, seq, body, P.F_AUTH, counter, tg)


def _exchange(u, link, wire):
    u.rx.extend(wire)
    link.poll()
    return _replies(u)


def _nak_reason(reps):
    (t, seq, body), = reps
    assert t == P.T_NAK, t
    _t, _s, errs = P.parse_nak(body)
    (pid, reason), = errs
    assert pid == P.PID_FRAME
    return reason


def _set_body(value=35000):
    return P.set_params_body([(params.P_MAX_HIP_FLEXION_DEG, value)])


def test_unsigned_wrong_key_and_replayed_sets_are_refused_params_unchanged():
    u, h, au, link = _rig()
    before = list(h.pset.values)
    # unauthenticated
    assert _nak_reason(_exchange(u, link, P.encode_frame(P.T_SET_PARAMS, 1, _set_body()))) == P.R_AUTH
    # wrong key
    assert _nak_reason(_exchange(u, link, _wire(KEY2, P.T_SET_PARAMS, 2, _set_body(), 1))) == P.R_AUTH
    # zero tag
    assert _nak_reason(_exchange(u, link, _wire(KEY, P.T_SET_PARAMS, 3, _set_body(), 1,
                                                bytes(16)))) == P.R_AUTH
    assert h.calls == 0 and list(h.pset.values) == before
    # the genuine frame is applied ...
    good = _wire(KEY, P.T_SET_PARAMS, 4, _set_body(), 1)
    (t, seq, body), = _exchange(u, link, good)
    assert t == P.T_ACK and P.parse_set_ack(body)["result"] == P.ACK_APPLIED and h.calls == 1
    after = list(h.pset.values)
    assert after[params.P_MAX_HIP_FLEXION_DEG] == 35000
    # ... a resend of it (host retry) gets the cached ACK, not a second apply ...
    (t2, seq2, body2), = _exchange(u, link, good)
    assert t2 == P.T_ACK and body2 == body and h.calls == 1 and link.app_dups == 1
    # ... a read in between does not evict it (reads are answered fresh, never cached) ...
    _exchange(u, link, P.encode_frame(P.T_GET_STATUS, 5))
    (t2, seq2, body2), = _exchange(u, link, good)
    assert t2 == P.T_ACK and body2 == body and h.calls == 1 and link.app_dups == 2
    # ... and after REPLY_CACHE_MS the same bytes are a replay
    link.now_ms += P.REPLY_CACHE_MS
    assert _nak_reason(_exchange(u, link, good)) == P.R_REPLAY
    # a re-signed copy with an old counter and other values: replay too
    assert _nak_reason(_exchange(u, link, _wire(KEY, P.T_SET_PARAMS, 6, _set_body(30000),
                                                1))) == P.R_REPLAY
    assert h.calls == 1 and list(h.pset.values) == after
    assert link.auth_refused[P.R_AUTH] == 3 and link.auth_refused[P.R_REPLAY] == 2


def test_get_requests_stay_open():
    u, h, au, link = _rig()
    for t, body, rt in ((P.T_GET_INFO, b"", P.T_INFO), (P.T_GET_STATUS, b"", P.T_STATUS),
                        (P.T_GET_PARAMS, P.get_params_body(0, 4), P.T_PARAMS),
                        (P.T_GET_AUTH, b"", P.T_AUTH_INFO)):
        (t2, _s, _b), = _exchange(u, link, P.encode_frame(t, 9, body))
        assert t2 == rt
        _exchange(u, link, P.encode_frame(P.T_GET_INFO, 10))  # break the dedup (type, seq)


def test_get_auth_reports_key_counter_and_lockout():
    u, h, au, link = _rig()
    _exchange(u, link, _wire(KEY, P.T_SET_TELEMETRY, 1, struct.pack("<H", 0), 7))
    (t, _s, body), = _exchange(u, link, P.encode_frame(P.T_GET_AUTH, 2))
    fl, kid, ctr, left, fails = struct.unpack(P.AUTH_INFO_FMT, body)
    assert t == P.T_AUTH_INFO and fl == P.AI_KEY | P.AI_ENFORCED
    assert kid == A.key_id(KEY) and ctr == 7 and left == 0 and fails == 0
    u2, h2, au2, link2 = _rig(None, True, P.CH_MASK_APP)
    (t, _s, body), = _exchange(u2, link2, P.encode_frame(P.T_GET_AUTH, 2))
    assert struct.unpack(P.AUTH_INFO_FMT, body)[0] == P.AI_ENFORCED | P.AI_WIRED


def test_lockout_refuses_even_valid_frames_with_its_own_reason():
    u, h, au, link = _rig()
    for i in range(A.FREE_FAILURES + 1):
        r = _nak_reason(_exchange(u, link, _wire(KEY, P.T_SET_PARAMS, i, _set_body(), i + 1,
                                                 b"\x55" * 16)))
        assert r == P.R_AUTH
    assert au.lockout_left_ms(link.now_ms) == A.LOCKOUT_BASE_MS
    good = _wire(KEY, P.T_SET_PARAMS, 20, _set_body(), 1)
    assert _nak_reason(_exchange(u, link, good)) == P.R_LOCKED
    assert h.calls == 0
    for _ in range(A.LOCKOUT_BASE_MS):
        link.tick()
    (t, _s, _b), = _exchange(u, link, good)
    assert t == P.T_ACK and h.calls == 1


def test_set_telemetry_needs_a_tag():
    u, h, au, link = _rig()
    assert _nak_reason(_exchange(u, link, P.encode_frame(P.T_SET_TELEMETRY, 1,
                                                         struct.pack("<H", 20)))) == P.R_AUTH
    assert link.telemetry_period_ms == 0
    (t, _s, body), = _exchange(u, link, _wire(KEY, P.T_SET_TELEMETRY, 2, struct.pack("<H", 20), 1))
    assert t == P.T_ACK and link.telemetry_period_ms == 20


def test_no_key_refuses_writes():
    u, h, au, link = _rig(None)
    assert _nak_reason(_exchange(u, link, _wire(KEY, P.T_SET_PARAMS, 1, _set_body(), 1))) == P.R_NO_KEY
    assert _nak_reason(_exchange(u, link, P.encode_frame(P.T_SET_PARAMS, 2, _set_body()))) == P.R_NO_KEY
    assert h.calls == 0


def _prov_body(key):
    return bytes((A.KEY_LEN,)) + key


def test_provision_only_on_the_wired_link():
    # over BLE: refused, signed or not, with or without a key
    for key in (None, KEY):
        u, h, au, link = _rig(key)
        assert _nak_reason(_exchange(u, link, P.encode_frame(P.T_PROVISION, 1,
                                                             _prov_body(KEY2)))) == P.R_AUTH
        if key is not None:
            assert _nak_reason(_exchange(u, link, _wire(KEY, P.T_PROVISION, 2, _prov_body(KEY2),
                                                        1))) == P.R_AUTH
        assert au.key == key and link.provision_refused >= 1
    # wired, no key yet: open
    u, h, au, link = _rig(None, True, P.CH_MASK_APP)
    (t, _s, body), = _exchange(u, link, P.encode_frame(P.T_PROVISION, 1, _prov_body(KEY)))
    assert t == P.T_ACK and struct.unpack_from("<I", body, 2)[0] == A.key_id(KEY)
    assert au.key == KEY and au.counter == 0
    # the key is persisted: a rebooted device has it
    assert A.Authenticator(au.store).key == KEY
    # wired, key present: an unsigned or wrongly signed replacement is refused ...
    assert _nak_reason(_exchange(u, link, P.encode_frame(P.T_PROVISION, 2, _prov_body(KEY2)))) == P.R_AUTH
    assert _nak_reason(_exchange(u, link, _wire(KEY2, P.T_PROVISION, 3, _prov_body(KEY2), 1))) == P.R_AUTH
    assert au.key == KEY
    # ... one signed with the current key rotates it; the counter restarts for the new key
    (t, _s, body), = _exchange(u, link, _wire(KEY, P.T_PROVISION, 4, _prov_body(KEY2), 1))
    assert t == P.T_ACK and au.key == KEY2 and au.counter == 0
    # bad length
    u, h, au, link = _rig(None, True, P.CH_MASK_APP)
    (t, _s, body), = _exchange(u, link, P.encode_frame(P.T_PROVISION, 1, b"\x10" + bytes(16)))
    assert t == P.T_NAK and au.key is None


def test_pilot_channel_accepts_only_button_and_heartbeat():
    u, h, au, link = _rig()
    for t in range(0x10, 0x20):
        if t == P.T_BUTTON or t == P.T_HEARTBEAT:
            continue
        for body in (b"", P.button_body(1, 1, 1), b"\x01\x01"):
            u.rx.extend(P.encode_frame(t, t, body))
            link.poll()
    assert link.unknown_types == 14 * 3 and link.pop_event() == 0 and u.tx == bytearray()
    # app-channel types never reach the event ring either, signed or not
    for t in (P.T_SET_PARAMS, P.T_SET_TELEMETRY, P.T_PROVISION, P.T_GET_AUTH):
        _exchange(u, link, _wire(KEY, t, 3, P.button_body(1, 1, 1), 100 + t))
    assert link.pop_event() == 0
    # a genuine BUTTON press still works
    u.rx.extend(P.encode_frame(P.T_BUTTON, 1, P.button_body(1, 1, 1)))
    link.poll()
    assert link.pop_event() == P.EV_FWD_PRESS
