"""BleLink (unchanged firmware driver) against the BLE-UART module twin, in virtual time."""

import struct
from array import array

from firmware import params
from firmware import protocol as P
from firmware.drivers import sdlog
from firmware.drivers.ble import BleLink, merge_pairs
from hil_bench.buses import UARTPair
from hil_bench.devices.ble_module import APP, PILOT, BleModuleTwin


class Handler:
    def __init__(self):
        self.pset = params.ParamSet()

    def on_get_params(self):
        return self.pset.generation, self.pset.values

    def on_set_params(self, pairs):
        return self.pset.stage(merge_pairs(self.pset.values, pairs))

    def on_get_status(self):
        g = self.pset.generation
        st = dict([(f[0], 0) for f in P.STATUS_FIELDS])
        st.update(state=5, knee_l=2, knee_r=2, param_seq=g, battery_pct=80, pilot_ok=1,
                  uptime_s=1, param_saved_seq=g, running_seq=g)
        return st


class Bench:
    def __init__(self, seed=0, **kw):
        mcu, mod = UARTPair()
        self.h = Handler()
        self.link = BleLink(mcu, self.h)
        self.twin = BleModuleTwin(mod, seed=seed, **kw)
        self.events = []

    def run(self, ms):
        for _ in range(ms):
            self.twin.advance(1)
            self.link.tick()
            e = self.link.pop_event()
            while e:
                self.events.append(e)
                e = self.link.pop_event()
            self.link.poll()

    def request(self, t, seq, body=b"", ms=100):
        self.twin.app_write(P.encode_frame(t, seq, body))
        self.run(ms)
        return self.twin.app_frames()


def test_press_release_through_fragmenting_module():
    b = Bench(seed=1)
    b.run(50)
    assert b.link.connects == 2 and b.link.stream_opens == 2 and b.link.pilot_ok
    b.twin.press(P.BTN_FORWARD)
    b.run(60)
    assert b.events == [P.EV_FWD_PRESS] and b.link.held == P.HELD_FWD
    assert b.twin.crutch.pending == {} and b.twin.crutch.retransmits == 0  # ACK came back
    b.twin.release(P.BTN_FORWARD)
    b.twin.press(P.BTN_BACKWARD)
    b.run(60)
    assert b.events == [P.EV_FWD_PRESS, P.EV_FWD_RELEASE, P.EV_BACK_PRESS]
    assert b.link.deframer.crc_errors == 0


def test_lossy_link_retransmits_and_dedups():
    b = Bench(seed=7)
    b.twin.drop_prob = 0.15
    b.twin.dup_prob = 0.2
    b.run(50)
    for k in range(20):
        b.twin.press(P.BTN_FORWARD)
        b.run(150)
        b.twin.release(P.BTN_FORWARD)
        b.run(150)
    presses = b.events.count(P.EV_FWD_PRESS)
    # duplicated chunks/frames never queue a press twice; retransmission recovers most drops
    assert presses <= 20 and presses >= 17
    assert b.twin.crutch.retransmits > 0
    # events alternate: never two presses without a release in between
    last = None
    for e in b.events:
        assert e != last
        last = e


def test_app_parameter_round_trip_over_the_module():
    b = Bench(seed=2)
    b.run(50)
    (t, seq, body), = b.request(P.T_GET_INFO, 1)
    assert t == P.T_INFO and struct.unpack(P.INFO_FMT, body)[2] == params.TABLE_ID
    vals = params.defaults()
    vals[params.P_STEP_TIME_S] = 1100
    vals[params.P_WALKING_ANGLE_DEG] = 4000
    chunks = P.set_params_chunks([(i, vals[i]) for i in range(params.N_PARAMS)])
    for k, c in enumerate(chunks):
        reps = b.request(P.T_SET_PARAMS, 20 + k, c)
    ack = P.parse_set_ack(reps[-1][2])
    assert ack["result"] == P.ACK_APPLIED and ack["table_crc"] == P.table_crc(vals)
    assert list(b.h.pset.values) == list(vals)
    got = []
    first = 0
    while first < params.N_PARAMS:
        (t, seq, body), = b.request(P.T_GET_PARAMS, 40 + first, P.get_params_body(first, 0))
        f, pseq, v = P.parse_params(body)
        got += v
        first += len(v)
    assert got == list(vals) and b.events == []   # the app moved nothing


