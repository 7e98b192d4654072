"""The secured app channel end to end (docs/security.md): the worked signed examples of
docs/protocol.md s.9.4, unauthenticated / wrong-key / replayed writes rejected 100 % with the
device's parameters unchanged (full value arrays and the persisted set compared), lockout,
counter resync after another host or a reboot, key files, wired provisioning, and the bench.

References the code under test did not produce: tags from Python's hmac module, frames from the
`cobs` package + binascii.crc_hqx, the device = the unchanged firmware BleLink + Authenticator +
ParamStore behind the BLE module twin (tests/host/test_host_params.py DeviceServer).
"""
import binascii
import hashlib
import hmac
import os
import pathlib
import random
import re
import stat
import struct
import sys

import pytest

cobs = pytest.importorskip("cobs.cobs")

from byte_uart import ByteUart  # noqa: E402
from firmware import auth as AU  # noqa: E402
from firmware import params as PR  # noqa: E402
from firmware import protocol as P  # noqa: E402
from firmware.drivers.ble import BleLink  # noqa: E402
from host_tools import key_cmd  # noqa: E402
from host_tools import link as L  # noqa: E402
from host_tools.__main__ import main  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from test_host_params import DeviceServer, ParamHandler, write, write_key  # noqa: E402

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
KEY = bytes(range(0x40, 0x60))            # the documented test key
KEY2 = bytes(range(0x80, 0xA0))


def ref_tag(key, signed):
    return hmac.new(key, signed, hashlib.sha256).digest()[:16]


def ref_wire(raw):
    out = bytearray()
    for x in cobs.encode(raw):
        out += bytes((0x7D, x ^ 0x20)) if x in (0x24, 0x25, 0x7D) else bytes((x,))
    return bytes(out) + b"\x00"


def ref_frame(t, seq, body, counter=None, key=KEY, bad_tag=None):
    f = bytes((0x11 if counter is not None else 0x10, t, seq, len(body))) + body
    if counter is not None:
        f += struct.pack("<I", counter)
        f += bad_tag if bad_tag is not None else ref_tag(key, f)
    return ref_wire(f + struct.pack(">H", binascii.crc_hqx(f, 0xFFFF)))


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(autouse=True)
def no_default_key(tmp_path, monkeypatch):
    monkeypatch.setenv("PHOENIX_KEY", str(tmp_path / "no-such.key"))


class Rig(ByteUart):
    """The firmware link with an authenticator and a persisting handler, driven directly."""

    def __init__(self, key=KEY, wired=False, **lockout):
        self.h = ParamHandler()
        self.auth = AU.Authenticator(AU.KeyStore(self.h.bdev, AU.KEY_FIRST_BLOCK), **lockout)
        if key is not None:
            self.auth.provision(key)
        ByteUart.__init__(self)           # the Rig is the firmware's UART too
        self.link = BleLink(self, self.h, P.CH_MASK_APP if wired else P.CH_MASK_ALL, 512,
                            self.auth, wired)


    def send(self, wire):
        self.rx += wire
        while self.rx:
            self.link.poll()
        d = P.Deframer()
        out = []
        data = bytes(self.tx)
        self.tx = bytearray()
        i = 0
        while i < len(data):
            i = d.feed(data, i, len(data))
            if d.ready == P.READY_FRAME:
                out.append((d.frame[1], bytes(d.frame[4:4 + d.frame[3]])))
        return out

    def values(self):
        return list(self.h.pset.values)


def nak_reason(reply):
    (t, body), = reply
    assert t == P.T_NAK
    (_t, _s, errs) = P.parse_nak(body)
    assert len(errs) == 1 and errs[0][0] == P.PID_FRAME
    return errs[0][1]


def random_valid_pairs(rng):
    pairs = {}
    for _ in range(rng.randrange(1, 5)):
        pid = rng.choice((PR.P_MAX_HIP_FLEXION_DEG, PR.P_STEP_TIME_S, PR.P_SEATED_ANGLE_DEG,
                          PR.P_STANDING_ANGLE_DEG, PR.P_WALKING_ANGLE_DEG))
        r = PR.TABLE[pid]
        pairs[pid] = rng.randint(r[4], r[5])
    return list(pairs.items())


