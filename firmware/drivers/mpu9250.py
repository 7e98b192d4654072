# MPU-9250 on SPI with its DMP producing 6-axis quaternions in the FIFO -> torso pitch.
#
# Wire authority: shared/reference/mpu9250_dmp.md ("FS §n").  Seed §3 (IMU): the DMP does the
# sensor fusion; the IMU gives the torso angle, the only absolute reference of the exoskeleton.
# Mounting, units and the image provisioning are documented in docs/drivers/mpu9250.md.
#
# init(dmp_image) is background code (may allocate, blocks ~150 ms).  poll() is tick code: no
# allocation, ints only (|x| < 2**30 everywhere), never raises, at most one 28-byte packet per
# call.  The InvenSense DMP image is NOT part of this repository (FS §10); init() takes whatever
# bytes the board provisions (see load_image()).
from array import array

from firmware.compat import const
from firmware.fixed import atan2_mdeg as _atan2_plain
from firmware import kernels as _K

# torso pitch from the quaternion: the viper CORDIC where the runtime has it (firmware/kernels.py,
# bit-identical to firmware/fixed.py atan2_mdeg, tests/firmware/test_kernels.py)
atan2_mdeg = _K.atan2_mdeg or _atan2_plain

# Registers (FS §2).
_SMPLRT_DIV = const(0x19)
_CONFIG = const(0x1A)
_GYRO_CONFIG = const(0x1B)
_ACCEL_CONFIG = const(0x1C)
_ACCEL_CONFIG2 = const(0x1D)
_FIFO_EN = const(0x23)
_INT_PIN_CFG = const(0x37)
_INT_ENABLE = const(0x38)
_INT_STATUS = const(0x3A)
_USER_CTRL = const(0x6A)
_PWR_MGMT_1 = const(0x6B)
_PWR_MGMT_2 = const(0x6C)
_BANK_SEL = const(0x6D)
_MEM_R_W = const(0x6F)
_PRGM_START_H = const(0x70)
_FIFO_COUNTH = const(0x72)
_FIFO_R_W = const(0x74)
_WHO_AM_I = const(0x75)
_READ = const(0x80)

# Register values.
WHO_AM_I_MPU9250 = const(0x71)
_H_RESET = const(0x80)
_CLK_PLL = const(0x01)
_I2C_IF_DIS = const(0x10)      # OR-ed into every USER_CTRL write: SPI only (FS §1)
_FIFO_RST = const(0x04)
_DMP_RST = const(0x08)
_FIFO_ENABLE = const(0x40)
_DMP_EN = const(0x80)
_DMP_INT_EN = const(0x02)
_FIFO_OFLOW_INT = const(0x10)
_GYRO_2000DPS = const(0x18)    # eMD defaults: +-2000 dps, +-2 g, DLPF 42 Hz (FS §2)
_ACCEL_2G = const(0x00)
_DLPF_42HZ = const(0x03)       # CONFIG.FIFO_MODE = 0: overwrite oldest on overflow
_FIFO_1K_ACCEL_42HZ = const(0x43)  # ACCEL_CONFIG2 bits 7..6 = 01: 1 KiB FIFO (FS §2 ⚠)
_SMPLRT_200HZ = const(4)

# DMP (FS §3/§4/§5).
DMP_IMAGE_SIZE = const(3062)
DMP_START_ADDR = const(0x0400)
DMP_CHUNK = const(16)
DMP_RATE_HZ = const(200)       # FIFO output rate: one packet per 5 ms
_D_0_22 = const(0x0216)        # FIFO rate divisor key (2 bytes, big-endian)
FIFO_SIZE = const(1024)
PACKET_LEN = const(28)         # quaternion (16) + accel (6) + gyro (6), FS §5
DMP_IMAGE_PATH = "/flash/mpu9250_dmp.bin"  # where firmware/main.py finds the provisioned image

# Magnitude window on the Q14 sum of squares (Q28), FS §6: 2**28 +- 2**24.
QUAT_SUM_MIN = const(251658240)
QUAT_SUM_MAX = const(285212672)
_Q14_MAX = const(16900)        # > sqrt(QUAT_SUM_MAX) = 16888; larger components are garbage

