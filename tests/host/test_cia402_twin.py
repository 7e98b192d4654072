"""CiA 402 drive twin + CAN hub against the fact sheet (shared/reference/cia402_canopen.md) and
the firmware master (firmware/drivers/can_drive.py) against the twins: bring-up, CST torque path
(seed §2.3), feedback, and every fault knob detected / counted / flagged / recovered."""
import math
import random
import struct

import can
import cantools
import pytest

from firmware.drivers import can_drive as C
from hil_bench.can_network import CanNetwork
from hil_bench.devices import cia402_drive as D
from hil_bench.devices.cia402_drive import Cia402Drive, load_dbc


class Bench:
    """Master (firmware, through a CanAdapter) + two drive twins on one hub, 1 kHz."""

    def __init__(self, seed=0, **kw):
        self.net = CanNetwork()
        self.ad = self.net.adapter()
        self.d = [Cia402Drive(self.net, 1, seed=seed), Cia402Drive(self.net, 2, seed=seed + 1)]
        self.m = C.CanMaster(self.ad, (1, 2), **kw)
        self.frames = []
        self.net.listeners.append(lambda t, i, d, s: self.frames.append((round(t, 6), i, d)))
        self.result = 0
        self.ms = 0

    def step(self, tl=0, tr=0, n=1, background=True):
        for _ in range(n):
            if background:
                self.result = self.m.start()
            self.m.tick(tl, tr)
            for d in self.d:
                d.advance(0.001)
            self.net.advance(0.001)
            self.ms += 1

    def up(self, limit=1000):
        while self.result == 0 and self.ms < limit:
            self.step()
        assert self.result == 1, hex(self.m.flags)
        return self


def raw_sdo(net, node, cmd, index, sub, data=0):
    """Send one SDO request frame (encoded with the DBC) and return the decoded reply."""
    db = load_dbc()
    replies = []

    class Probe:
        def deliver(self, cid, d):
            if cid == 0x580 + node:
                replies.append(db.decode_message(cid, d, decode_choices=False))

    probe = net.attach(Probe())
    net.transmit(0x600 + node, db.encode_message(0x600 + node, {
        "sdo_command": cmd, "sdo_index": index, "sdo_subindex": sub, "sdo_data": data}), probe)
    net.endpoints.remove(probe)
    assert len(replies) == 1
    return replies[0]


# --- bring-up --------------------------------------------------------------------------------

def test_bring_up_to_operation_enabled_cst():
    b = Bench().up()
    assert b.ms < 300 and b.m.enabled
    for d in b.d:
        assert d.nmt == D.OPERATIONAL and d.state == D.OPERATION_ENABLED
        assert d._get(0x6061) == 10 and d._get(0x1017) == 50 and d._get(0x1006) == 1000
        assert d._get(0x6072) == 3627                      # 152 N·m peak / 41.9 N·m rated
        assert d.sdo_aborts == 0
    assert b.m.rated_mNm == 419
    # the sequence on the wire: NMT reset communication, boot-ups, SDOs, NMT start, SYNCs
    ids = [i for t, i, d in b.frames]
    assert ids.index(0x701) > ids.index(0x000)
    assert ids.index(0x080) > max(k for k, i in enumerate(ids) if i in (0x601, 0x602))


def test_heartbeat_producer_period():
    b = Bench().up()
    t0 = b.ms
    b.step(n=200)
    hb = [t for t, i, d in b.frames if i == 0x701 and t * 1000 >= t0]
    gaps = [round((y - x) * 1000) for x, y in zip(hb, hb[1:])]
    assert gaps and all(g == 50 for g in gaps)


def test_deterministic():
    runs = []
    for _ in range(2):
        b = Bench(seed=3).up()
        b.d[0].tpdo_loss_rate = 0.2
        b.step(12000, -3000, n=100)
        runs.append(b.frames)
    assert runs[0] == runs[1]


# --- torque path and feedback (seed §2.3, FS §8) -----------------------------------------------