# ---------------------------------------------------------------- the ICD's signed examples
def _doc_frames():
    text = DOC.read_text().split("### 9.4")[1]
    out = {}
    for m in re.finditer(r"```frame\n(.*?)```", text, re.S):
        fields = dict(re.findall(r"^(\w+):\s*(.*)$", m.group(1), re.M))
        out[fields["name"]] = (bytes.fromhex(fields["raw"]), bytes.fromhex(fields["wire"]))
    return out


def test_doc_signed_examples_have_valid_tags_and_behave_as_documented():
    ex = _doc_frames()
    assert "documented test key" in DOC.read_text() and "%08X" % key_cmd.key_id(KEY) in DOC.read_text()
    signed = [n for n, (raw, _w) in ex.items() if raw[0] & P.F_AUTH]
    assert len(signed) >= 3
    for name in signed:
        raw, wire = ex[name]
        end = 4 + raw[3] + 4
        assert raw[end:end + 16] == ref_tag(KEY, raw[:end]), name
        assert ref_wire(raw) == wire and binascii.crc_hqx(raw, 0xFFFF) == 0
    rig = Rig()
    v = rig.values()
    v[PR.P_MAX_HIP_FLEXION_DEG] = 30000
    assert rig.h.pset.stage(v) == []
    (t, body), = rig.send(ex["GET_AUTH"][1])
    assert t == P.T_AUTH_INFO and body == ex["AUTH_INFO"][0][4:-2]
    before = rig.values()
    (t, body), = rig.send(ex["SET_PARAMS signed (counter 1)"][1])
    assert t == P.T_ACK and rig.values()[PR.P_MAX_HIP_FLEXION_DEG] == 35000
    doc_ack = ex["ACK of signed SET_PARAMS"][0][4:-2]
    assert body[:3] == doc_ack[:3] and body[9:] == doc_ack[9:]   # (param_seq, CRC differ)
    after = rig.values()
    assert [i for i in range(PR.N_PARAMS) if before[i] != after[i]] == [PR.P_MAX_HIP_FLEXION_DEG]
    (t, body), = rig.send(ex["SET_PARAMS unsigned"][1])
    assert (t, body) == (P.T_NAK, ex["NAK R_AUTH"][0][4:-2])
    (t, body), = rig.send(ex["SET_PARAMS replayed (counter 1 again, seq 0x0D)"][1])
    assert (t, body) == (P.T_NAK, ex["NAK R_REPLAY"][0][4:-2])
    assert rig.values() == after
    (t, body), = rig.send(ex["SET_TELEMETRY signed (counter 2)"][1])
    assert t == P.T_ACK and rig.link.telemetry_period_ms == 100
    wired = Rig(key=None, wired=True)
    (t, body), = wired.send(ex["PROVISION (wired link, first key)"][1])
    assert (t, body) == (P.T_ACK, ex["ACK of PROVISION"][0][4:-2])
    assert wired.auth.key == KEY
    assert nak_reason([(P.T_NAK, ex["NAK R_LOCKED"][0][4:-2])]) == P.R_LOCKED


# ---------------------------------------------------------------- 100 % rejection
N_EACH = 300


