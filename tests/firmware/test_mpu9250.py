# MPU-9250 DMP driver against the byte-level stub and the fact sheet's worked numbers
# (shared/reference/mpu9250_dmp.md §3-§8).  Runs under CPython, MicroPython unix and WebAssembly.
import math
import struct

from firmware.compat import heap_lock, heap_unlock
from firmware.drivers import mpu9250 as M
from hil_bench.stand_ins.chips.fakebus import FakePin, FakeSPI
from hil_bench.stand_ins.chips.stub_mpu9250 import StubMPU9250

# FS §5 worked 28-byte packet: trunk pitched +20 deg, chip axes = body axes.
WORKED = bytes([0x3f, 0x07, 0x17, 0x19, 0, 0, 0, 0, 0x0b, 0x1d, 0x0d, 0x3f, 0, 0, 0, 0,
                0xea, 0x1c, 0x00, 0x00, 0x3c, 0x24, 0x00, 0x00, 0x00, 0xa4, 0x00, 0x00])


def stand_in_image(n=M.DMP_IMAGE_SIZE, seed=12345):
    """Deterministic pseudo-random bytes of the documented size (the real image is not ours)."""
    img = bytearray(n)
    s = seed
    for i in range(n):
        s = (s * 1103515245 + 12345) & 0x7FFFFFFF
        img[i] = (s >> 16) & 0xFF
    return bytes(img)


IMAGE = stand_in_image()


def make(mount=M.MOUNT_ALIGNED, init=True):
    bus = FakeSPI()
    cs = FakePin(1)
    stub = bus.attach(cs, StubMPU9250())
    delays = []
    imu = M.MPU9250(bus, cs, mount, delays.append)
    if init:
        assert imu.init(IMAGE) == M.E_OK
    return bus, stub, imu, delays


def quat_packet(w, x, y, z):
    """28-byte packet with a float quaternion in Q30 (accel/gyro zero)."""
    p = bytearray(28)
    for i, c in enumerate((w, x, y, z)):
        v = int(round(c * (1 << 30)))
        if v > 0x7FFFFFFF:
            v = 0x7FFFFFFF
        struct.pack_into(">i", p, 4 * i, v)
    return p


def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def axis_quat(axis, deg):
    h = math.radians(deg) / 2
    q = [math.cos(h), 0.0, 0.0, 0.0]
    q[1 + axis] = math.sin(h)
    return tuple(q)


# --- init / upload -------------------------------------------------------------------------

def test_init_uploads_and_starts_dmp():
    bus, stub, imu, delays = make()
    assert stub.h_resets == 1 and 100 in delays and M.FIFO_RESET_MS in delays
    assert bytes(stub.mem[:0x216]) == IMAGE[:0x216]       # the rate key overwrites 0x216..7
    assert bytes(stub.mem[0x218:M.DMP_IMAGE_SIZE]) == IMAGE[0x218:]
    assert stub.mem[0x216] == 0 and stub.mem[0x217] == 0  # 200 Hz -> div 0 (FS §4)
    assert stub.image_verified and stub.prgm_start == 0x0400
    assert stub.bank_crossings == 0
    assert stub.regs[0x6A] & 0xD0 == 0xD0                 # DMP_EN | FIFO_EN | I2C_IF_DIS
    assert stub.regs[0x1D] & 0xC0 == 0x40                 # 1 KiB FIFO
    assert stub.regs[0x19] == 4                           # 200 Hz sample rate
    assert stub.regs[0x38] == 0x02                        # DMP_INT_EN
    assert stub.regs[0x23] == 0                           # FIFO_EN register 0 in DMP mode
    assert stub.running()
    assert imu.ready and imu.flags == 0 and imu.who_am_i == 0x71


