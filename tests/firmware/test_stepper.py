# TMC5130A knee-lock driver against the byte-level stub and the fact sheet's worked datagrams
# (shared/reference/tmc5130.md §2, §3, §9, §10).  Runs under CPython, MicroPython unix and
# WebAssembly.  Timing of a real lock against the ramp-integrating twin: tests/host/.
from firmware.compat import heap_lock, heap_unlock, HAVE_VIPER
from firmware import kernels as K
try:
    from tests.firmware import stp_cases as C
except ImportError:      # the emulated boards import the case modules from their own folder
    import stp_cases as C
from firmware.drivers import stepper as S
from hil_bench.stand_ins.chips.fakebus import FakePin, FakeSPI
from hil_bench.stand_ins.chips.stub_tmc5130 import StubTMC5130


def make(**kw):
    bus = FakeSPI()
    cs = FakePin(1)
    stub = bus.attach(cs, StubTMC5130())
    drv = S.TMC5130(bus, cs, **kw)
    return stub, drv


def hexes(pairs):
    return ["".join("%02X" % b for b in mosi) for mosi, miso in pairs]


def ready():
    stub, drv = make()
    assert drv.init(True)          # tang known to be at the unlock position: no homing
    stub.record = True
    stub.log = []
    return stub, drv


def home(stub, drv, n=3):
    """Let a homing move (already commanded) meet the end stop after n polls."""
    reach = stub.reach_after
    stub.reach_after = -1
    stub.countdown = -1                       # the homing target (past the stop) is never reached
    for _ in range(n):
        drv.poll()
    stub.set_reg(S.RAMP_STAT, S.RS_EVENT_STOP_SG | S.RS_VZERO)   # sg_stop at the end stop
    stub.reach_after = reach
    k = 0
    while drv._home_phase != 0 and k < 10:
        drv.poll()
        k += 1
    assert drv.homed


# --- FS §9 unit table, verbatim --------------------------------------------------------------

def test_unit_table_fact_sheet():
    # "VMAX for 1 rev/s (200 x 256)" and "AMAX for 1 rev/s^2" at three clocks
    assert S.velocity_reg(51200, 12000000) == 71583
    assert S.accel_reg(51200, 12000000) == 782
    assert S.velocity_reg(51200, 13200000) == 65075
    assert S.accel_reg(51200, 13200000) == 646
    assert S.velocity_reg(51200, 16000000) == 53687
    assert S.accel_reg(51200, 16000000) == 440


def test_default_ramp_respects_fs8_rules():
    vs, a1, v1, amax, vmax, dmax, d1, vstop = S.ramp_registers(S.DEFAULT_PROFILE, 12000000)
    assert vstop >= vs and vstop >= 10 and d1 != 0
    assert 0 < v1 < vmax < (1 << 23) - 512
    for a in (a1, amax, dmax, d1):
        assert 0 < a < 65536


def test_bad_profile_rejected():
    bad = (2000, 1000000, 0, 1000000, 51200, 1000000, 1000000, 1000)   # VSTOP < VSTART
    try:
        S.ramp_registers(bad, 12000000)
        assert False, "accepted VSTOP < VSTART"
    except ValueError:
        pass


# --- FS §2 datagrams and pipelining, verbatim -------------------------------------------------

def test_fs2_pipelined_read_and_write_example():
    stub, drv = make()
    stub.record = True
    stub.set_reg(S.XACTUAL, 123456)
    assert drv.read_reg(S.XACTUAL) == 123456
    drv.write_reg(S.VMAX, 200000)
    drv.write_reg(S.RAMPMODE, 0)
    assert hexes(stub.log) == ["2100000000", "2100000000", "A700030D40", "A000000000"]
    # replies: 2nd read carries XACTUAL, the VMAX write carries XACTUAL again (the previous
    # datagram was that read), the RAMPMODE write carries the VMAX just written: "SS 00 03 0D 40"
    assert stub.log[1][1][1:] == b"\x00\x01\xe2\x40"
    assert stub.log[2][1][1:] == b"\x00\x01\xe2\x40"
    assert stub.log[3][1][1:] == b"\x00\x03\x0d\x40"