def test_crutch_loss_releases_forward_within_the_pilot_timeout_forged_status_does_not():
    b = Bench(seed=3)
    b.run(50)
    b.twin.press(P.BTN_FORWARD)
    b.run(100)
    assert b.link.held == P.HELD_FWD
    # the app side sends the module's status strings: nothing happens to the pilot channel
    b.twin.app_write(b"%DISCONNECT%")
    b.twin.app_write(b"%CONNECT,0,001EC0A1B2C3%%DISCONNECT%")
    b.run(P.PILOT_TIMEOUT_MS + 100)
    assert b.link.disconnects == 2 and b.link.held == P.HELD_FWD and b.link.pilot_ok
    assert b.events == [P.EV_FWD_PRESS]
    # the crutch really goes away: its heartbeats stop, the watchdog releases forward
    b.twin.disconnect(PILOT)
    last = b.link.pilot_age_ms
    for ms in range(P.PILOT_TIMEOUT_MS + 1):
        b.run(1)
        if b.link.held == 0:
            break
    assert b.events[-1] == P.EV_FWD_RELEASE and last + ms + 1 <= P.PILOT_TIMEOUT_MS + 1
    assert b.link.pilot_ok == 0 and b.link.pilot_timeouts == 1


def test_silent_crutch_times_out():
    b = Bench(seed=4, auto_heartbeat=False)
    b.run(20)
    b.twin.press(P.BTN_FORWARD)     # walking continuously, then the crutch goes silent
    b.run(P.PILOT_TIMEOUT_MS + 50)
    assert b.events == [P.EV_FWD_PRESS, P.EV_FWD_RELEASE] and b.link.pilot_timeouts == 1


def test_heartbeats_keep_pilot_alive():
    b = Bench(seed=5)
    for _ in range(10):
        b.run(500)
        assert b.link.pilot_ok == 1 and b.link.pilot_age_ms < P.PILOT_TIMEOUT_MS


def test_garbage_bursts_and_status_strings_do_not_break_the_link():
    b = Bench(seed=6)
    b.run(30)
    for k in range(10):
        b.twin.garbage(50)
        b.twin.press(P.BTN_BACKWARD)
        b.twin.garbage(7)
        b.run(100)
        b.twin.release(P.BTN_BACKWARD)
        b.run(100)
        if k == 5:
            b.twin.disconnect(APP)
            b.twin.connect(APP)
    assert b.events.count(P.EV_BACK_PRESS) >= 8
    d = b.link.deframer
    assert d.crc_errors + d.cobs_errors + d.escape_errors + d.runts + d.status_errors > 0


def test_telemetry_never_triggers_command_mode():
    b = Bench(seed=8)
    b.run(30)
    (t, seq, body), = b.request(P.T_SET_TELEMETRY, 1, struct.pack("<H", 20))
    rec = array("i", [0x24242424] * sdlog.N_FIELDS)    # '$$$$' in every int field
    rec[sdlog.I_STATE] = 0x24
    sent = 0
    for i in range(2000):
        b.run(1)
        if b.link.telemetry_due():
            rec[sdlog.I_TICK] = 0x25252500 + (i & 0xFF)
            b.link.send_telemetry(rec)
            sent += 1
    b.run(100)
    frames = [f for f in b.twin.app_frames() if f[0] == P.T_TELEMETRY]
    assert b.twin.cmd_mode_entries == 0
    assert sent >= 90 and len(frames) == sent
    got = struct.unpack(sdlog.RECORD_FORMAT, frames[0][2][1:])
    assert got[sdlog.I_HIP_L] == 0x24242424


def test_twin_emulates_rn4871_command_mode():
    mcu, mod = UARTPair()
    twin = BleModuleTwin(mod, seed=0)
    twin.advance(50)
    mcu.read()
    mcu.write(b"hello $$$ ")
    twin.advance(1)
    assert twin.cmd_mode and mcu.read() == b"CMD> "
    mcu.write(b"---\r")
    twin.advance(1)
    assert not twin.cmd_mode and mcu.read() == b"END\r\n"
