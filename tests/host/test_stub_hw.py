"""The drivers stack on the chip stubs (hil_bench/stand_ins/stub_hw.py): byte-identical on the
three runtimes, and the BLE app handler of firmware/hw.py DriverHw answers over the real protocol
(docs/protocol.md §4/§5: GET_STATUS -> STATUS, GET_PARAMS -> PARAMS, SET_PARAMS -> ACK applied)."""
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from firmware import params as P  # noqa: E402
from firmware import protocol as PR  # noqa: E402
from firmware.control import fsm as F  # noqa: E402
from hil_bench.stand_ins import stub_hw as SH  # noqa: E402

MPY = os.path.join(ROOT, ".venv", "bin", "micropython")
WASM = os.path.join(ROOT, ".tools", "wasm", "node_modules", "@micropython",
                    "micropython-webassembly-pyscript", "micropython.mjs")

# bring-up, then the first 6000 scripted ticks (seated -> bent forward -> seated -> bent forward
# again): every driver, the BLE parser and the logger have run; the full session is
# tests/firmware/test_stub_session.py on every runtime.
DIGEST_SCRIPT = """import sys
if "." not in sys.path:
    sys.path.insert(0, ".")
from hil_bench.stand_ins.stub_hw import StubSession
s = StubSession()
n = s.run(6000)
print("stub boot=%d ticks=%d visited=0x%03x state=%d checksum=%d blocks=%d frames=%d" % (
    s.boot_ticks, n, s.visited, s.loop.fsm.state, s.checksum, s.hw.sd.blocks_written,
    s.hw.link.deframer.frames))
"""


def _run(cmd):
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout
    return r.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def script(tmp_path_factory):
    p = tmp_path_factory.mktemp("stub") / "stub_digest.py"
    p.write_text(DIGEST_SCRIPT)
    return str(p)


@pytest.fixture(scope="module")
def cpython_digest(script):
    return _run([sys.executable, script])


def test_cpython_prefix_reaches_standing(cpython_digest):
    fields = dict(kv.split("=") for kv in cpython_digest.split()[1:])
    assert int(fields["ticks"]) == 6000
    # seated, seated->bent, bent forward, bent->seated (and on to bent forward again) in 6 s
    assert int(fields["visited"], 16) & 0xF == 0xF


@pytest.mark.skipif(not os.path.exists(MPY), reason="MicroPython unix port not installed (make setup)")
def test_unix_port_matches_cpython(script, cpython_digest):
    assert _run([MPY, script]) == cpython_digest


@pytest.mark.skipif(not (os.path.exists(WASM) and shutil.which("node")),
                    reason="WebAssembly port not installed (make setup)")
def test_wasm_port_matches_cpython(script, cpython_digest):
    assert _run(["node", "tools/mpy_wasm.mjs", script]) == cpython_digest


# ------------------------------------------------------------------ BLE app handler (DriverHw)
class App:
    """The therapist's app on the far side of the fake UART (host side: allocates freely)."""

    def __init__(self, session):
        self.s = session
        self.uart = session.board.uart
        self.uart.record = True
        self.seq = 0
        self.d = PR.Deframer()

    def request(self, msg_type, body=b""):
        w = PR.encode_frame(msg_type, self.seq, body)
        self.seq = (self.seq + 1) & 0xFF
        self.uart.tx = bytearray()
        self.uart.feed(w, 0, len(w))
        for _ in range(5):
            self.s.step()
        frames = []
        buf = bytes(self.uart.tx)
        i = 0
        while i < len(buf):
            i = self.d.feed(buf, i, len(buf))
            if self.d.ready == PR.READY_FRAME:
                f = bytes(self.d.frame[:self.d.length])
                frames.append((f[1], f[4:4 + f[3]]))
        assert len(frames) == 1, frames
        return frames[0]


@pytest.fixture()
def seated_session():
    s = SH.StubSession()
    s.run(200)
    return s