def test_unauthenticated_wrong_key_and_replayed_writes_rejected_every_time():
    rng = random.Random(6)
    rig = Rig(free_failures=3, lockout_base_ms=20, lockout_max_ms=50)
    counter = 0
    captured = []
    results = {"unsigned": [], "wrong_key": [], "replay": []}
    applied = 0
    for round_ in range(N_EACH):
        # one genuine write per round: the device's set moves on, so "unchanged" is meaningful
        for _ in range(60):          # let any lockout expire (device ms)
            rig.link.tick()
        counter += 1
        pairs = random_valid_pairs(rng)
        good = ref_frame(P.T_SET_PARAMS, rng.randrange(256), P.set_params_body(pairs), counter)
        reply = rig.send(good)
        if reply[0][0] == P.T_ACK:
            applied += 1
            captured.append(good)
        before = rig.values()
        persisted = rig.h.persisted()
        other = P.set_params_body(random_valid_pairs(rng))
        for kind, wire in (
                ("unsigned", ref_frame(P.T_SET_PARAMS, rng.randrange(256), other)),
                ("wrong_key", ref_frame(P.T_SET_PARAMS, rng.randrange(256), other,
                                        counter + rng.randrange(1, 100), KEY2)),
                ("replay", rng.choice(captured[:-1]) if len(captured) > 1 else
                 ref_frame(P.T_SET_PARAMS, rng.randrange(256), other, 0))):
            if kind == "replay":
                rig.send(P.encode_frame(P.T_GET_INFO, rng.randrange(256)))  # not the last request
            results[kind].append(nak_reason(rig.send(wire)))
            assert rig.values() == before, kind              # full arrays compared
            assert rig.h.persisted() == persisted, kind      # and what a reboot would load
    assert applied >= N_EACH * 0.9
    assert set(results["unsigned"]) <= {P.R_AUTH, P.R_LOCKED}
    assert set(results["wrong_key"]) <= {P.R_AUTH, P.R_LOCKED}
    assert set(results["replay"]) <= {P.R_REPLAY, P.R_LOCKED}
    assert all(len(v) == N_EACH for v in results.values())
    assert results["unsigned"].count(P.R_AUTH) > N_EACH * 0.5
    assert results["replay"].count(P.R_REPLAY) > N_EACH * 0.5


def test_lockout_refuses_valid_writes_then_recovers():
    rig = Rig()
    for i in range(3):
        assert nak_reason(rig.send(ref_frame(P.T_SET_PARAMS, i, b"\x01\x00", 10 + i,
                                             bad_tag=bytes(16)))) == P.R_AUTH
    assert rig.auth.lockout_left_ms(rig.link.now_ms) == 0       # 3 free failures
    assert nak_reason(rig.send(ref_frame(P.T_SET_PARAMS, 9, b"\x01\x00", 20,
                                         bad_tag=bytes(16)))) == P.R_AUTH
    before = rig.values()
    body = P.set_params_body([(PR.P_MAX_HIP_FLEXION_DEG, 30000)])
    good = ref_frame(P.T_SET_PARAMS, 30, body, 1)
    assert nak_reason(rig.send(good)) == P.R_LOCKED and rig.values() == before
    (t, info), = rig.send(P.encode_frame(P.T_GET_AUTH, 31))
    fl, kid, ctr, left, fails = struct.unpack(P.AUTH_INFO_FMT, info)
    assert (left, fails, ctr) == (1000, 4, 0)
    for _ in range(1000):
        rig.link.tick()
    (t, _b), = rig.send(good)
    assert t == P.T_ACK and rig.values()[PR.P_MAX_HIP_FLEXION_DEG] == 30000


# ---------------------------------------------------------------- the host tools
def _key_file(tmp_path, key=KEY, name="device.key", mode=0o600):
    return write_key(tmp_path, key, name, mode)