def test_torque_command_reaches_output_with_current_loop_lag():
    b = Bench().up()
    b.step(0, 0, n=5)
    tau = b.d[0].tau_current_s
    b.step(20000, -152000)
    demand_l = b.d[0].demand_nm()
    assert demand_l == pytest.approx(20.0, abs=0.021)     # 1 per mille = 41.9 mN·m
    assert b.d[1].demand_nm() == pytest.approx(-151.98, abs=0.05)    # clamped by 6072h
    trace = []
    for _ in range(5):
        trace.append(b.d[0].applied_torque_nm)
        b.step(20000, -152000)
    # first-order lag: applied(k ms) = demand * (1 - exp(-k ms / tau)), from the SYNC on
    for k, val in enumerate(trace, start=1):
        assert val == pytest.approx(demand_l * (1 - math.exp(-k * 1e-3 / tau)), rel=1e-6)
    b.step(20000, -152000, n=20)
    assert b.m.torque[0] == pytest.approx(20000, abs=42)  # TPDO torque actual, back in mN·m
    assert abs(b.d[1].applied_torque_nm) <= 152.0


def test_no_torque_beyond_peak_even_with_big_commands():
    b = Bench().up()
    b.step(10 ** 6, -(10 ** 6), n=30)
    assert abs(b.d[0].applied_torque_nm) <= 152.0 and abs(b.d[1].applied_torque_nm) <= 152.0


def test_feedback_position_velocity():
    b = Bench().up()
    b.d[0].set_feedback(35.5, -120.25)
    b.d[1].set_feedback(-12.0, 400.0)
    b.step(n=2)
    assert b.m.pos_mdeg[0] == pytest.approx(35500, abs=1)
    assert b.m.vel[0] == pytest.approx(-120250, abs=1)
    assert b.m.pos_mdeg[1] == pytest.approx(-12000, abs=1)
    assert b.m.vel[1] == pytest.approx(400000, abs=1)
    assert b.m.age_ms[0] <= 1


# --- fault knobs ---------------------------------------------------------------------------------

def test_frame_loss_counted_exactly():
    b = Bench(seed=7).up()
    b.d[0].tpdo_loss_rate = 0.05
    b.d[1].drop_tpdos(3)
    b.step(n=1000)
    b.d[0].tpdo_loss_rate = 0.0
    b.step(n=2)
    assert b.d[0].tpdos_dropped > 50
    assert b.m.lost_tpdo[0] == b.d[0].tpdos_dropped
    assert b.m.lost_tpdo[1] == 3
    assert b.m.flags_seen & C.F_TPDO_MISSING and not b.m.flags & C.F_TPDO_MISSING


def test_heartbeat_stop_detected_and_recovered():
    b = Bench().up()
    b.d[1].heartbeat_enabled = False
    ms = 0
    while not b.m.leg_flags[1] & C.F_HEARTBEAT_LOST and ms < 400:
        b.step()
        ms += 1
    assert b.m.leg_flags[1] & C.F_HEARTBEAT_LOST and ms <= 150 + 1
    assert not b.m.enabled and b.m.hb_lost_events[1] == 1
    b.d[1].heartbeat_enabled = True
    b.step(n=60)
    assert not b.m.flags & C.F_HEARTBEAT_LOST and b.m.enabled


@pytest.mark.parametrize("kind,flag,code", [("overcurrent", C.F_EMCY_OVERCURRENT, 0x2310),
                                            ("overtemp", C.F_EMCY_OVERTEMP, 0x4310)])
