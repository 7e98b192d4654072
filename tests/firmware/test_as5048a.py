# AS5048A driver against the byte-level stub and the fact sheet's worked frames
# (shared/reference/as5048a.md §10).  Runs under CPython, MicroPython unix and WebAssembly.
from firmware.compat import heap_lock, heap_unlock
from firmware.drivers import as5048a as A
from hil_bench.stand_ins.chips.fakebus import FakePin, FakeSPI
from hil_bench.stand_ins.chips.stub_as5048a import StubAS5048A, LINE_HIGH, LINE_LOW, LINE_OK


def make(angle=1000, diag_period=A.DIAG_PERIOD):
    bus = FakeSPI()
    cs = FakePin(1)
    stub = bus.attach(cs, StubAS5048A(angle))
    enc = A.AS5048A(bus, cs, diag_period)
    return bus, cs, stub, enc


def frame(bus, cs, word):
    """One raw 16-bit frame on the fake bus; returns the MISO word."""
    tx = bytearray(2)
    rx = bytearray(2)
    tx[0] = word >> 8
    tx[1] = word & 0xFF
    cs.value(0)
    bus.write_readinto(tx, rx)
    cs.value(1)
    return (rx[0] << 8) | rx[1]


# --- fact sheet §10 tables, verbatim ---------------------------------------------------------

def test_command_words_match_fact_sheet():
    assert A.command(0x0000, 0) == 0x0000            # NOP
    assert A.command(0x0001, 1) == 0x4001            # read Clear Error Flag
    assert A.command(0x0003, 1) == 0xC003
    assert A.command(0x0016, 1) == 0x4016
    assert A.command(0x0017, 1) == 0xC017
    assert A.command(0x3FFD, 1) == 0x7FFD
    assert A.command(0x3FFE, 1) == 0x7FFE
    assert A.command(0x3FFF, 1) == 0xFFFF
    assert A.command(0x0016, 0) == 0x8016
    assert A.command(0x0017, 0) == 0x0017
    assert A.command(0x0003, 0) == 0x0003
    assert A.CMD_READ_ANGLE == 0xFFFF
    assert A.CMD_READ_DIAG == 0x7FFD
    assert A.CMD_READ_MAGNITUDE == 0x7FFE
    assert A.CMD_READ_ERROR == 0x4001
    assert A.CMD_NOP == 0x0000


def test_response_parity_examples():
    for w in (0xA000, 0x9234, 0x5234, 0x3FFF, 0x0000, 0x0180, 0x8580, 0x8004, 0x8007):
        assert A.parity_ok(w), w
    assert not A.parity_ok(0x1234)  # 0x1234 with PAR cleared: reject


def test_angle_mdeg_examples():
    # the count is set through its state word (.count is read-only, as5048a.S_*)
    _, _, _, enc = make()
    enc._s[A.S_COUNT] = 0x1234
    assert enc.angle_mdeg() == 102393           # 102.393 deg
    enc._s[A.S_COUNT] = 0x3FFF
    assert enc.angle_mdeg() == -22              # 359.978 deg = -0.022 deg
    enc._s[A.S_COUNT] = 0x2000
    assert enc.angle_mdeg() == -180000          # 180.000 deg, wrapped to [-180000, 180000)
    enc.set_zero(0x1234)
    enc._s[A.S_COUNT] = 0x1234
    assert enc.angle_mdeg() == 0
    enc._s[A.S_COUNT] = 0x1234 + 16
    assert enc.angle_mdeg() == 352              # 16 counts = 0.3515625 deg
    enc.set_zero(0x1234, -1)
    assert enc.angle_mdeg() == -352
    # float reference over the whole circle (rounded to the nearest mdeg)
    enc.set_zero(100)
    c = 0
    while c < 16384:
        enc._s[A.S_COUNT] = c
        d = (c - 100) % 16384
        if d >= 8192:
            d -= 16384
        ref = d * 360000.0 / 16384
        assert abs(enc.angle_mdeg() - ref) <= 0.5, c
        c += 37


# --- the stub itself against the §10 sequences --------------------------------------------------

def test_stub_clear_error_sequence():
    bus, cs, stub, _ = make()
    stub.err = 4  # a parity error happened earlier
    assert frame(bus, cs, 0x4001) & 0x4000           # any word with EF pending
    assert frame(bus, cs, 0x0000) == 0x8004          # error bits: parity error only
    assert frame(bus, cs, 0xFFFF) == 0x0000          # NOP answer, EF now 0
    stub.err = 7
    frame(bus, cs, 0x4001)
    assert frame(bus, cs, 0x0000) == 0x8007