def test_wrong_who_am_i():
    bus, stub, imu, _ = make(init=False)
    stub.who = 0x73
    assert imu.init(IMAGE) == M.E_WHOAMI
    assert imu.flags & M.F_WHOAMI and imu.flags & M.F_NOT_READY and not imu.ready
    n = bus.transfers
    assert imu.poll() == 0
    assert bus.transfers == n                             # no bus traffic when not ready


def test_image_missing_or_wrong_size():
    _, _, imu, _ = make(init=False)
    assert imu.init(None) == M.E_IMAGE
    assert imu.init(IMAGE[:-1]) == M.E_IMAGE
    assert imu.flags & M.F_DMP


def test_upload_verification_failure():
    _, stub, imu, _ = make(init=False)
    stub.corrupt_mem_at = 1000
    assert imu.init(IMAGE) == M.E_VERIFY
    assert imu.flags & M.F_DMP and imu.verify_errors == 1
    assert not stub.running()


def test_write_mem_never_crosses_a_bank():
    _, stub, imu, _ = make()
    assert imu.write_mem(0x00F8, bytes(range(20)))        # 8 bytes to 0x00F8, then bank 1
    assert bytes(stub.mem[0xF8:0xF8 + 20]) == bytes(range(20))
    assert stub.bank_crossings == 0


# --- packets -------------------------------------------------------------------------------

def test_worked_packet():
    _, stub, imu, _ = make()
    assert stub.push(WORKED)
    assert imu.poll() == 1
    q = imu.quat
    assert (q[0], q[1], q[2], q[3]) == (16135, 0, 2845, 0)  # FS §6 example, Q14
    assert q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] == 268432250
    assert abs(imu.pitch_mdeg - 20000) <= 10
    assert imu.age_ms == 0 and imu.packets == 1
    assert imu.poll() == 0 and imu.age_ms == 1


def test_magnitude_window():
    assert M.QUAT_SUM_MIN == 251658240 and M.QUAT_SUM_MAX == 285212672
    _, stub, imu, _ = make()
    # |q|^2 = 0.93 (outside -6.25 %) -> rejected, FIFO reset
    s = math.sqrt(0.93)
    stub.push(quat_packet(s, 0, 0, 0))
    assert imu.poll() == 0
    assert imu.corrupt == 1 and imu.flags & M.F_CORRUPT and imu.flags & M.F_RESETTING
    assert stub.fifo_resets >= 2                            # init + this one
    for _ in range(M.FIFO_RESET_MS):
        imu.poll()
    assert not imu.flags & M.F_RESETTING and stub.running()
    s = math.sqrt(0.95)                                     # inside the window
    stub.push(quat_packet(s, 0, 0, 0))
    assert imu.poll() == 1
    assert not imu.flags & M.F_CORRUPT


def test_garbage_words_do_not_overflow():
    _, stub, imu, _ = make()
    for pat in (b"\x80\x00\x00\x00", b"\x7f\xff\xff\xff", b"\xff\xff\xff\xff", b"\x40\x00\x00\x00"):
        p = bytearray(pat * 7)
        heap_lock()
        try:
            stub.push(p)
            r = imu.poll()
        finally:
            heap_unlock()
        assert r == 0 and imu.flags & M.F_CORRUPT
        for _ in range(M.FIFO_RESET_MS):
            imu.poll()
    # exactly 1.0 = 2**30 in w is accepted
    stub.push(b"\x40\x00\x00\x00" + bytes(24))
    assert imu.poll() == 1 and imu.pitch_mdeg == 0


def test_overflow_detected_and_recovered():
    _, stub, imu, _ = make()
    for _ in range(40):                                     # 1120 bytes > 1024
        stub.push(WORKED)
    assert stub.fifo_level() == 1024
    assert imu.poll() == 0
    assert imu.overflows == 1 and imu.flags & M.F_OVERFLOW
    assert stub.fifo_level() == 0
    for _ in range(M.FIFO_RESET_MS):
        assert imu.poll() == 0
    stub.push(WORKED)
    assert imu.poll() == 1 and not imu.flags & M.F_OVERFLOW