def test_emcy_fault_and_reset(kind, flag, code):
    b = Bench().up()
    b.step(30000, 30000, n=10)
    b.d[0].inject_fault(kind)
    b.step(30000, 30000, n=3)
    m = b.m
    assert m.leg_flags[0] & flag and m.leg_flags[0] & C.F_DRIVE_FAULT
    assert m.emcy_code[0] == code and not m.enabled
    assert m.cw[0] == C.CW_DISABLE_VOLTAGE
    b.step(30000, 30000, n=10)
    assert b.d[0].applied_torque_nm == pytest.approx(0.0, abs=1e-6)
    assert b.d[1].applied_torque_nm == pytest.approx(30.0, abs=0.05)   # other hip unaffected
    m.fault_reset(0)                                  # cause still there: the drive refuses
    b.step(30000, 30000, n=30)
    assert b.d[0].state == D.FAULT and m.pstate[0] == C.PS_FAULT
    b.d[0].clear_fault()
    m.fault_reset(0)
    b.step(30000, 30000, n=10)
    assert m.enabled and not m.flags & (flag | C.F_EMCY | C.F_DRIVE_FAULT)
    assert b.d[0].emcy_sent[-1] == 0x0000             # "error reset" EMCY
    assert b.d[0].applied_torque_nm == pytest.approx(30.0, abs=0.05)


def test_master_adapter_bus_off_and_rpdo_timeout():
    b = Bench().up()
    b.step(20000, 20000, n=5)
    b.net.set_bus_off(b.ad, True)
    b.step(20000, 20000)
    assert b.m.flags & C.F_BUS_OFF and b.m.bus_off_events == 1
    b.step(20000, 20000, n=30)
    # the drives miss their RPDOs: deadline (1400h:5 = 20 ms) -> EMCY 8250h (FS §9), then the
    # abort connection option the master configured (6007h = 3, quick stop) and the quick stop
    # option (605Ah = 6: stay in Quick stop active): statusword 0x0217 pattern (FS §6)
    for d in b.d:
        assert d.emcy_sent[-1] == 0x8250 and d.state == D.QUICK_STOP_ACTIVE
        assert (D.STATUSWORD[d.state] & 0x6F) == 0x07
        assert d._get(0x6007) == 3 and d._get(0x605A) == 6
    b.net.set_bus_off(b.ad, False)
    b.step(20000, 20000, n=3)
    assert not b.m.flags & C.F_BUS_OFF and b.m.pstate[0] == C.PS_QUICK_STOP_ACTIVE
    assert not b.m.enabled and b.m.cw[0] == C.CW_QUICK_STOP      # the master keeps the hold
    b.m.fault_reset()                                            # transition 16
    b.step(20000, 20000, n=10)
    assert b.m.enabled and b.d[0].applied_torque_nm == pytest.approx(20.0, abs=0.05)


def test_master_silence_quick_stops_and_holds_position():
    b = Bench().up()
    b.step(10000, 10000, n=5)
    for d in b.d:
        d.set_feedback(12.0, 0.0)
    for _ in range(25):                               # firmware stalls: no tick for 25 ms
        for d in b.d:
            d.advance(0.001)
    assert all(d.state == D.QUICK_STOP_ACTIVE for d in b.d)
    # the drive's own loop holds where the stop began: no torque there, a restoring torque
    # (against the displacement, inside 6072h) away from it
    d = b.d[0]
    assert d.demand_nm() == pytest.approx(0.0, abs=1e-9)
    d.set_feedback(14.0, 0.0)
    assert d.demand_nm() < 0
    d.set_feedback(-60.0, 0.0)
    assert 0 < d.demand_nm() <= 152.0 + 1e-9


@pytest.mark.parametrize("reaction, state", [(0, D.OPERATION_ENABLED), (1, D.FAULT),
                                             (2, D.SWITCH_ON_DISABLED),
                                             (3, D.QUICK_STOP_ACTIVE)])