def test_stub_set_zero_sequence():
    bus, cs, stub, _ = make()
    frame(bus, cs, 0x8016)
    frame(bus, cs, 0x00AA)
    assert frame(bus, cs, 0x0017) == 0x00AA
    frame(bus, cs, 0x003C)
    assert frame(bus, cs, 0x0000) == 0x003C
    assert (stub.zero_hi << 6) | stub.zero_lo == 0x2ABC


def test_stub_angle_words():
    bus, cs, stub, _ = make(0x1234)
    frame(bus, cs, 0xFFFF)
    assert frame(bus, cs, 0xFFFF) == 0x9234
    stub.angle = 0x2000
    frame(bus, cs, 0xFFFF)
    assert frame(bus, cs, 0x0000) == 0xA000
    stub.err = 1
    stub.angle = 0x1234
    frame(bus, cs, 0xFFFF)
    assert frame(bus, cs, 0x0000) == 0x5234


# --- driver behaviour ----------------------------------------------------------------------

def test_first_read_primes_and_diagnoses():
    bus, cs, stub, enc = make(1000)
    assert enc.read() == 1000
    assert bus.transfers == 3                   # prime + DIAG + angle (answer is the DIAG word)
    assert stub.last_mosi(3) == 0xFFFF
    assert stub.last_mosi(2) == 0x7FFD
    assert stub.last_mosi(1) == 0xFFFF
    assert enc.diag == 0x0180 and enc.agc == 0x80
    assert enc.flags == 0 and enc.age == 0


def test_one_pipelined_frame_per_tick():
    bus, cs, stub, enc = make(1000, 0)
    assert enc.diagnose() == 0x0180
    assert enc.read() == 1000
    n = bus.transfers
    assert enc.read() == 1000
    assert bus.transfers == n + 1               # one frame per call once primed
    stub.angle = 2000
    assert enc.read() == 1000                   # answer was latched by the previous frame
    assert enc.read() == 2000
    assert enc.count == 2000


def test_no_angle_before_diagnostics():
    _, _, _, enc = make(1000, 0)
    assert enc.read() == -1                     # OCF never checked: validity unknown
    assert enc.flags & A.F_NO_DIAG
    enc.diagnose()
    assert enc.read() == 1000
    assert not enc.flags & A.F_NO_DIAG


def test_periodic_diag_interleave():
    bus, cs, stub, enc = make(500, 10)
    for _ in range(25):
        assert enc.read() == 500
    assert bus.transfers == 1 + 25 + 3          # prime + 25 angles + 3 DIAG reads


def test_parity_error_counted_and_recovered():
    bus, cs, stub, enc = make(1234, 0)
    enc.diagnose()
    enc.read()
    stub.flip_next = 0x0001
    n = bus.transfers
    assert enc.read() == 1234                   # retried within the call
    assert bus.transfers == n + 2
    assert enc.parity_errors == 1
    assert enc.flags & A.F_PARITY
    assert enc.read() == 1234
    assert not enc.flags & A.F_PARITY


def test_error_flag_read_and_cleared():
    bus, cs, stub, enc = make(4321, 0)
    enc.diagnose()
    enc.read()
    stub.err = 4
    assert enc.read() == 4321
    assert stub.last_mosi(3) == 0x4001          # read the error register...
    assert stub.last_mosi(2) == 0xFFFF          # ...its answer arrives here
    assert stub.last_mosi(1) == 0xFFFF          # fresh angle
    assert enc.ef_events == 1 and enc.last_error == 4 and enc.mosi_parity_errors == 1
    assert enc.flags & A.F_ERROR_FLAG
    assert stub.err == 0
    assert enc.read() == 4321 and enc.flags == 0


def test_device_side_parity_error():
    bus, cs, stub, enc = make(77, 0)
    enc.diagnose()
    enc.read()
    stub.mosi_flip_next = 0x0100                # our command arrives with bad parity
    enc.read()                                  # command ignored: answer still fine
    assert enc.read() == 77                     # EF seen, error register read, recovered
    assert enc.mosi_parity_errors == 1 and enc.ef_events == 1


def test_framing_error_reported():
    bus, cs, stub, enc = make(88, 0)
    enc.diagnose()
    enc.read()
    stub.err = 1
    assert enc.read() == 88
    assert enc.framing_errors == 1


def test_miso_stuck_high():
    bus, cs, stub, enc = make(99)
    enc.read()
    stub.line = LINE_HIGH
    for i in range(A.STALE_AFTER + 1):
        assert enc.read() == -1
    assert enc.flags & A.F_LINE and enc.flags & A.F_STALE
    assert enc.line_faults == A.STALE_AFTER + 1
    assert enc.count == 99 and enc.age == A.STALE_AFTER + 1
    stub.line = LINE_OK
    assert enc.read() == 99
    assert enc.flags & (A.F_LINE | A.F_STALE) == 0