# Mounting (FS §8).  q_body = q_chip (x) m.
MOUNT_ALIGNED = const(0)        # chip axes = body axes (x forward, y left, z up)
MOUNT_BACK_VERTICAL = const(1)  # board flat on the back: chip x right, y up, z out of the back

# init() result codes.
E_OK = const(0)
E_WHOAMI = const(-1)
E_IMAGE = const(-2)            # no image or wrong size
E_VERIFY = const(-3)           # DMP memory read-back mismatch

# .flags bits.  State bits persist; event bits are cleared by the next good packet.
F_NOT_READY = const(0x0001)    # state: init() not (successfully) done
F_WHOAMI = const(0x0002)       # state: wrong WHO_AM_I
F_DMP = const(0x0004)          # state: image missing / upload verification failed
F_STALE = const(0x0008)        # state: no good packet for more than STALE_MS polls
F_OVERFLOW = const(0x0010)     # event: FIFO overflow (FIFO reset)
F_CORRUPT = const(0x0020)      # event: quaternion failed the magnitude check (FIFO reset)
F_MISALIGNED = const(0x0040)   # event: FIFO count not a whole number of packets (FIFO reset)
F_RESETTING = const(0x0080)    # state: FIFO/DMP reset in progress (FS §3 50 ms wait)
_EVENTS = const(0x0070)

STALE_MS = const(50)           # 10 missed packets at 200 Hz
FIFO_RESET_MS = const(50)      # FS §3: wait 50 ms between FIFO_RST|DMP_RST and DMP_EN|FIFO_EN
_AGE_CAP = const(0x3FFFFFF)


def dmp_quat_plain(r, mount, q, nd):
    """The DMP packet in r[1:] -> body-frame Q14 quaternion into q[0..3] and the torso pitch's
    atan2 arguments into nd[0] (y), nd[1] (x); 1 if accepted, 0 (q, nd untouched) if it fails
    the magnitude check (FS §6).  Plain twin of kernels.dmp_quat (test_kernels.py)."""
    # Q30 int32 -> Q14, rounded: the high int16 word plus bit 15 of the low word.  Done on
    # bytes so no intermediate reaches 2**30 on a 31-bit small-int port.
    w = ((r[1] << 8) | r[2]) - ((r[1] & 0x80) << 9) + (r[3] >> 7)
    x = ((r[5] << 8) | r[6]) - ((r[5] & 0x80) << 9) + (r[7] >> 7)
    y = ((r[9] << 8) | r[10]) - ((r[9] & 0x80) << 9) + (r[11] >> 7)
    z = ((r[13] << 8) | r[14]) - ((r[13] & 0x80) << 9) + (r[15] >> 7)
    if w > _Q14_MAX or w < -_Q14_MAX or x > _Q14_MAX or x < -_Q14_MAX:
        return 0
    if y > _Q14_MAX or y < -_Q14_MAX or z > _Q14_MAX or z < -_Q14_MAX:
        return 0
    s = w * w + x * x  # each square <= 2.86e8, partial sums checked before they grow
    if s > QUAT_SUM_MAX:
        return 0
    s += y * y
    if s > QUAT_SUM_MAX:
        return 0
    s += z * z
    if s < QUAT_SUM_MIN or s > QUAT_SUM_MAX:
        return 0
    if mount == MOUNT_BACK_VERTICAL:
        # q_body = q_chip (x) m, m = (1, -1, 1, 1) / 2 (FS §8)
        bw = (w + x - y - z + 1) >> 1
        bx = (-w + x + y - z + 1) >> 1
        by = (w - x + y - z + 1) >> 1
        bz = (w + x + y + z + 1) >> 1
        w = bw
        x = bx
        y = by
        z = bz
    q[0] = w
    q[1] = x
    q[2] = y
    q[3] = z
    # Singularity-free trunk pitch (FS §8): atan2(2(wy - xz), |q|^2 - 2(x^2 + y^2)), Q28.
    # |wy - xz| <= |q|^2 / 2, so both arguments are <= |q|^2 < 2.9e8 < 2**29.
    xx = x * x
    yy = y * y
    nd[0] = (w * y - x * z) << 1
    nd[1] = w * w + xx + yy + z * z - ((xx + yy) << 1)
    return 1


