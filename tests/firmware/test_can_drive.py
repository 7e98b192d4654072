# CANopen / CiA 402 master against the fact sheet's worked frames
# (shared/reference/cia402_canopen.md §6, §11; node-ID 5 as there) and a small drive stub.
# Runs under CPython, MicroPython unix and WebAssembly.  Fault knobs against the full twin:
# tests/host/test_cia402_twin.py.
from firmware.compat import heap_lock, heap_unlock, IS_MICROPYTHON
from firmware.drivers import can_drive as C
from hil_bench.stand_ins.chips.stub_cia402 import FakeCAN, StubDrive


def rig(nodes=(5, 6), **kw):
    can = FakeCAN()
    drives = (StubDrive(can, nodes[0]), StubDrive(can, nodes[1]))
    m = C.CanMaster(can, nodes, **kw)
    return can, drives, m


def step(can, drives, m, tl=0, tr=0):
    m.tick(tl, tr)
    drives[0].tick_ms()
    drives[1].tick_ms()


def bring_up(can, drives, m, limit=500):
    r = 0
    n = 0
    while r == 0 and n < limit:
        r = m.start()
        step(can, drives, m)
        n += 1
    return r, n


def running(**kw):
    can, drives, m = rig(**kw)
    r, n = bring_up(can, drives, m)
    assert r == 1, hex(m.flags)
    return can, drives, m


def hexs(b):
    return "".join("%02X" % x for x in b)


# --- FS §6 state decoding, verbatim example words --------------------------------------------

def test_power_state_example_words():
    assert C.power_state(0x0250) == C.PS_SWITCH_ON_DISABLED
    assert C.power_state(0x0231) == C.PS_READY_TO_SWITCH_ON
    assert C.power_state(0x0233) == C.PS_SWITCHED_ON
    assert C.power_state(0x0237) == C.PS_OPERATION_ENABLED
    assert C.power_state(0x1637) == C.PS_OPERATION_ENABLED
    assert C.power_state(0x0217) == C.PS_QUICK_STOP_ACTIVE
    assert C.power_state(0x0218) == C.PS_FAULT
    assert C.power_state(0x0608) == C.PS_FAULT
    assert C.power_state(0x0000) == C.PS_NOT_READY
    assert C.power_state(0x000F) == C.PS_FAULT_REACTION_ACTIVE


def test_controlword_constants():
    assert (C.CW_SHUTDOWN, C.CW_SWITCH_ON, C.CW_ENABLE_OPERATION) == (0x0006, 0x0007, 0x000F)
    assert (C.CW_DISABLE_VOLTAGE, C.CW_QUICK_STOP, C.CW_FAULT_RESET) == (0x0000, 0x0002, 0x0080)


# --- FS §11 worked frames (node 5) -------------------------------------------------------------

def test_bringup_frames_fact_sheet():
    can, drives, m = rig(hb_period_ms=100)
    can.record = True
    r, n = bring_up(can, drives, m)
    assert r == 1 and m.enabled
    sdo = can.frames(0x605)
    assert "2F6060000A000000" in sdo                   # SDO write 0x6060 = 10
    assert "2B17100064000000" in sdo                   # SDO write 0x1017 = 100 ms
    assert "2300140105020080" in sdo                   # disable RPDO1 (COB-ID 0x80000205)
    assert "2300160110004060" in sdo                   # map 0x1600:1 = 0x60400010
    assert "4061600000000000" in sdo                   # read back 6061h (FS §7)
    assert sdo.index("2F6060000A000000") < sdo.index("4061600000000000")
    nmt = can.frames(0x000)
    assert nmt[0] == "8205" and nmt[1] == "8206"       # reset communication first (FS §10)
    assert "0105" in nmt and "0106" in nmt             # "NMT start node 5"
    assert nmt.index("0105") > 1
    assert can.frames(0x080)[0] == ""                  # SYNC: DLC 0
    # RPDO controlwords: shutdown -> switch on -> enable operation (FS §10 step 4)
    seen = drives[0].cw_seen
    assert list(seen[:drives[0].cw_seen_n]) == [0x06, 0x07, 0x0F]