def test_get_status_reports_the_fsm_and_knees(seated_session):
    s = seated_session
    t, body = App(s).request(PR.T_GET_STATUS)
    assert t == PR.T_STATUS
    st = PR.parse_status(body)
    assert st["state"] == F.SEATED == s.loop.fsm.state
    assert st["knee_l"] == st["knee_r"] == 2   # stepper LOCKED
    assert st["faults"] == 0 and st["param_seq"] == 0 and st["log_lost"] == 0


def test_get_params_returns_the_active_table(seated_session):
    s = seated_session
    t, body = App(s).request(PR.T_GET_PARAMS, PR.get_params_body(0, 20))
    assert t == PR.T_PARAMS
    first, pseq, values = PR.parse_params(body)
    assert first == 0 and pseq == 0
    assert values == [s.loop.values[i] for i in range(20)]


def test_set_params_applies_all_or_nothing_and_counts_the_generation(seated_session):
    s = seated_session
    app = App(s)
    pid = P.P_STEP_TIME_S
    old = s.loop.values[pid]
    new = old + P.TABLE[pid][3] // 10          # +0.1 s
    t, body = app.request(PR.T_SET_PARAMS, PR.set_params_body([(pid, new)]))
    assert t == PR.T_ACK, body
    ack = PR.parse_set_ack(body)
    assert ack["result"] == PR.ACK_APPLIED and ack["param_seq"] == 1
    assert ack["echo"] == [(pid, new)]
    assert s.loop.values[pid] == new and s.loop.staged_seq == 1
    # an out-of-range value is refused and changes nothing
    t, body = app.request(PR.T_SET_PARAMS, PR.set_params_body([(pid, P.TABLE[pid][5] + 1)]))
    assert t == PR.T_NAK
    assert PR.parse_nak(body)[2] == [(pid, P.R_ABOVE_MAX)]
    assert s.loop.values[pid] == new and s.loop.staged_seq == 1
    # the stack keeps running fault-free on the new plan
    s.run(500)
    assert s.loop.fault_bits == 0 and s.hw.sensor_flags == 0


def test_status_reply_is_built_from_the_one_schema(seated_session):
    # issue 11: the STATUS reply of firmware/hw.py is a dict by STATUS_FIELDS name; the names
    # the handler gives and the schema the protocol packs are the same set, and the decoded
    # reply says what the device runs
    s = seated_session
    st = s.hw.on_get_status()
    assert sorted(st) == sorted(f[0] for f in PR.STATUS_FIELDS)
    app = App(s)
    t, body = app.request(PR.T_GET_STATUS, b"")
    assert t == PR.T_STATUS and len(body) == PR.STATUS_LEN
    d = PR.parse_status(body)
    assert d["state"] == s.loop.fsm.state
    assert d["running_seq"] == d["param_seq"] == s.loop.staged_seq
    assert d["running_crc"] == P.table_crc(s.loop.running_values) and d["commit_states"] == 0
    # a handler that forgets a field or invents one is refused, not packed misaligned
    bad = dict(st)
    del bad["uptime_s"]
    with pytest.raises(KeyError):
        PR.pack_status(bad)
    bad = dict(st, extra=1)
    with pytest.raises(KeyError):
        PR.pack_status(bad)


def test_crutch_frames_are_the_protocol_s_frames():
    # the crutch stand-in encodes its frames itself (allocation-free): every kind and sequence
    # number must be byte-identical to firmware/protocol.py's encoder
    c = SH.Crutch(SH.FakeUART())
    btn = ((PR.BTN_FORWARD, PR.ACT_PRESS, PR.HELD_FWD), (PR.BTN_FORWARD, PR.ACT_RELEASE, 0),
           (PR.BTN_BACKWARD, PR.ACT_PRESS, PR.HELD_BACK), (PR.BTN_BACKWARD, PR.ACT_RELEASE, 0))
    for seq in range(256):
        for k in range(8):
            if k < 4:
                want = PR.encode_frame(PR.T_BUTTON, seq, PR.button_body(*btn[k]))
            else:
                want = PR.encode_frame(PR.T_HEARTBEAT, seq, PR.heartbeat_body(k - 4))
            n = c.encode(k, seq)
            assert bytes(c.wire[:n]) == want, (k, seq)