def test_fs10_bringup_datagrams():
    stub, drv = make()
    stub.record = True
    seq = ((S.CHOPCONF, 0x000100C3, "EC000100C3"), (S.IHOLD_IRUN, 0x00061F0A, "9000061F0A"),
           (S.TPOWERDOWN, 10, "910000000A"), (S.GCONF, 4, "8000000004"),
           (0x13, 500, "93000001F4"), (0x70, 0x000401C8, "F0000401C8"),
           (S.A1, 1000, "A4000003E8"), (S.V1, 50000, "A50000C350"), (S.AMAX, 500, "A6000001F4"),
           (S.VMAX, 200000, "A700030D40"), (S.DMAX, 700, "A8000002BC"),
           (S.D1, 1400, "AA00000578"), (S.VSTOP, 10, "AB0000000A"), (S.RAMPMODE, 0, "A000000000"),
           (S.XTARGET, -51200, "ADFFFF3800"))
    for addr, value, want in seq:
        drv.write_reg(addr, value)
    assert hexes(stub.log) == [w for a, v, w in seq]


def test_init_sequence():
    stub, drv = make()
    stub.record = True
    assert drv.init()
    sent = hexes(stub.log)
    # FS §10: GSTAT read first (clears reset_flag), then the driver setup
    assert sent[0] == "0100000000" and sent[1] == "0100000000"
    for want in ("EC000100C3", "9000061F0A", "910000000A", "8000000000", "B400000400",
                 "A000000000", "A100000000", "AD00000000"):
        assert want in sent, want
    rg = drv.ramp
    for addr, value in ((S.VSTART, rg[0]), (S.A1, rg[1]), (S.V1, rg[2]), (S.AMAX, rg[3]),
                        (S.VMAX, rg[4]), (S.DMAX, rg[5]), (S.D1, rg[6]), (S.VSTOP, rg[7])):
        assert stub.reg(addr) == value
    # ramp before RAMPMODE, XACTUAL reset before XTARGET (no motion on entering positioning)
    assert sent.index("A000000000") > sent.index("AB%08X" % rg[7])
    assert sent.index("A100000000") < sent.index("AD00000000")
    assert drv.version == 0x11
    assert drv.flags == 0
    # tang position unknown after power-up: init() starts homing, ending at the unlock position
    # homing target: past the stop (-800) by the whole span (7200) + 800 = -8800
    assert sent[-1] == "ADFFFFDDA0"
    assert drv.lock_state == S.UNLOCKING and not drv.homed


def test_init_homes_against_end_stop_then_moves():
    stub, drv = make()
    stub.record = True
    assert drv.init()
    stub.log = []
    home(stub, drv)
    sent = hexes(stub.log)
    # re-reference at the stop, aim at the unlock position, then release the sg stop event
    i = sent.index("A1FFFFFCE0")                          # XACTUAL = -800
    assert sent[i + 1] == "AD00000000" and sent[i + 2] == "B500000040"
    assert drv.homings == 1 and not drv.flags & S.F_STALL
    for _ in range(6):
        drv.poll()
    assert drv.lock_state == S.UNLOCKED
    stub.log = []
    drv.lock()
    assert hexes(stub.log) == ["AD00001900"]              # homed: straight go-to
    for _ in range(6):
        drv.poll()
    assert drv.lock_state == S.LOCKED


def test_homing_without_stop_fails():
    stub, drv = make()
    stub.reach_after = 5
    assert drv.init()
    for _ in range(10):
        drv.poll()
    assert drv.lock_state == S.LOCK_FAULT and drv.flags & S.F_HOME_FAILED