def test_rpdo_torque_frames_fact_sheet():
    can, drives, m = running()
    can.record = True
    # 150 per mille of 6076h = 419 mN·m at the motor = 0.15 * 41.9 N·m = 6285 mN·m at the output
    step(can, drives, m, 6285, -6285)
    assert can.frames(0x205)[-1] == "0F009600"          # RPDO1: 0x000F, +150 per mille
    assert can.frames(0x206)[-1] == "0F006AFF"          # RPDO1: 0x000F, -150 per mille


def test_tpdo_decode_fact_sheet():
    can, drives, m = running()
    can.inject(0x185, "37 06 94 00")                    # TPDO1: status 0x0637, torque 148
    can.inject(0x285, "40 E2 01 00 30 F8 FF FF")        # TPDO2: pos 123456, vel -2000
    m.receive()
    assert m.statusword[0] == 0x0637 and m.pstate[0] == C.PS_OPERATION_ENABLED
    assert m.torque[0] == 6201                          # 148 * 41.9 = 6201.2 mN·m
    assert m.pos_mdeg[0] == 108506                      # 123456 / 409600 turns = 108.506 deg
    assert m.vel[0] == -1758                            # -2000 / 409600 * 360000 = -1757.8


def test_emcy_fact_sheet():
    can, drives, m = running()
    can.inject(0x085, "10 43 09 00 00 00 00 00")        # EMCY 0x4310, register 0x09
    m.receive()
    assert m.emcy_code[0] == 0x4310 and m.emcy_reg[0] == 0x09
    assert m.flags & C.F_EMCY and m.flags & C.F_EMCY_OVERTEMP
    assert not m.flags & C.F_EMCY_OVERCURRENT
    can.inject(0x085, "00 00 00 00 00 00 00 00")        # EMCY error reset
    m.receive()
    assert not m.flags & (C.F_EMCY | C.F_EMCY_OVERTEMP)
    assert m.flags_seen & C.F_EMCY_OVERTEMP and m.emcy_count[0] == 2


def test_emcy_classes():
    can, drives, m = running()
    for frame, flag in (("10 23 03 00 00 00 00 00", C.F_EMCY_OVERCURRENT),
                        ("20 32 05 00 00 00 00 00", C.F_EMCY_VOLTAGE),
                        ("30 81 11 00 00 00 00 00", C.F_EMCY_COMM)):
        can.inject(0x086, frame)
        m.receive()
        assert m.leg_flags[1] & flag and m.flags & C.F_EMCY
        assert not m.leg_flags[0] & C.F_EMCY


def test_heartbeat_fact_sheet():
    can, drives, m = running()
    can.inject(0x705, "05")
    m.receive()
    assert m.nmt[0] == C.HB_OPERATIONAL
    can.inject(0x705, "00")                             # boot-up while running: drive reset
    m.receive()
    assert m.leg_flags[0] & C.F_DRIVE_RESET


def test_sdo_abort_fact_sheet():
    can, drives, m = rig()
    drives[0].abort_index = 0x6060
    r, n = bring_up(can, drives, m)
    assert r == -1 and m.flags & C.F_SDO_ABORT
    assert m.sdo_abort_code == 0x06020000 and m.sdo_abort_index == 0x606000
    assert not m.enabled


def test_sdo_abort_frame_verbatim():
    # FS §11: abort "object does not exist" for 0x2000 as a reply parsed by the master
    can, drives, m = rig()
    m._script = [(0, 1, 0x2000, 0, 1, 0)]
    m._step = 0
    m.phase = C.PH_CONFIG
    m._t_sdo = -1
    m.start()
    drives[0].nodes = None
    can.count = 0
    can.inject(0x585, "80 00 20 00 00 00 02 06")
    m.receive()
    assert m.start() == -1 and m.sdo_abort_code == 0x06020000


# --- units ---------------------------------------------------------------------------------------

def test_torque_scaling_and_limits():
    can, drives, m = running()
    can.record = True
    step(can, drives, m, 41900, 152000)                  # continuous / peak at the output
    assert can.frames(0x205)[-1] == "0F00E803"           # 1000 per mille
    assert can.frames(0x206)[-1] == "0F002B0E"           # 3627 = floor(152000 / 41.9)
    step(can, drives, m, 500000, -500000)                # clamped to the peak
    assert can.frames(0x205)[-1] == "0F002B0E"
    assert can.frames(0x206)[-1] == "0F00D5F1"           # -3627