def test_abort_connection_option_6007h(reaction, state):
    """FS §8 6007h, values per CiA 402: 0 no action, 1 fault, 2 disable voltage, 3 quick stop."""
    b = Bench().up()
    b.step(10000, 10000, n=5)
    d = b.d[0]
    assert raw_sdo(b.net, 1, 0x2B, 0x6007, 0, reaction)["sdo_command"] == 0x60
    for _ in range(30):
        d.advance(0.001)
    d.advance(0.001)                                  # fault reaction active -> fault
    assert d.state == state
    assert d.connection_losses and d.connection_losses[0][1] == 0x8250
    if state != D.QUICK_STOP_ACTIVE and state != D.OPERATION_ENABLED:
        assert d.demand_nm() == 0.0


@pytest.mark.parametrize("option, state", [(0, D.SWITCH_ON_DISABLED), (2, D.SWITCH_ON_DISABLED),
                                           (6, D.QUICK_STOP_ACTIVE)])
def test_quick_stop_option_605ah(option, state):
    """605Ah: 0 disable the drive function; 1..4 stop, then Switch on disabled; 5..8 stop and
    stay in Quick stop active (CiA 402; FS §8 names the object)."""
    b = Bench().up()
    d = b.d[0]
    assert raw_sdo(b.net, 1, 0x2B, 0x605A, 0, option)["sdo_command"] == 0x60
    d.set_feedback(5.0, 0.0)                          # at standstill
    d._controlword(0x0002)                            # quick stop (FS §6 transition 11)
    d.advance(0.001)
    assert d.state == state


def test_6007h_and_605ah_refuse_out_of_range_values():
    b = Bench().up()
    for index, bad in ((0x6007, 4), (0x6007, 0xFFFF), (0x605A, 9)):
        r = raw_sdo(b.net, 1, 0x2B, index, 0, bad)
        assert r["sdo_command"] == 0x80 and r["sdo_data"] == D.ABORT_RANGE


def test_heartbeat_consumer_1016h():
    """FS §3: 1016h:n = node-ID in bits 23..16, time in ms in bits 15..0; a missing heartbeat
    raises EMCY 8130h.  Monitoring starts with the first heartbeat from that node (CiA 301)."""
    b = Bench().up()
    d = b.d[0]
    assert d._get(0x1016, 1) == (C.MASTER_NODE_ID << 16) | b.m.hb_timeout_ms   # bring-up
    b.step(n=200)
    hb = [f for f in b.frames if f[1] == 0x700 + C.MASTER_NODE_ID]
    assert len(hb) >= 3 and all(f[2] == bytes([0x05]) for f in hb)   # operational (FS §3)
    gaps = [round(1000 * (b2[0] - a[0])) for a, b2 in zip(hb, hb[1:])]
    assert set(gaps) == {b.m.hb_period_ms}
    # without RPDO deadline monitoring only the consumer can tell that the master stopped
    assert raw_sdo(b.net, 1, 0x2B, 0x1400, 5, 0)["sdo_command"] == 0x60
    last_hb = [f for f in b.frames if f[1] == 0x700 + C.MASTER_NODE_ID][-1][0]
    stop_ms = None
    for ms in range(1, b.m.hb_timeout_ms + 5):         # the master stalls
        d.advance(0.001)
        if stop_ms is None and d.state != D.OPERATION_ENABLED:
            stop_ms = ms
    since_hb = round(1000 * (b.net.time_s - last_hb))
    assert abs(stop_ms - (b.m.hb_timeout_ms - since_hb)) <= 1   # the consumer time, +-1 tick
    assert d.emcy_sent[-1] == 0x8130 and d.state == D.QUICK_STOP_ACTIVE
    assert d.connection_losses == [d.connection_losses[0]] and d.connection_losses[0][1] == 0x8130


def test_drive_reboot_detected_and_restart():
    b = Bench().up()
    b.d[0].power_on()                                  # brown-out: boot-up, defaults
    b.step(n=3)
    assert b.m.leg_flags[0] & C.F_DRIVE_RESET and b.m.leg_flags[0] & C.F_TPDO_MISSING
    assert not b.m.enabled
    b.m.restart()
    b.result = 0
    t0 = b.ms
    b.up(limit=t0 + 1000)
    assert b.m.enabled and not b.m.flags