def test_push_signs_and_refuses_without_or_with_a_wrong_key(tmp_path, capsys):
    f = write(tmp_path, "max_hip_flexion_deg = 30\n")
    with DeviceServer(key=KEY) as dev:
        before = list(dev.handler.pset.values)
        # no key at all: sent unsigned, the device refuses, nothing changes
        rc, _o, err = run(["params", "push", f, "--port", dev.url], capsys)
        assert rc == 2 and "auth" in err and "this host does not hold the device's key" in err
        assert list(dev.handler.pset.values) == before and dev.handler.set_calls == 0
        # another key: the host sees the device's key id and sends nothing
        rc, _o, err = run(["params", "push", f, "--port", dev.url, "--key",
                           _key_file(tmp_path, KEY2, "other.key")], capsys)
        assert rc == 2 and "device holds key 0x%08x" % AU.key_id(KEY) in err
        assert "nothing sent" in err and dev.auth.bad_tags == 0
        assert list(dev.handler.pset.values) == before
        # a key file others can read is not used at all (not even the port is opened)
        loose = _key_file(tmp_path, KEY, "loose.key", 0o644)
        n_in = dev.bytes_in
        rc, _o, err = run(["params", "push", f, "--port", dev.url, "--key", loose], capsys)
        assert rc == 2 and "too open" in err and dev.bytes_in == n_in
        # the right key
        good = _key_file(tmp_path)
        rc, out, err = run(["params", "push", f, "--port", dev.url, "--key", good], capsys)
        assert rc == 0, err
        assert dev.handler.pset.values[PR.P_MAX_HIP_FLEXION_DEG] == 30000
        assert key_cmd.load_counter(good, KEY) == dev.auth.counter >= 2


def test_push_reports_a_lockout_and_changes_nothing(tmp_path, capsys):
    h = ParamHandler()
    auth = AU.Authenticator(AU.KeyStore(h.bdev), lockout_base_ms=5000)
    auth.provision(KEY)
    with DeviceServer(handler=h, auth=auth) as dev:
        for i in range(4):
            auth.verify(P.signing_bytes(P.T_SET_PARAMS, i, b"", 50 + i), 50 + i, bytes(16),
                        dev.link.now_ms)
        before = list(h.pset.values)
        f = write(tmp_path, "max_hip_flexion_deg = 30\n")
        rc, _o, err = run(["params", "push", f, "--port", dev.url, "--key", _key_file(tmp_path)],
                          capsys)
        assert rc == 2 and "locked" in err and "locked for another" in err
        assert list(h.pset.values) == before and h.persisted() == before


def test_counter_resync_after_another_host_and_after_a_reboot(tmp_path):
    kf = _key_file(tmp_path)
    with DeviceServer(key=KEY) as dev:
        # another host with the same key has gone far ahead
        dev.auth.counter = 500
        dev.auth.mark = 500
        with L.Link(dev.url, signer=key_cmd.signer_for(kf)) as link:
            link.auth_info = {"flags": P.AI_ENFORCED | P.AI_KEY, "key_id": AU.key_id(KEY),
                              "counter": 0, "lockout_ms": 0, "failures": 0}  # stale view
            assert L.set_telemetry(link, 100) == 100                # R_REPLAY -> resync -> ok
        assert dev.link.telemetry_period_ms == 100 and dev.auth.counter == 501
        assert dev.link.auth_refused[P.R_REPLAY] == 1
        # the device reboots: the persisted mark is above everything it accepted
        dev.link.auth = AU.Authenticator(dev.auth.store)
        assert dev.link.auth.counter > 501
        with L.Link(dev.url, signer=key_cmd.signer_for(kf)) as link:
            assert L.set_telemetry(link, 250) == 250
        assert dev.link.auth_refused[P.R_REPLAY] == 1               # GET_AUTH first: no refusal
        assert key_cmd.load_counter(kf, KEY) == dev.link.auth.counter


def test_key_generate_id_and_file_modes(tmp_path, capsys):
    path = tmp_path / "cfg" / "device.key"
    rc, out, err = run(["key", "generate", "--out", path], capsys)
    assert rc == 0, err
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(str(path) + ".counter").st_mode) == 0o600
    key = key_cmd.read_key(str(path))
    assert len(key) == 32 and ("0x%08x" % key_cmd.key_id(key)) in out
    rc, _o, err = run(["key", "generate", "--out", path], capsys)
    assert rc == 2 and "exists" in err and key_cmd.read_key(str(path)) == key
    rc, out, _e = run(["key", "id", "--key", path], capsys)
    assert rc == 0 and out.startswith("0x%08x" % AU.key_id(key))    # host and firmware agree
    os.chmod(path, 0o640)
    rc, _o, err = run(["key", "id", "--key", path], capsys)
    assert rc == 2 and "0640" in err and "chmod 600" in err