def test_miso_stuck_low():
    bus, cs, stub, enc = make(99)
    enc.read()
    stub.line = LINE_LOW
    assert enc.read() == -1                     # "angle 0" confirmed by a DIAG read
    assert enc.flags & A.F_DIAG_OCF
    stub.line = LINE_OK
    ok = 0
    for _ in range(A.DIAG_PERIOD + 1):
        if enc.read() == 99:
            ok = 1
            break
    assert ok                                   # recovers at the next periodic DIAG read


def test_diagnostic_flags():
    _, _, stub, enc = make(10, 0)
    stub.diag = 0x0580                          # AGC 0x80, OCF, Comp Low (FS §10: 0x8580)
    assert enc.diagnose() == 0x0580
    assert enc.flags & A.F_DIAG_MAGNET_HIGH
    assert enc.read() == 10                     # warning only
    stub.diag = 0x09FF                          # Comp High, AGC 255
    enc.diagnose()
    assert enc.flags & A.F_DIAG_MAGNET_LOW and not enc.flags & A.F_DIAG_MAGNET_HIGH
    assert enc.agc == 255
    stub.diag = 0x0380                          # COF: angle invalid
    enc.diagnose()
    assert enc.flags & A.F_DIAG_COF
    assert enc.read() == -1
    assert enc.diag_faults == 1
    stub.diag = 0x0080                          # OCF = 0
    enc.diagnose()
    assert enc.flags & A.F_DIAG_OCF and not enc.flags & A.F_DIAG_COF
    stub.diag = 0x0180
    enc.diagnose()
    assert enc.flags & 0x1F00 == 0
    assert enc.read() == 10
    assert enc.magnitude == stub.magnitude


def test_frozen_value_flagged():
    _, _, stub, enc = make(321, 0)
    enc.diagnose()
    for _ in range(A.FROZEN_AFTER + 2):
        enc.read()
    assert enc.flags & A.F_FROZEN and enc.frozen_events == 1
    stub.angle = 322
    enc.read()
    enc.read()
    assert not enc.flags & A.F_FROZEN


def test_busy_skip():
    _, _, _, enc = make(5)
    enc.read()
    enc._s[A.S_BUSY] = 1
    assert enc.read() == -1 and enc.flags & A.F_BUSY and enc.busy_skips == 1
    enc._s[A.S_BUSY] = 0
    assert enc.read() == 5


def test_read_allocation_free():
    bus, cs, stub, enc = make(1000, 7)
    enc.read()
    res = bytearray(8)
    heap_lock()
    try:
        i = 0
        while i < 300:
            stub.angle = (i * 97) & 0x3FFF
            if i == 50:
                stub.flip_next = 0x0010
            if i == 60:
                stub.err = 4
            if i == 70:
                stub.line = LINE_HIGH
            if i == 75:
                stub.line = LINE_LOW
            if i == 80:
                stub.line = LINE_OK
            r = enc.read()
            m = enc.angle_mdeg()
            if r >= 0 and m == m:
                res[0] = 1
            i += 1
    finally:
        heap_unlock()
    assert res[0] == 1
    assert enc.parity_errors >= 1 and enc.ef_events >= 1 and enc.line_faults >= 1


def test_mdeg_attribute_follows_reads_and_zero():
    # the tick reads .mdeg (kept by read() and set_zero()); it must always equal angle_mdeg()
    bus, cs, dev, enc = make(angle=0)
    assert enc.mdeg == 0 and enc.angle_mdeg() == 0
    zeros = ((0, 1), (0x1234, 1), (0x1234, -1), (16383, -1), (8192, 1))
    for i in range(60):
        dev.angle = (i * 977) & 0x3FFF
        enc.read()
        if i % 12 == 0:
            z, sg = zeros[(i // 12) % len(zeros)]
            enc.set_zero(z, sg)
        assert enc.mdeg == enc.angle_mdeg(), (i, enc.count)



def test_mdeg_written_out_equals_counts_to_mdeg_everywhere():
    # _update_mdeg() inlines fixed.counts_to_mdeg: compare on every count for two zeros and
    # both signs, and on a sparse grid for other zeros (includes the +-180 deg wrap)
    bus, cs, stub, enc = make()
    for z, sg, stepc in ((0, 1, 1), (0x1234, -1, 1), (8192, 1, 5), (16383, -1, 5), (1, 1, 7)):
        enc._s[A.S_ZERO] = z
        enc._s[A.S_SIGN] = sg
        c = 0
        while c < 16384:
            enc._s[A.S_COUNT] = c
            enc._update_mdeg()
            assert enc.mdeg == enc.angle_mdeg(), (z, sg, c)
            c += stepc
    enc._s[A.S_COUNT] = -1
    enc._update_mdeg()
    assert enc.mdeg == 0