def test_init_fails_without_chip():
    stub, drv = make()
    stub.stuck = 0xFF
    assert not drv.init()
    assert drv.flags & S.F_INIT_FAILED and drv.lock_state == S.LOCK_FAULT


# --- FS §3 SPI_STATUS -------------------------------------------------------------------------

def test_status_byte_example_0x68():
    stub, drv = ready()
    stub.status = 0x68                 # standstill + position_reached + stop_l (FS §3 example)
    drv.poll()
    assert drv.status == 0x68
    assert drv.status & S.ST_STANDSTILL and drv.status & S.ST_POSITION_REACHED
    assert drv.status & S.ST_STOP_L and not drv.status & S.ST_STOP_R
    assert drv.flags == 0


def test_reset_flag_and_driver_error():
    stub, drv = ready()
    stub.status = 0x09                 # reset_flag + standstill
    drv.poll()
    assert drv.flags & S.F_RESET and drv.lock_state == S.LOCK_FAULT
    stub.status = 0x0A                 # driver_error
    drv.poll()
    assert drv.flags & S.F_DRIVER_ERROR and not drv.flags & S.F_RESET
    stub.status = 0x28
    drv.poll()
    assert drv.flags & (S.F_DRIVER_ERROR | S.F_RESET) == 0
    assert drv.flags_seen & S.F_RESET and drv.flags_seen & S.F_DRIVER_ERROR


# --- poll(): one datagram, RAMP_STAT / DRV_STATUS alternating ---------------------------------

def test_poll_alternates_and_decodes_pipelined_replies():
    stub, drv = ready()
    stub.set_reg(S.DRV_STATUS, 0x80000000 | (10 << 16) | 0x0123)
    for _ in range(4):
        drv.poll()
    assert hexes(stub.log) == ["3500000000", "6F00000000", "3500000000", "6F00000000"]
    assert drv.transfers >= 4 and stub.datagrams == drv.transfers
    assert drv.sg_result == 0x123 and drv.cs_actual == 10 and drv.drv_hi == 0x80
    assert drv.ramp_stat & S.RS_POSITION_REACHED


def test_lock_unlock_go_to_datagrams():
    stub, drv = ready()
    stub.reach_after = 6
    drv.lock()
    assert hexes(stub.log) == ["AD00001900"]           # XTARGET = 6400
    assert drv.lock_state == S.LOCKING
    drv.lock()                                           # already locking: no datagram
    assert len(stub.log) == 1
    n = 0
    while drv.lock_state == S.LOCKING and n < 50:
        drv.poll()
        n += 1
    assert drv.lock_state == S.LOCKED and n == 6
    assert drv.last_move_ms == 6
    drv.unlock()
    assert hexes(stub.log)[-1] == "AD00000000"
    while drv.lock_state == S.UNLOCKING and n < 100:
        drv.poll()
        n += 1
    assert drv.lock_state == S.UNLOCKED


def test_negative_tang_positions():
    stub, drv = make(lock_pos=-6400, unlock_pos=-100)
    assert drv.init(True)
    stub.record = True
    drv.lock()
    assert hexes(stub.log) == ["ADFFFFE700"]


def test_stale_position_reached_ignored():
    # a chip that never drops position_reached (e.g. a stale status right after the go-to)
    stub, drv = ready()
    stub.reach_after = 0
    drv.lock()
    stub.status |= 0x20
    drv.poll()
    assert drv.lock_state == S.LOCKING                  # settle window: not trusted yet
    drv.poll()
    drv.poll()
    assert drv.lock_state == S.LOCKED