# decode + check + remap of a packet: one viper call where the runtime has it (kernels.py)
dmp_quat = _K.dmp_quat or dmp_quat_plain

PITCH_BAD = const(-0x3FFFFFFF)   # dmp_pitch: the packet failed the checks (a small int on
                                  # every port: no allocation in the tick)


def dmp_pitch_plain(r, mount, q, nd):
    """dmp_quat_plain, then the pitch atan2_mdeg(nd[0], nd[1]) in mdeg; PITCH_BAD (q, nd
    untouched) when the packet fails the checks.  Plain twin of kernels.dmp_pitch (the two
    kernels of one packet in one call, docs/performance.md 10.13)."""
    if not dmp_quat_plain(r, mount, q, nd):
        return PITCH_BAD
    return _atan2_plain(nd[0], nd[1])


dmp_pitch = _K.dmp_pitch or dmp_pitch_plain


def _default_delay_ms(ms):
    import time
    try:
        time.sleep_ms(ms)
    except AttributeError:  # CPython
        time.sleep(ms / 1000)


def load_image(path=DMP_IMAGE_PATH):
    """Background helper for main.py: the provisioned DMP image as bytes, or None."""
    try:
        with open(path, "rb") as f:
            img = f.read()
    except OSError:
        return None
    if len(img) != DMP_IMAGE_SIZE:
        return None
    return img


# State words of MPU9250._s (their names, _NAMES, read as attributes: imu.flags); the tick's
# poll is one kernel call on them (kernels.imu_poll, or poll_plain below; docs/performance.md
# 10.15).  Written only through the array (set_poll_ms() for the poll period).  Private but the
# two the hardware layer reads: a public const is a module global, in RAM on a board.
S_FLAGS = const(0)         # flags (F_*)
_S_READY = const(1)        # ready: init() done
_S_RESET_LEFT = const(2)   # ms left of a FIFO reset's wait (FS §3)
_S_POLL_MS = const(3)      # poll_ms: ms between two poll() calls
_S_FIFO_COUNT = const(4)   # fifo_count: the last FIFO count read
S_PITCH = const(5)         # pitch_mdeg
_S_PACKETS = const(6)      # packets accepted
_S_AGE = const(7)          # age_ms: ms since the last good packet (capped)
_S_OVERFLOWS = const(8)
_S_CORRUPT = const(9)
_S_MISALIGNED = const(10)
_S_FIFO_RESETS = const(11)
_S_MOUNT = const(12)       # mount (MOUNT_*)
_S_WORDS = const(13)

_NAMES = ("flags", "ready", "_reset_left", "poll_ms", "fifo_count", "pitch_mdeg", "packets",
          "age_ms", "overflows", "corrupt", "misaligned", "fifo_resets", "mount")   # by word

# poll_plain / kernels.imu_poll results below 0: what MPU9250.poll() finishes in Python
_R_RESET_DONE = const(-1)   # the FIFO reset's wait is over: _fifo_reset_finish, then no packet
_R_RESET = const(-2)        # overflow, misaligned count or corrupt packet (counted and
                           # flagged): _fifo_reset_start, then no packet


def no_packet_plain(s):
    a = s[_S_AGE]
    if a < _AGE_CAP:
        a += s[_S_POLL_MS]
        s[_S_AGE] = a
    if a > STALE_MS:
        s[S_FLAGS] |= F_STALE
    return 0