def test_no_torque_unless_operation_enabled():
    can, drives, m = rig()
    can.record = True
    r = 0
    while r == 0:
        r = m.start()
        step(can, drives, m, 20000, 20000)
        for d in can.frames(0x205):
            if d[:4] != "0F00" or m.pstate[0] != C.PS_OPERATION_ENABLED:
                assert d[4:] == "0000", d
        can.log = []


# --- faults -------------------------------------------------------------------------------------

def test_heartbeat_lost_and_back():
    can, drives, m = running()
    drives[1].heartbeat_on = False
    for _ in range(200):
        step(can, drives, m)
    assert m.leg_flags[1] & C.F_HEARTBEAT_LOST and not m.leg_flags[0] & C.F_HEARTBEAT_LOST
    assert m.hb_lost_events[1] == 1 and not m.enabled
    drives[1].heartbeat_on = True
    for _ in range(60):
        step(can, drives, m)
    assert not m.flags & C.F_HEARTBEAT_LOST and m.enabled


def test_tpdo_loss_counted():
    can, drives, m = running()
    drives[0].drop = 3
    step(can, drives, m)
    step(can, drives, m)
    assert m.leg_flags[0] & C.F_TPDO_MISSING
    step(can, drives, m)
    step(can, drives, m)
    assert m.lost_tpdo[0] == 3 and m.lost_tpdo[1] == 0
    assert not m.flags & C.F_TPDO_MISSING and m.flags_seen & C.F_TPDO_MISSING


def test_bus_off_detected_without_sending():
    can, drives, m = running()
    sent = can.sent
    can.bus_off = True
    step(can, drives, m)
    assert m.flags & C.F_BUS_OFF and can.sent == sent and m.bus_off_events == 1
    can.bus_off = False
    step(can, drives, m)
    assert not m.flags & C.F_BUS_OFF


def test_send_failure_counted():
    can, drives, m = running()
    can.fail_send = True
    step(can, drives, m)
    assert m.flags & C.F_SEND_FAIL and m.send_errors == 3
    can.fail_send = False
    step(can, drives, m)
    assert not m.flags & C.F_SEND_FAIL


def test_drive_fault_and_fault_reset():
    can, drives, m = running()
    drives[0].emcy(0x2310, 0x03)
    step(can, drives, m)
    step(can, drives, m)
    assert m.leg_flags[0] & C.F_DRIVE_FAULT and m.leg_flags[0] & C.F_EMCY_OVERCURRENT
    assert not m.enabled and m.cw[0] == C.CW_DISABLE_VOLTAGE
    m.fault_reset()                                  # cause still present: stays in fault
    for _ in range(30):
        step(can, drives, m)
    assert m.pstate[0] == C.PS_FAULT
    drives[0].fault_active = False
    m.fault_reset()
    for _ in range(10):
        step(can, drives, m)
    assert m.enabled and not m.flags & (C.F_DRIVE_FAULT | C.F_EMCY)
    assert 0x80 in list(drives[0].cw_seen[:drives[0].cw_seen_n])


def test_boot_timeout():
    can, drives, m = rig(boot_timeout_ms=50)
    can.nodes = [drives[0]]                          # drive 2 is not on the bus
    r, n = bring_up(can, drives, m)
    assert r == -1 and m.flags & C.F_BOOT_TIMEOUT and n < 60


def test_sdo_timeout():
    can, drives, m = rig(sdo_timeout_ms=20)
    r = 0
    n = 0
    while r == 0 and n < 200:
        r = m.start()
        if m.phase == C.PH_CONFIG:
            can.nodes = []                           # the drives fall silent
        step(can, drives, m)
        n += 1
    assert r == -1 and m.flags & C.F_SDO_TIMEOUT


# --- allocation ---------------------------------------------------------------------------------