def test_lock_timeout_and_retry():
    stub, drv = make(timeout_ms=50)
    assert drv.init(True)
    stub.reach_after = -1
    drv.lock()
    n = 0
    while drv.lock_state == S.LOCKING and n < 200:
        drv.poll()
        n += 1
    assert drv.lock_state == S.LOCK_FAULT and n == 51
    assert drv.flags & S.F_LOCK_TIMEOUT and drv.timeouts == 1 and drv.lock_faults == 1
    stub.reach_after = 4
    drv.lock()
    assert drv.lock_state == S.LOCKING and not drv.flags & S.F_LOCK_TIMEOUT
    assert not drv.homed                                 # a fault forgets the reference
    home(stub, drv)
    for _ in range(10):
        drv.poll()
    assert drv.lock_state == S.LOCKED
    assert drv.flags_seen & S.F_LOCK_TIMEOUT


# --- DRV_STATUS faults (FS §6) ----------------------------------------------------------------

def drv_fault(bits, moving):
    stub, drv = ready()
    stub.reach_after = -1
    if moving:
        drv.lock()
    stub.set_reg(S.DRV_STATUS, (bits << 24) | (31 << 16) | 200)
    for _ in range(3):      # a DRV_STATUS answer arrives within 3 polls (pipelined, alternating)
        drv.poll()
    return stub, drv


def test_overtemperature_shutdown_faults_lock():
    stub, drv = drv_fault(S.DS_OT | S.DS_OTPW, False)
    assert drv.flags & S.F_OT and drv.flags & S.F_OTPW
    assert drv.lock_state == S.LOCK_FAULT


def test_overtemperature_warning_only_flags():
    stub, drv = drv_fault(S.DS_OTPW, True)
    assert drv.flags & S.F_OTPW and not drv.flags & S.F_OT
    assert drv.lock_state == S.LOCKING
    stub.set_reg(S.DRV_STATUS, (31 << 16) | 200)
    for _ in range(3):
        drv.poll()
    assert not drv.flags & S.F_OTPW and drv.flags_seen & S.F_OTPW


def test_short_to_ground():
    for bit, flag in ((S.DS_S2GA, S.F_S2GA), (S.DS_S2GB, S.F_S2GB)):
        stub, drv = drv_fault(bit, True)
        assert drv.flags & flag and drv.lock_state == S.LOCK_FAULT


def test_open_load_informative():
    stub, drv = drv_fault(S.DS_OLA | S.DS_OLB, True)
    assert drv.flags & S.F_OPEN_LOAD and drv.lock_state == S.LOCKING


def test_stallguard_while_moving():
    stub, drv = drv_fault(S.DS_STALLGUARD, True)
    assert drv.flags & S.F_STALL and drv.lock_state == S.LOCK_FAULT and drv.stalls == 1


def test_stallguard_at_standstill_ignored():
    stub, drv = drv_fault(S.DS_STALLGUARD | S.DS_STST, False)
    assert not drv.flags & S.F_STALL and drv.lock_state == S.UNLOCKED


def test_sg_stop_event_and_release():
    stub, drv = ready()
    stub.reach_after = -1
    drv.lock()
    stub.set_reg(S.RAMP_STAT, S.RS_EVENT_STOP_SG | S.RS_VZERO)
    drv.poll()              # reads RAMP_STAT
    drv.poll()              # its reply arrives
    assert drv.flags & S.F_STALL and drv.lock_state == S.LOCK_FAULT
    stub.log = []
    stub.reach_after = 3
    drv.lock()
    # the stop event is released (write 1 to clear) before the homing go-to (-8800)
    assert hexes(stub.log) == ["B500000040", "ADFFFFDDA0"]
    home(stub, drv)
    for _ in range(6):
        drv.poll()
    assert drv.lock_state == S.LOCKED and not drv.flags & S.F_STALL


# --- no response ------------------------------------------------------------------------------

def test_miso_stuck_high():
    stub, drv = ready()
    stub.stuck = 0xFF
    drv.poll()
    drv.poll()
    assert drv.flags & S.F_NO_RESPONSE and drv.lock_state == S.LOCK_FAULT
    assert drv.bad_replies == 2
    stub.stuck = None
    drv.poll()
    assert not drv.flags & S.F_NO_RESPONSE
    drv.lock()
    home(stub, drv)
    for _ in range(6):
        drv.poll()
    assert drv.lock_state == S.LOCKED