def test_boot_timeout_when_a_drive_is_missing():
    net = CanNetwork()
    ad = net.adapter()
    Cia402Drive(net, 1)
    m = C.CanMaster(ad, (1, 2), boot_timeout_ms=100)
    r = 0
    for _ in range(300):
        r = m.start()
        m.tick(0, 0)
        if r:
            break
    assert r == -1 and m.flags & C.F_BOOT_TIMEOUT


# --- the SDO server (FS §4) -------------------------------------------------------------------

def test_sdo_server_fact_sheet_exchanges():
    net = CanNetwork()
    d = Cia402Drive(net, 1)
    r = raw_sdo(net, 1, 0x2F, 0x6060, 0, 10)             # write 6060h = 10 -> 0x60 echo
    assert (r["sdo_command"], r["sdo_index"], r["sdo_subindex"]) == (0x60, 0x6060, 0)
    r = raw_sdo(net, 1, 0x40, 0x6041, 0)                 # read statusword -> 0x4B, 2 bytes
    assert r["sdo_command"] == 0x4B and r["sdo_data"] == 0x0250
    r = raw_sdo(net, 1, 0x40, 0x2000, 0)                 # FS §11 abort "object does not exist"
    assert r["sdo_command"] == 0x80 and r["sdo_data"] == 0x06020000
    r = raw_sdo(net, 1, 0x40, 0x6060, 7)
    assert r["sdo_data"] == D.ABORT_NO_SUBINDEX
    r = raw_sdo(net, 1, 0x2B, 0x6041, 0, 1)
    assert r["sdo_data"] == D.ABORT_READ_ONLY
    r = raw_sdo(net, 1, 0x2F, 0x6060, 0, 8)              # CSP: not supported by this drive
    assert r["sdo_data"] == D.ABORT_RANGE
    r = raw_sdo(net, 1, 0x23, 0x1600, 1, 0x60400010)     # mapping while RPDO1 valid? it is
    assert r["sdo_command"] == 0x60                      # invalid by default (bit 31 set)
    r = raw_sdo(net, 1, 0x23, 0x1600, 2, 0x607A0020)     # target position: not mappable here
    assert r["sdo_data"] == D.ABORT_NOT_MAPPABLE
    r = raw_sdo(net, 1, 0x2F, 0x1600, 0, 1)              # only the FS §5 CST layout
    assert r["sdo_data"] == D.ABORT_NOT_MAPPABLE
    assert d.sdo_aborts == 6


# --- recording and python-can -------------------------------------------------------------------

def test_record_to_asc_and_decode(tmp_path):
    b = Bench()
    rec = b.net.record(tmp_path / "hip.asc")
    b.up()
    b.step(5000, -5000, n=20)
    rec.close()
    msgs = list(can.ASCReader(str(tmp_path / "hip.asc")))
    assert len(msgs) == rec.count == len(b.frames)
    db = load_dbc()
    for msg in msgs:
        m = db.get_message_by_frame_id(msg.arbitration_id)
        assert len(msg.data) == m.length
        db.decode_message(msg.arbitration_id, msg.data)
    assert msgs[-1].timestamp == pytest.approx(b.frames[-1][0], abs=1e-3)


def test_buffered_recorder_writes_what_python_can_writes_frame_by_frame(tmp_path):
    """CanRecorder hands frames to can.Logger in batches (issue 7); the file must be the one
    can.Logger writes when it gets every frame as it happens (the date line aside)."""
    b = Bench()
    rec = b.net.record(tmp_path / "batched.asc")
    rec.FLUSH_EVERY = 7                      # several flushes, one of them partial at close
    ref = can.Logger(str(tmp_path / "direct.asc"))
    b.net.listeners.append(lambda t, i, d, s: ref.on_message_received(can.Message(
        timestamp=t, arbitration_id=i, is_extended_id=False, data=d, dlc=len(d),
        channel=b.net.name)))
    b.up()
    for k in range(30):
        b.step(5000, -5000, n=1)
        rec.drain(3)                         # the bench drains a few frames per tick
    rec.close()
    ref.stop()
    batched = (tmp_path / "batched.asc").read_text().splitlines()
    direct = (tmp_path / "direct.asc").read_text().splitlines()
    assert batched[0].startswith("date ") and direct[0].startswith("date ")
    assert len(batched) > 100 and batched[1:] == direct[1:]