def test_misaligned_fifo_reset():
    _, stub, imu, _ = make()
    stub.push(WORKED, 27)
    stub.push(WORKED)
    assert imu.poll() == 0
    assert imu.misaligned == 1 and imu.flags & M.F_MISALIGNED and stub.fifo_level() == 0


def test_partial_packet_waits():
    _, stub, imu, _ = make()
    stub.push(WORKED, 20)
    assert imu.poll() == 0 and imu.misaligned == 0
    assert stub.fifo_level() == 20                          # nothing read: whole packets only


def test_stale_flag():
    _, stub, imu, _ = make()
    stub.push(WORKED)
    imu.poll()
    for _ in range(M.STALE_MS):
        imu.poll()
    assert not imu.flags & M.F_STALE
    imu.poll()
    assert imu.flags & M.F_STALE and imu.age_ms == M.STALE_MS + 1
    stub.push(WORKED)
    assert imu.poll() == 1 and not imu.flags & M.F_STALE


def test_pitch_sweep_aligned():
    _, stub, imu, _ = make()
    for deg in (-60, -20, -5, 0, 3, 20, 45, 80, 100, 120):
        stub.push(quat_packet(*axis_quat(1, deg)))
        assert imu.poll() == 1
        assert abs(imu.pitch_mdeg - deg * 1000) <= 15, (deg, imu.pitch_mdeg)


def test_back_vertical_mount_fact_sheet_case():
    # FS §8: a 30 deg forward bend plus 40 deg yaw gives 30.000 deg after the remap.
    m = (0.5, -0.5, 0.5, 0.5)
    m_conj = (0.5, 0.5, -0.5, -0.5)
    q_body = qmul(axis_quat(2, 40), axis_quat(1, 30))      # R = Rz(yaw) Ry(pitch)
    q_chip = qmul(q_body, m_conj)                          # q_body = q_chip (x) m
    chk = qmul(q_chip, m)
    assert max(abs(chk[i] - q_body[i]) for i in range(4)) < 1e-12
    _, stub, imu, _ = make(M.MOUNT_BACK_VERTICAL)
    stub.push(quat_packet(*q_chip))
    assert imu.poll() == 1
    assert abs(imu.pitch_mdeg - 30000) <= 15
    _, stub2, imu2, _ = make(M.MOUNT_ALIGNED)
    stub2.push(quat_packet(*q_chip))
    imu2.poll()
    assert abs(imu2.pitch_mdeg - 30000) > 5000             # without the remap it is wrong


def test_poll_allocation_free():
    _, stub, imu, _ = make()
    good = bytearray(WORKED)
    bad = quat_packet(0.5, 0, 0, 0)
    res = bytearray(4)
    heap_lock()
    try:
        i = 0
        while i < 400:
            if i % 5 == 0:
                stub.push(good)
            if i == 100:
                stub.push(bad)
            if i == 200:
                j = 0
                while j < 40:
                    stub.push(good)
                    j += 1
            if imu.poll():
                res[0] += 1
            i += 1
    finally:
        heap_unlock()
    assert res[0] > 40
    assert imu.corrupt == 1 and imu.overflows == 1
    assert abs(imu.pitch_mdeg - 20000) <= 10


def test_poll_kernel_equals_twin():
    # mpu9250.imu_poll (the viper kernel where the runtime has one) against poll_plain on the
    # same scripted FIFO (docs/performance.md 10.15)
    from firmware import kernels as K
    from firmware.compat import HAVE_VIPER
    try:
        from tests.firmware import imu_cases as C
    except ImportError:      # the emulated boards import the case modules from their own folder
        import imu_cases as C

    assert (M.imu_poll is K.imu_poll) == HAVE_VIPER
    n, bad, packets = C.compare(6000, 3)
    assert bad == 0 and packets > 200, (bad, packets)