def test_miso_stuck_low():
    stub, drv = ready()
    stub.stuck = 0x00
    for _ in range(5):          # all-zero DRV_STATUS replies are impossible: every other reply
        drv.poll()
    assert drv.flags & S.F_NO_RESPONSE and drv.lock_state == S.LOCK_FAULT
    stub.stuck = None
    drv.poll()
    drv.poll()
    assert not drv.flags & S.F_NO_RESPONSE


# --- bus cost and allocation ------------------------------------------------------------------

def test_bus_cost_one_datagram_per_call():
    stub, drv = ready()
    stub.reach_after = 5
    t0 = drv.transfers
    drv.poll()
    assert drv.transfers - t0 == 1
    drv.lock()
    assert drv.transfers - t0 == 2
    drv.poll()
    assert drv.transfers - t0 == 3


def test_poll_lock_unlock_allocation_free():
    stub, drv = ready()
    stub.record = False
    stub.reach_after = 20
    drv.poll()
    res = bytearray(4)
    heap_lock()
    try:
        i = 0
        while i < 600:
            if i % 100 == 0:
                drv.lock()
            elif i % 100 == 50:
                drv.unlock()
            if i == 300:
                stub.stuck = 0xFF
            if i == 310:
                stub.stuck = None
            if i == 400:
                stub.status |= 0x02
            if i == 405:
                stub.status &= ~0x02
            s = drv.poll()
            if s == S.LOCKED:
                res[0] = 1
            if s == S.UNLOCKED:
                res[1] = 1
            if s == S.LOCK_FAULT:
                res[2] = 1
            i += 1
    finally:
        heap_unlock()
    assert res[0] and res[1] and res[2]


def test_homing_allocation_free():
    stub, drv = make()
    assert drv.init()                   # homing starts (phase 1)
    stub.reach_after = 4
    stub.countdown = -1
    drv.poll()
    r = stub.regs
    i_rs = S.RAMP_STAT * 4 + 3
    heap_lock()
    try:
        k = 0
        while k < 40:
            if k == 5:
                r[i_rs] |= S.RS_EVENT_STOP_SG     # the end stop
            drv.poll()
            k += 1
    finally:
        heap_unlock()
    assert drv.homed and drv.homings == 1 and drv.lock_state == S.UNLOCKED


_STATE = ("lock_state", "flags", "flags_seen", "status", "ramp_stat", "drv_hi", "cs_actual",
          "sg_result", "_bad_run", "bad_replies", "stalls", "timeouts", "lock_faults", "homed",
          "_home_phase", "move_ms", "last_move_ms", "transfers", "_pending", "_next_read",
          "homings")


def test_quiet_reply_shortcut_changes_nothing():
    # the quiet-reply shortcut of poll() against a driver that decodes every reply (its
    # shortcut flags forgotten before each poll), over a long pseudo-random mix of replies and
    # commands
    a = S.TMC5130(C.ScriptedSpi(99), C.Pin())
    b = S.TMC5130(C.ScriptedSpi(99), C.Pin())

    def forget(d):
        d._s[S._NAMES.index("_qf_rs")] = -1    # the twin decodes every reply
        d._s[S._NAMES.index("_qf_ds")] = -1

    bad, hits = C.run(a, b, 20000, forget, names=_STATE)
    assert hits > 2000, hits                        # the shortcut was taken often


def test_poll_kernel_equals_twin():
    # stepper.stp_poll (the viper kernel where the runtime has one) against poll_plain on the
    # same script: every state word, the quiet replies and the bus traffic
    assert (S.stp_poll is K.stp_poll) == HAVE_VIPER
    n, bad, hits = C.compare(20000, 7)
    assert bad == 0 and hits > 2000, (bad, hits)