def poll_plain(s, r3, bus, rp):
    """The plain twin of kernels.imu_poll: MPU9250.poll() but its FIFO reset writes.  s =
    MPU9250._s, r3 / rp = the FIFO count and packet reply buffers, bus = (cs.value,
    spi.write_readinto, FIFO count command, r3, FIFO burst command, rp, dmp_pitch, quat, nd,
    the 2-byte register command and reply buffers).  Reads at most one whole packet: 1 if a new
    quaternion was accepted, 0 if not, or _R_RESET_DONE / _R_RESET (no packet either)."""
    if not s[_S_READY]:
        return no_packet_plain(s)
    rl = s[_S_RESET_LEFT]
    if rl > 0:
        rl -= s[_S_POLL_MS]
        s[_S_RESET_LEFT] = rl
        if rl <= 0:
            return _R_RESET_DONE
        return no_packet_plain(s)
    # FIFO count
    cs = bus[0]
    wr = bus[1]
    cs(0)
    wr(bus[2], bus[3])
    cs(1)
    n = ((r3[1] & 0x1F) << 8) | r3[2]
    s[_S_FIFO_COUNT] = n
    if n > (FIFO_SIZE >> 1):  # FS §6 step 2: INT_STATUS (as _rreg(), written out)
        t = bus[9]
        t[0] = _INT_STATUS | _READ
        t[1] = 0
        cs(0)
        wr(t, bus[10])
        cs(1)
        if bus[10][1] & _FIFO_OFLOW_INT:
            s[_S_OVERFLOWS] += 1
            s[S_FLAGS] |= F_OVERFLOW
            return _R_RESET
    if n < PACKET_LEN:
        return no_packet_plain(s)
    if n % PACKET_LEN:
        s[_S_MISALIGNED] += 1
        s[S_FLAGS] |= F_MISALIGNED
        return _R_RESET
    # the burst's command bytes (address, then zeros) are set once in __init__ and never
    # written: no per-packet loop clearing them
    cs(0)
    wr(bus[4], bus[5])
    cs(1)
    # magnitude check, remap (FS §6, §8) and the pitch: one kernel call
    p = bus[6](bus[5], s[_S_MOUNT], bus[7], bus[8])
    if p == PITCH_BAD:
        s[_S_CORRUPT] += 1
        s[S_FLAGS] |= F_CORRUPT
        return _R_RESET
    s[S_PITCH] = p
    s[_S_PACKETS] += 1
    s[_S_AGE] = 0
    s[S_FLAGS] &= ~(_EVENTS | F_STALE)
    return 1


# the kernel where the runtime has viper, else the twin (test_mpu9250: they agree)
imu_poll = _K.imu_poll or poll_plain