def test_tick_allocation_free():
    can, drives, m = running()
    step(can, drives, m, 1000, -1000)
    res = bytearray(2)
    gc = None
    if IS_MICROPYTHON:
        import gc
        gc.collect()
        gc.disable()
        before = gc.mem_alloc()
    heap_lock()
    try:
        i = 0
        while i < 1000:
            if i == 100:
                drives[0].drop = 2
            if i == 200:
                can.bus_off = True
            if i == 205:
                can.bus_off = False
            if i == 300:
                drives[1].heartbeat_on = False
            if i == 600:
                drives[1].heartbeat_on = True
            drives[0].pos = (i * 1237) % 400000 - 200000
            drives[1].vel = -i * 50
            m.tick(i * 150 - 75000, 150000 - i * 300)
            drives[0].tick_ms()
            drives[1].tick_ms()
            if m.enabled:
                res[0] = 1
            if m.flags & C.F_HEARTBEAT_LOST:
                res[1] = 1
            i += 1
    finally:
        heap_unlock()
    if gc is not None:
        after = gc.mem_alloc()
        gc.enable()
        assert after == before, after - before
    assert res[0] and res[1]
    assert m.lost_tpdo[0] >= 2 and m.bus_off_events == 1


def test_power_state_table_equals_power_state_for_every_statusword():
    # the tick's lookup table (precomputed from the low 7 bits) against the FS §6 decoder
    from firmware.drivers import can_drive as C

    sw = 0
    while sw < 0x10000:
        assert C._PS_OF_LOW7[sw & 0x7F] == C.power_state(sw)
        sw += 1


def test_command_steady_state_shortcut_agrees_with_the_sequencer():
    # command() skips _controlword() only in "enable requested, Operation enabled, no fault
    # reset pending"; the sequencer must give Enable operation exactly there
    can, drives, m = rig()
    states = (C.PS_NOT_READY, C.PS_SWITCH_ON_DISABLED, C.PS_READY_TO_SWITCH_ON,
              C.PS_SWITCHED_ON, C.PS_OPERATION_ENABLED, C.PS_QUICK_STOP_ACTIVE,
              C.PS_FAULT_REACTION_ACTIVE, C.PS_FAULT, C.PS_UNKNOWN)
    for req in (0, 1):
        m.enable_req = req
        for ps in states:
            m.pstate[0] = ps
            m._fr[0] = 0
            cw = m._controlword(0)
            if req and ps == C.PS_OPERATION_ENABLED:
                assert cw == C.CW_ENABLE_OPERATION


def _round_half_away(num, den):
    # reference rounding, written independently of the driver: |num| / den rounded, sign kept
    q = (abs(num) * 2 + den) // (2 * den)
    return q if num >= 0 else -q


def _le32_hex(v):
    u = v & 0xFFFFFFFF
    return "%02X %02X %02X %02X" % (u & 0xFF, (u >> 8) & 0xFF, (u >> 16) & 0xFF, u >> 24)


def test_tpdo2_scaling_and_range_over_many_values():
    # position/velocity units -> mdeg = units * 360000 / 409600 (FS §5 scaling, rounded), and
    # any INTEGER32 beyond the driver's 31-bit-safe range flags F_RANGE and keeps the last
    # value; decoding never allocates (the top byte is checked before it is shifted)
    can, drives, m = running()
    values = [0, 1, -1, 123456, -2000, 204800, -204800, 409599, 0x3FFFFF, -0x400000,
              0x3FFFFFFF, -0x40000000, 0x40000000, -0x40000001, 0x7FFFFFFF, -0x80000000]
    s = 12345
    for i in range(300):
        s = (s * 1103515245 + 12345) & 0x7FFFFFFF
        values.append((s >> 3) - (1 << 27) >> (i % 12))
    lim = m._p_lim
    for v in values:
        for leg_node in (5, 6):
            leg = 0 if leg_node == 5 else 1
            m.leg_flags[leg] &= ~C.F_RANGE
            keep_p = m.pos_mdeg[leg]
            hexs = _le32_hex(v) + " " + _le32_hex(-v if -0x80000000 <= -v <= 0x7FFFFFFF else 0)
            can.inject(0x280 + leg_node, hexs)
            heap_lock()
            try:
                m.receive()
            finally:
                heap_unlock()
            if -lim <= v <= lim:
                assert m.pos_mdeg[leg] == _round_half_away(v * 360000, 409600), v
            else:
                assert m.leg_flags[leg] & C.F_RANGE, v
                assert m.pos_mdeg[leg] == keep_p, v