# --- the struct fast path for the cyclic PDOs against cantools (the reference) ----------------

def _extremes_and_random(rng, lo, hi, n):
    edges = [lo, hi, 0, -1 if lo < 0 else 1, lo + 1, hi - 1]
    return edges + [rng.randint(lo, hi) for _ in range(n)]


@pytest.mark.parametrize("node", [1, 2])
def test_pdo_struct_layouts_match_cantools_bit_for_bit(node):
    """RPDO1 / TPDO1 / TPDO2 go through struct on the bench's hot path instead of cantools:
    over extremes and thousands of random values, every encoding equals cantools' encode with
    hil_bench/dbc/phoenix.dbc, and every decoding equals cantools' decode (types included)."""
    db = cantools.database.load_file(D.DBC_PATH)
    rng = random.Random(402 + node)
    tpdo1 = db.get_message_by_frame_id(0x180 + node)
    tpdo2 = db.get_message_by_frame_id(0x280 + node)
    rpdo1 = db.get_message_by_frame_id(0x200 + node)
    n = 3000
    for sw, tq, md in zip(_extremes_and_random(rng, 0, 0xFFFF, n),
                          _extremes_and_random(rng, -0x8000, 0x7FFF, n),
                          _extremes_and_random(rng, -0x80, 0x7F, n)):
        assert D.TPDO1.pack(sw, tq, md) == tpdo1.encode(
            {"statusword": sw, "torque_actual": tq, "modes_display": md})
    for pos, vel in zip(_extremes_and_random(rng, -2 ** 31, 2 ** 31 - 1, n),
                        _extremes_and_random(rng, -2 ** 31, 2 ** 31 - 1, n)):
        assert D.TPDO2.pack(pos, vel) == tpdo2.encode({"position_actual": pos,
                                                       "velocity_actual": vel})
    for cw, tt in zip(_extremes_and_random(rng, 0, 0xFFFF, n),
                      _extremes_and_random(rng, -0x8000, 0x7FFF, n)):
        data = rpdo1.encode({"controlword": cw, "target_torque": tt})
        assert D.RPDO1.pack(cw, tt) == data
    for _ in range(n):                           # decoding: any 4 bytes on the wire
        data = bytes(rng.randrange(256) for _ in range(4))
        ref = rpdo1.decode(data, decode_choices=False)
        got = D.RPDO1.unpack(data)
        assert got == (ref["controlword"], ref["target_torque"])
        assert [type(x) for x in got] == [type(ref[k]) for k in ("controlword", "target_torque")]
    # out of range: both refuse (cantools with EncodeError, struct with struct.error)
    for bad in ({"statusword": 0x10000, "torque_actual": 0, "modes_display": 0},
                {"statusword": 0, "torque_actual": 0x8000, "modes_display": 0},
                {"statusword": 0, "torque_actual": 0, "modes_display": 128}):
        with pytest.raises(cantools.database.EncodeError):
            tpdo1.encode(bad)
        with pytest.raises(struct.error):
            D.TPDO1.pack(bad["statusword"], bad["torque_actual"], bad["modes_display"])