def test_key_provision_over_the_wired_link_only(tmp_path, capsys):
    k1 = _key_file(tmp_path, KEY, "k1.key")
    k2 = _key_file(tmp_path, KEY2, "k2.key")
    with DeviceServer(key=KEY) as dev:          # the BLE app link: refused by the host
        rc, _o, err = run(["key", "provision", "--port", dev.url, "--key", k2], capsys)
        assert rc == 2 and "not the device's wired provisioning link" in err
        assert dev.auth.key == KEY
    with DeviceServer(wired=True) as dev:
        assert not dev.auth.has_key()
        rc, out, err = run(["key", "provision", "--port", dev.url, "--key", k1], capsys)
        assert rc == 0, err
        assert dev.auth.key == KEY and "0x%08x" % AU.key_id(KEY) in out
        assert AU.KeyStore(dev.handler.bdev).load()[0] == KEY       # persisted
        rc, out, _e = run(["key", "provision", "--port", dev.url, "--key", k1], capsys)
        assert rc == 0 and "already holds" in out
        rc, _o, err = run(["key", "provision", "--port", dev.url, "--key", k2], capsys)
        assert rc == 2 and "--old-key" in err and dev.auth.key == KEY
        rc, _o, err = run(["key", "provision", "--port", dev.url, "--key", k2, "--old-key", k2],
                          capsys)
        assert rc == 2 and dev.auth.key == KEY
        rc, out, err = run(["key", "provision", "--port", dev.url, "--key", k2, "--old-key", k1],
                           capsys)
        assert rc == 0, err
        assert dev.auth.key == KEY2 and dev.auth.counter == 0
        assert key_cmd.load_counter(k2, KEY2) == 0


# ---------------------------------------------------------------- the bench
def test_bench_signs_pushes_refuses_unsigned_and_provisions_over_its_wired_uart():
    from hil_bench.bench import Bench

    b = Bench(plant="ideal", seed=0)
    assert b.auth.key == b.BENCH_KEY and b.hw.link.auth is b.auth
    b.run(50)
    before = list(b.loop.values)
    b.ble_twin.app_write(P.encode_frame(P.T_SET_PARAMS, 77, P.set_params_body(
        [(PR.P_MAX_HIP_FLEXION_DEG, 31000)])))
    b.run(100)
    reps = b.app_replies()
    assert [t for t, _b in reps] == ["NAK"] and list(b.loop.values) == before
    rec = b.app_push({"max_hip_flexion_deg": 32})      # host_tools' Link, bench key file
    b.run(400)
    assert rec["answer"] == "ACK" and rec["crc_matches_sent"]
    assert [t for t, _b in b.app_replies() if t in ("ACK", "NAK")] == ["ACK", "ACK"]
    assert b.loop.values[PR.P_MAX_HIP_FLEXION_DEG] == 32000
    assert b.auth.counter >= 2 and b.auth.accepted == 2     # both chunks signed and accepted
    # wired provisioning: rotation signed with the bench key
    body = bytes((32,)) + KEY2
    b.wired_uart_host.write(ref_frame(P.T_PROVISION, 1, body, b.auth.counter + 1, b.BENCH_KEY))
    b.run(20)
    d = P.Deframer()
    data = b.wired_uart_host.read() or b""
    i = d.feed(data, 0, len(data))
    assert d.ready == P.READY_FRAME and d.frame[1] == P.T_ACK and b.auth.key == KEY2
    assert AU.KeyStore(b.sd_twin).load()[0] == KEY2
    # and over BLE the same request is refused
    b.ble_twin.app_write(ref_frame(P.T_PROVISION, 2, bytes((32,)) + KEY, 1, KEY2))
    b.run(100)
    assert [t for t, _b in b.app_replies()] == ["NAK"] and b.auth.key == KEY2
    b.close()