def test_tick_equals_receive_then_command():
    # tick() is receive() + command() in one kernel call (can_tick, docs/performance.md 10.13):
    # two masters, one ticked, one driven through the two halves, on the same scripted bus
    # (bring-up, torques at and beyond the limits, TPDO loss, heartbeat loss, an EMCY fault and
    # its reset, bus-off, send failures, a backlog of frames, a drive reboot, disable / enable)
    # must send the same frames and keep the same state, tick by tick.
    rigs = (rig(), rig())
    for can, drives, m in rigs:
        can.record = True

    def both(k, tl, tr):
        (ca, da, ma), (cb, db, mb) = rigs
        ma.tick(tl, tr)
        mb.receive()
        mb.command(tl, tr)
        for can, drives, m in rigs:
            drives[0].tick_ms()
            drives[1].tick_ms()
        assert ca.log == cb.log, k
        ca.log = []
        cb.log = []
        # every word but tick()'s own inputs and results (S_RUN, S_HBT, S_T0/1, S_POSTF, S_BL)
        # and S_ENREQ (enable_req, copied in by both before each use; command() skips the copy
        # in a phase that sends nothing)
        keep = [i for i in range(C.S_RUN) if i != C.S_ENREQ] + [C.S_SYNC, C.S_STEP]
        assert [ma._st[i] for i in keep] == [mb._st[i] for i in keep], k
        assert ma._st[C.S_STEP] == 0, k
        for name in ("flags", "flags_seen", "enabled", "rx_frames", "rx_backlog", "sync_count",
                     "send_errors", "bus_off_events", "hb_sent", "_mflags", "phase"):
            assert getattr(ma, name) == getattr(mb, name), (k, name)
        assert list(ma.nmt) == list(mb.nmt) and list(ma.emcy_code) == list(mb.emcy_code), k

    events = {
        400: lambda c, d, m: setattr(d[0], "drop", 3),
        450: lambda c, d, m: setattr(d[1], "heartbeat_on", False),
        700: lambda c, d, m: setattr(d[1], "heartbeat_on", True),
        800: lambda c, d, m: d[0].emcy(0x2310, 0x03),
        830: lambda c, d, m: m.fault_reset(),
        870: lambda c, d, m: setattr(d[0], "fault_active", False),
        871: lambda c, d, m: m.fault_reset(),
        900: lambda c, d, m: setattr(c, "bus_off", True),
        903: lambda c, d, m: setattr(c, "bus_off", False),
        950: lambda c, d, m: setattr(c, "fail_send", True),
        952: lambda c, d, m: setattr(c, "fail_send", False),
        1000: lambda c, d, m: [c.deliver(0x700 + 9, b"\x05", 1) for _ in range(20)],
        1050: lambda c, d, m: d[1]._boot(),
        1100: lambda c, d, m: m.restart(),
        1200: lambda c, d, m: m.disable(),
        1300: lambda c, d, m: m.enable(),
    }
    seen_enabled = 0
    for k in range(1500):
        if k in events:
            for can, drives, m in rigs:
                events[k](can, drives, m)
        for can, drives, m in rigs:
            if k < 1500 and m.phase != C.PH_RUNNING and m.phase != C.PH_FAILED:
                m.start()
            elif m.phase == C.PH_RUNNING and not m.enable_req and not (1200 <= k < 1300):
                m.enable()
        t = ((k * 37) % 4001 - 2000) * 40       # +-80 N·m: beyond the limits too
        both(k, t, -t)
        seen_enabled += rigs[0][2].enabled
    m = rigs[0][2]
    assert seen_enabled > 800 and m.bus_off_events == 1 and m.send_errors >= 3
    assert m.lost_tpdo[0] >= 3 and m.hb_lost_events[1] == 1 and m.rx_backlog >= 1
    assert m.enabled and m.phase == C.PH_RUNNING        # up again after the restart