def test_twin_pdo_frames_decode_with_cantools_to_the_object_dictionary():
    """On the bus: every TPDO the twin sends decodes with cantools to the object dictionary
    values it was sent from, and RPDOs sent with cantools' encoding land in the twin."""
    b = Bench()
    db = load_dbc()
    b.up()
    seen = 0
    for k in range(200):
        b.d[0].set_feedback(37.0 * math.sin(k / 30.0), 250.0 * math.cos(k / 30.0))
        start = len(b.frames)
        b.step(500 * (k % 7) - 1500, -200, n=1)
        for _t, fid, data in b.frames[start:]:
            if fid in (0x181, 0x281):
                sig = db.decode_message(fid, data, decode_choices=False)
                od = b.d[0].od
                if fid == 0x181:
                    assert sig == {"statusword": od[(0x6041, 0)].value,
                                   "torque_actual": od[(0x6077, 0)].value,
                                   "modes_display": od[(0x6061, 0)].value}
                else:
                    assert sig == {"position_actual": od[(0x6064, 0)].value,
                                   "velocity_actual": od[(0x606C, 0)].value}
                seen += 1
    assert seen >= 300
    start = len(b.frames)
    b.step(30000, -20000, n=1)
    for node in (1, 2):
        rpdo = [d for _t, fid, d in b.frames[start:] if fid == 0x200 + node]
        sig = db.decode_message(0x200 + node, rpdo[-1], decode_choices=False)
        assert sig["target_torque"] != 0
        assert b.d[node - 1].od[(0x6071, 0)].value == sig["target_torque"]
        assert b.d[node - 1].od[(0x6040, 0)].value == sig["controlword"]


def test_python_can_virtual_bridge():
    b = Bench()
    br = b.net.bridge("virtual", channel="phoenix-test-bridge")
    tool = can.Bus(interface="virtual", channel="phoenix-test-bridge")
    try:
        b.up()
        got = []
        while True:
            msg = tool.recv(timeout=0)
            if msg is None:
                break
            got.append(msg.arbitration_id)
        assert 0x080 in got and 0x181 in got and 0x000 in got
        # an external tool stops node 2 (NMT stop): the bench sees it on the next pump()
        tool.send(can.Message(arbitration_id=0x000, data=[0x02, 0x02], is_extended_id=False))
        br.pump()
        assert b.d[1].nmt == D.STOPPED
        b.step(n=3)
        assert b.m.leg_flags[1] & C.F_TPDO_MISSING
    finally:
        tool.shutdown()
        br.close()


def test_twin_against_the_canopen_package_client():
    """Independent conformance check: the `canopen` package's SDO client / NMT master / heartbeat
    consumer talking to the twin over the python-can virtual bridge (a pump thread runs the
    bench side; the twin itself stays single-threaded)."""
    canopen = pytest.importorskip("canopen")
    import threading
    import time

    net = CanNetwork()
    drive = Cia402Drive(net, 1)
    chan = "phoenix-canopen-check"
    br = net.bridge("virtual", channel=chan)
    stop = threading.Event()
    lock = threading.Lock()

    def pump():
        while not stop.is_set():
            with lock:
                br.pump()
                drive.advance(0.001)
            time.sleep(0.001)

    network = canopen.Network()
    network.connect(interface="virtual", channel=chan)
    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        node = network.add_node(1, canopen.ObjectDictionary())
        assert node.sdo.upload(0x6041, 0) == b"\x50\x02"          # Switch on disabled 0x0250
        node.sdo.download(0x6060, 0, b"\x0a")                     # CST
        assert node.sdo.upload(0x6061, 0) == b"\x0a"
        assert node.sdo.upload(0x6076, 0) == (419).to_bytes(4, "little")
        node.sdo.download(0x1017, 0, (20).to_bytes(2, "little"))  # heartbeat producer 20 ms
        with pytest.raises(canopen.SdoAbortedError) as err:
            node.sdo.upload(0x2000, 0)
        assert err.value.code == 0x06020000
        node.nmt.state = "OPERATIONAL"                            # NMT start 01 01
        node.nmt.wait_for_heartbeat(timeout=2.0)
        assert node.nmt.state == "OPERATIONAL" and drive.nmt == D.OPERATIONAL
    finally:
        stop.set()
        th.join()
        network.disconnect()
        br.close()