class MPU9250:
    def __init__(self, spi, cs, mount=MOUNT_BACK_VERTICAL, delay_ms=None):
        self._cs = cs.value
        self._wr = spi.write_readinto
        self._delay = delay_ms if delay_ms is not None else _default_delay_ms
        cs.value(1)
        self._t2 = bytearray(2)
        self._r2 = bytearray(2)
        self._t3 = bytearray(3)
        self._r3 = bytearray(3)
        self._tc = bytearray(3)                # FIFO_COUNT burst command, never written again
        self._tc[0] = _FIFO_COUNTH | _READ
        self._nd = array("i", [0, 0])          # the pitch's atan2 arguments (dmp_quat)
        self._tp = bytearray(1 + PACKET_LEN)   # FIFO burst: address byte + one packet
        self._rp = bytearray(1 + PACKET_LEN)
        self._tp[0] = _FIFO_R_W | _READ
        self._tm = bytearray(1 + DMP_CHUNK)    # memory port burst (init only)
        self._rm = bytearray(1 + DMP_CHUNK)
        self.quat = array("i", [16384, 0, 0, 0])  # body-frame w, x, y, z in Q14
        st = array("i", [0] * _S_WORDS)
        self._s = st
        st[S_FLAGS] = F_NOT_READY
        st[_S_MOUNT] = mount
        self.who_am_i = -1
        self.verify_errors = 0
        # ms between two poll() calls: the tick polls the DMP's 200 Hz FIFO in its own slot
        # every 5 ms (firmware/hw.py slot table); the ages and the reset wait count ms
        st[_S_POLL_MS] = 1
        # poll()'s buffers and bound methods for the kernel, in one tuple (poll_plain)
        self._bus = (self._cs, self._wr, self._tc, self._r3, self._tp, self._rp, dmp_pitch,
                     self.quat, self._nd, self._t2, self._r2)
        self._poll = imu_poll

    def __getattr__(self, name):
        # Only called for names that are no instance attribute: the state words' names
        # (_NAMES).  Not for the tick, which reads self._s itself.
        try:
            return self._s[_NAMES.index(name)]
        except ValueError:
            raise AttributeError(name)

    def set_poll_ms(self, ms):
        """ms between two poll() calls (the hardware layer's slot period; background)."""
        self._s[_S_POLL_MS] = ms

    # --- register access (tick-safe) -----------------------------------------------------------
    def _wreg(self, reg, val):
        t = self._t2
        t[0] = reg
        t[1] = val
        self._cs(0)
        self._wr(t, self._r2)
        self._cs(1)

    def _rreg(self, reg):
        t = self._t2
        t[0] = reg | _READ
        t[1] = 0
        self._cs(0)
        self._wr(t, self._r2)
        self._cs(1)
        return self._r2[1]

    # --- DMP memory port (init only) -----------------------------------------------------------
    def _mem_addr(self, addr):
        t = self._t3
        t[0] = _BANK_SEL  # burst: BANK_SEL then MEM_START_ADDR (FS §3)
        t[1] = addr >> 8
        t[2] = addr & 0xFF
        self._cs(0)
        self._wr(t, self._r3)
        self._cs(1)

    def _mem_write(self, addr, data, start, n):
        self._mem_addr(addr)
        t = self._tm
        t[0] = _MEM_R_W
        i = 0
        while i < n:
            t[1 + i] = data[start + i]
            i += 1
        mv = memoryview(t)[: 1 + n]
        self._cs(0)
        self._wr(mv, memoryview(self._rm)[: 1 + n])
        self._cs(1)

    def _mem_verify(self, addr, data, start, n):
        self._mem_addr(addr)
        t = self._tm
        t[0] = _MEM_R_W | _READ
        i = 1
        while i <= n:
            t[i] = 0
            i += 1
        self._cs(0)
        self._wr(memoryview(t)[: 1 + n], memoryview(self._rm)[: 1 + n])
        self._cs(1)
        r = self._rm
        i = 0
        while i < n:
            if r[1 + i] != data[start + i]:
                return False
            i += 1
        return True

    def write_mem(self, addr, data):
        """Write `data` to DMP memory in <= 16-byte bursts that never cross a 256-byte bank,
        reading each burst back (FS §3).  Returns True if every burst verified."""
        n = len(data)
        pos = 0
        while pos < n:
            a = addr + pos
            k = n - pos
            if k > DMP_CHUNK:
                k = DMP_CHUNK
            room = 256 - (a & 0xFF)
            if k > room:
                k = room
            self._mem_write(a, data, pos, k)
            if not self._mem_verify(a, data, pos, k):
                self.verify_errors += 1
                return False
            pos += k
        return True

    # --- background ----------------------------------------------------------------------------
    def init(self, dmp_image, extra_writes=None):
        """Reset, configure, upload and start the DMP (FS §3).  Returns E_OK or an E_ code.

        `extra_writes`: optional sequence of (dmp_address, bytes) feature-key writes provisioned
        together with the image (eMD dmp_enable_feature material, not in this repository).
        """
        st = self._s
        st[_S_READY] = 0
        st[S_FLAGS] = F_NOT_READY
        st[_S_RESET_LEFT] = 0
        w = self._wreg
        w(_USER_CTRL, _I2C_IF_DIS)
        w(_PWR_MGMT_1, _H_RESET)
        self._delay(100)  # eMD value (FS §1)
        w(_USER_CTRL, _I2C_IF_DIS)
        self.who_am_i = self._rreg(_WHO_AM_I)
        if self.who_am_i != WHO_AM_I_MPU9250:
            st[S_FLAGS] |= F_WHOAMI
            return E_WHOAMI
        w(_PWR_MGMT_1, _CLK_PLL)      # awake (SLEEP = 0): DMP memory reachable only then
        w(_PWR_MGMT_2, 0x00)          # all accel and gyro axes on
        w(_GYRO_CONFIG, _GYRO_2000DPS)
        w(_ACCEL_CONFIG, _ACCEL_2G)
        w(_CONFIG, _DLPF_42HZ)
        w(_ACCEL_CONFIG2, _FIFO_1K_ACCEL_42HZ)
        w(_SMPLRT_DIV, _SMPLRT_200HZ)
        w(_FIFO_EN, 0)
        w(_INT_ENABLE, 0)
        if dmp_image is None or len(dmp_image) != DMP_IMAGE_SIZE:
            st[S_FLAGS] |= F_DMP
            return E_IMAGE
        if not self.write_mem(0, dmp_image):
            st[S_FLAGS] |= F_DMP
            return E_VERIFY
        self._t3[0] = _PRGM_START_H
        self._t3[1] = DMP_START_ADDR >> 8
        self._t3[2] = DMP_START_ADDR & 0xFF
        self._cs(0)
        self._wr(self._t3, self._r3)
        self._cs(1)
        div = 200 // DMP_RATE_HZ - 1
        if not self.write_mem(_D_0_22, bytes((div >> 8, div & 0xFF))):
            st[S_FLAGS] |= F_DMP
            return E_VERIFY
        if extra_writes:
            for addr, data in extra_writes:
                if not self.write_mem(addr, data):
                    st[S_FLAGS] |= F_DMP
                    return E_VERIFY
        # mpu_set_dmp_state(1) (FS §3)
        w(_INT_ENABLE, 0)
        w(_INT_PIN_CFG, 0x00)         # bypass off
        w(_SMPLRT_DIV, _SMPLRT_200HZ)
        w(_FIFO_EN, 0)
        w(_INT_ENABLE, _DMP_INT_EN)
        self._fifo_reset_start()
        self._delay(FIFO_RESET_MS)
        self._fifo_reset_finish()
        st[_S_READY] = 1
        st[_S_AGE] = 0
        st[S_FLAGS] = 0
        return E_OK

    # --- FIFO reset as a non-blocking two-step sequence (tick-safe) ---------------------------
    def _fifo_reset_start(self):
        self._wreg(_INT_ENABLE, 0)  # (no local alias of the bound method: that would allocate)
        self._wreg(_FIFO_EN, 0)
        self._wreg(_USER_CTRL, _I2C_IF_DIS)
        self._wreg(_USER_CTRL, _I2C_IF_DIS | _FIFO_RST | _DMP_RST)
        st = self._s
        st[_S_RESET_LEFT] = FIFO_RESET_MS
        st[S_FLAGS] |= F_RESETTING

    def _fifo_reset_finish(self):
        self._wreg(_USER_CTRL, _I2C_IF_DIS | _DMP_EN | _FIFO_ENABLE)
        self._wreg(_INT_ENABLE, _DMP_INT_EN)
        self._wreg(_FIFO_EN, 0)
        st = self._s
        st[_S_RESET_LEFT] = 0
        st[_S_FIFO_RESETS] += 1
        st[S_FLAGS] &= ~F_RESETTING

    # --- tick ----------------------------------------------------------------------------------
    def poll(self):
        """Read at most one whole packet; 1 if a new quaternion was accepted, else 0 (one
        imu_poll call; the FIFO reset's writes here)."""
        r = self._poll(self._s, self._r3, self._bus, self._rp)
        if r >= 0:
            return r
        return self.poll_reset(r)

    def poll_reset(self, r):
        """The rest of a poll whose kernel returned r < 0 (_R_RESET_DONE, _R_RESET): the FIFO
        reset's writes, then no packet."""
        if r == _R_RESET_DONE:
            self._fifo_reset_finish()
        else:
            self._fifo_reset_start()
        return no_packet_plain(self._s)
