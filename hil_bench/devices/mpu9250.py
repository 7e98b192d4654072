"""Wire-level twin of the InvenSense MPU-9250 with its DMP writing quaternion packets to the FIFO.

Authority: shared/reference/mpu9250_dmp.md ("FS §n").  Plugs into hil_bench.buses.SPI:

    imu = MPU9250Twin(torso=lambda: plant.torso_pitch_deg(), clock=scheduler.now_s, seed=2)
    spi.attach(imu_cs, imu)

Plant interface: ``torso`` is a callable returning the torso pitch in degrees (+ = leaning
forward, seed "torso angle" relative to vertical) or a tuple ``(pitch, roll, yaw)`` in degrees;
with ``torso=None`` the twin reads its ``pitch_deg`` / ``roll_deg`` / ``yaw_deg`` attributes.
Body frame (docs/drivers/mpu9250.md, FS §8): x anterior, y wearer's left, z up the spine;
orientation R = Rz(yaw) Ry(pitch) Rx(roll).  ``mount`` is "back_vertical" (default: board flat on
the back, chip x -> wearer's right, chip y -> up, chip z -> out of the back) or "aligned" (chip
axes = body axes), the same two options as the firmware driver.

Time: pass ``clock`` (callable returning seconds, e.g. the bench scheduler's virtual time) or call
``advance(dt_s)``.  Packets are produced at the DMP output rate, one every (div + 1) x 5 ms where
div is read from DMP memory 0x0216 (FS §4), stamped with the plant orientation at that moment.

Registers (FS §2): WHO_AM_I, PWR_MGMT_1/2 (H_RESET restores defaults; SLEEP blocks the memory
port), USER_CTRL (DMP_EN, FIFO_EN, DMP_RST, FIFO_RST, I2C_IF_DIS), CONFIG.FIFO_MODE,
ACCEL_CONFIG2 FIFO size bits, INT_STATUS (FIFO_OFLOW 0x10, DMP_INT 0x02; cleared on read),
FIFO_COUNTH/L (reading COUNTH latches), FIFO_R_W, BANK_SEL / MEM_START_ADDR / MEM_R_W (256-byte
banks, wrap inside the bank, crossings counted), PRGM_START_H/L.  Any other register is plain
storage.

Upload check: the twin records every DMP memory byte written and whether it was read back after
its last write.  When PRGM_START is written it takes a snapshot: ``image_uploaded`` (all 3062
image bytes written), ``image_verified`` (all of them read back), ``image_sha256`` (and
``image_matches`` if ``expected_sha256`` was given).  The DMP refuses to run (no FIFO data) unless
the image is uploaded and verified, PRGM_START = 0x0400, and USER_CTRL has DMP_EN and FIFO_EN.

Fault knobs: ``who_am_i`` (wrong value), ``stall`` (DMP stops producing), ``corrupt_next`` (the
next N packets carry a non-unit quaternion), ``drop_byte_next`` (the next N packets lose a byte:
misaligned FIFO), ``force_overflow()`` (fill the FIFO past its size now), ``stuck_count`` (None
or the value FIFO_COUNT reads), ``reset_busy_s`` (registers unreachable for this long after
H_RESET), noise: ``angle_noise_deg``, ``accel_noise_lsb``, ``gyro_noise_lsb``.
"""

import hashlib
import math
import random
import struct

IMAGE_SIZE = 3062
MEM_SIZE = 3072
PRGM_START = 0x0400
D_0_22 = 0x0216
WHO_AM_I = 0x71
PACKET_LEN = 28
ACCEL_LSB_PER_G = 16384.0     # +-2 g
GYRO_LSB_PER_DPS = 16.4       # +-2000 dps

# body -> chip axes for the two mountings: columns are the chip axes expressed in the body frame
_MOUNTS = {
    "aligned": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    # chip x = wearer's right = -body y, chip y = up = body z, chip z = out of the back = -body x
    "back_vertical": ((0, 0, -1), (-1, 0, 0), (0, 1, 0)),
}


def _matmul(a, b):
    # written out (issue 13: the generator version was ~3 % of a bench run); `0 + p0 + p1 + p2`
    # is the order and arithmetic of sum(p0, p1, p2) on CPython <= 3.11 (left to right from int
    # 0); tests/host/test_mpu9250_twin.py checks it against sum() on edge values
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = a
    (b0, b1, b2), (b3, b4, b5), (b6, b7, b8) = b
    return ((0 + a0 * b0 + a1 * b3 + a2 * b6, 0 + a0 * b1 + a1 * b4 + a2 * b7,
             0 + a0 * b2 + a1 * b5 + a2 * b8),
            (0 + a3 * b0 + a4 * b3 + a5 * b6, 0 + a3 * b1 + a4 * b4 + a5 * b7,
             0 + a3 * b2 + a4 * b5 + a5 * b8),
            (0 + a6 * b0 + a7 * b3 + a8 * b6, 0 + a6 * b1 + a7 * b4 + a8 * b7,
             0 + a6 * b2 + a7 * b5 + a8 * b8))


def _matmul_sum(a, b):
    """The reference _matmul is checked against."""
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))


def _transpose(a):
    return tuple(tuple(a[j][i] for j in range(3)) for i in range(3))


def euler_zyx_matrix(pitch_deg, roll_deg=0.0, yaw_deg=0.0):
    """R = Rz(yaw) Ry(pitch) Rx(roll): body -> world (FS §7)."""
    p, r, y = (math.radians(v) for v in (pitch_deg, roll_deg, yaw_deg))
    cz, sz, cy, sy, cx, sx = math.cos(y), math.sin(y), math.cos(p), math.sin(p), math.cos(r), math.sin(r)
    rz = ((cz, -sz, 0), (sz, cz, 0), (0, 0, 1))
    ry = ((cy, 0, sy), (0, 1, 0), (-sy, 0, cy))
    rx = ((1, 0, 0), (0, cx, -sx), (0, sx, cx))
    return _matmul(rz, _matmul(ry, rx))


def matrix_to_quat(m):
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    if q[0] < 0:
        q = tuple(-c for c in q)
    return q


def _rotation_vector(m):
    """Axis * angle (rad) of a rotation matrix."""
    c = max(-1.0, min(1.0, (m[0][0] + m[1][1] + m[2][2] - 1) / 2))
    ang = math.acos(c)
    v = (m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1])
    s = math.sin(ang)
    if s < 1e-9:
        return (v[0] / 2, v[1] / 2, v[2] / 2)
    k = ang / (2 * s)
    return (v[0] * k, v[1] * k, v[2] * k)


def _i16(v):
    return max(-32768, min(32767, int(round(v))))


def _q30(c):
    return max(-0x80000000, min(0x7FFFFFFF, int(round(c * (1 << 30)))))


class MPU9250Twin:
    def __init__(self, torso=None, clock=None, seed=0, mount="back_vertical",
                 angle_noise_deg=0.02, accel_noise_lsb=8.0, gyro_noise_lsb=2.0,
                 expected_sha256=None, reset_busy_s=0.0):
        if mount not in _MOUNTS:
            raise ValueError("mount must be one of %s" % sorted(_MOUNTS))
        self._torso = torso
        self._clock = clock
        self._t = 0.0
        self.rng = random.Random(seed)
        self.mount = mount
        self._body_chip = _MOUNTS[mount]
        self.pitch_deg = 0.0
        self.roll_deg = 0.0
        self.yaw_deg = 0.0
        self.angle_noise_deg = angle_noise_deg
        self.accel_noise_lsb = accel_noise_lsb
        self.gyro_noise_lsb = gyro_noise_lsb
        self.expected_sha256 = expected_sha256
        # knobs
        self.who_am_i = WHO_AM_I
        self.stall = False
        self.corrupt_next = 0
        self.drop_byte_next = 0
        self.stuck_count = None
        self.reset_busy_s = reset_busy_s
        # memory and upload record (survive H_RESET: memory is only lost at power-off)
        self.mem = bytearray(MEM_SIZE)
        self._written = bytearray(MEM_SIZE)   # 0 never, 1 written, 2 written and read back
        self.bank_crossings = 0
        self.mem_writes = 0
        self.image_uploaded = False
        self.image_verified = False
        self.image_sha256 = None
        self.image_matches = None
        # counters
        self.packets_made = 0
        self.overflows = 0
        self.fifo_resets = 0
        self.dmp_resets = 0
        self.h_resets = 0
        self.ignored_accesses = 0
        self._reset_regs()
        self._busy_until = -1.0
        self._sel = False

    # --- time ----------------------------------------------------------------------------------
    def now(self):
        return self._clock() if self._clock is not None else self._t

    def advance(self, dt_s):
        self._t += dt_s
        self._update()

    # --- registers -----------------------------------------------------------------------------
    def _reset_regs(self):
        self.regs = bytearray(128)
        self.regs[0x6B] = 0x01
        self.fifo = bytearray()
        self._latched = 0
        self.prgm_start = None
        self._next_emit = None
        self._prev_r = None
        self._wrapped = False

    def fifo_size(self):
        return {0x00: 512, 0x40: 1024, 0x80: 2048, 0xC0: 4096}[self.regs[0x1D] & 0xC0]

    def dmp_period_s(self):
        div = (self.mem[D_0_22] << 8) | self.mem[D_0_22 + 1]
        return (min(div, 199) + 1) * 0.005

    def running(self):
        r = self.regs
        return (self.image_verified and self.prgm_start == PRGM_START
                and (r[0x6A] & 0xC0) == 0xC0 and not (r[0x6B] & 0x40))

    def upload_report(self):
        return {"uploaded": self.image_uploaded, "verified": self.image_verified,
                "prgm_start": self.prgm_start, "sha256": self.image_sha256,
                "matches": self.image_matches, "bank_crossings": self.bank_crossings}

    def _mem_index(self):
        return (self.regs[0x6D] << 8) | self.regs[0x6E]

    def _mem_step(self):
        if self._wrapped:
            self.bank_crossings += 1
            self._wrapped = False
        off = self.regs[0x6E] + 1
        if off > 0xFF:
            off = 0
            self._wrapped = True  # the next byte would land at the start of the same bank
        self.regs[0x6E] = off

    def _read(self, a):
        r = self.regs
        if a == 0x75:
            return self.who_am_i & 0xFF
        if a == 0x72:
            n = len(self.fifo) if self.stuck_count is None else self.stuck_count
            self._latched = n
            return (n >> 8) & 0x1F
        if a == 0x73:
            return self._latched & 0xFF
        if a == 0x74:
            if not self.fifo:
                return 0x00  # empty FIFO read (behaviour not in the fact sheet)
            v = self.fifo[0]
            del self.fifo[0]
            return v
        if a == 0x3A:
            v = r[0x3A]
            r[0x3A] = 0
            return v
        if a == 0x6F:
            i = self._mem_index()
            v = 0
            if i < MEM_SIZE and not (r[0x6B] & 0x40):
                v = self.mem[i]
                if self._written[i]:
                    self._written[i] = 2
            self._mem_step()
            return v
        return r[a]

    def _write(self, a, v):
        r = self.regs
        if a == 0x6B and v & 0x80:
            self.h_resets += 1
            self._reset_regs()
            self._busy_until = self.now() + self.reset_busy_s
            return
        if a == 0x6A:
            was_running = self.running()
            if v & 0x04:
                self.fifo = bytearray()
                self.fifo_resets += 1
            if v & 0x08:
                self.dmp_resets += 1
                self._next_emit = None
            r[a] = v & ~0x0D  # reset bits self-clear
            if self.running() and (not was_running or self._next_emit is None):
                self._next_emit = self.now() + self.dmp_period_s()
            return
        if a == 0x6E:
            self._wrapped = False
        if a == 0x6F:
            i = self._mem_index()
            if i < MEM_SIZE and not (r[0x6B] & 0x40):
                self.mem[i] = v
                self._written[i] = 1
                self.mem_writes += 1
            self._mem_step()
            return
        r[a] = v
        if a == 0x71:
            self.prgm_start = (r[0x70] << 8) | v
            img = bytes(self.mem[:IMAGE_SIZE])
            self.image_uploaded = all(self._written[:IMAGE_SIZE])
            self.image_verified = all(x == 2 for x in self._written[:IMAGE_SIZE])
            self.image_sha256 = hashlib.sha256(img).hexdigest()
            if self.expected_sha256 is not None:
                self.image_matches = self.image_sha256 == self.expected_sha256
                self.image_verified = self.image_verified and self.image_matches

    # --- DMP output ----------------------------------------------------------------------------
    def orientation_deg(self):
        if self._torso is None:
            return (self.pitch_deg, self.roll_deg, self.yaw_deg)
        v = self._torso()
        if isinstance(v, (tuple, list)):
            p, ro, y = (tuple(v) + (0.0, 0.0))[:3]
            return (float(p), float(ro), float(y))
        return (float(v), 0.0, 0.0)

    def chip_matrix(self, pitch, roll=0.0, yaw=0.0):
        """Chip -> world rotation for a body orientation (R_world_chip = R_world_body R_body_chip)."""
        return _matmul(euler_zyx_matrix(pitch, roll, yaw), self._body_chip)

    def make_packet(self, pitch, roll=0.0, yaw=0.0, dt=None):
        """One 28-byte FIFO packet (FS §5) for a body orientation; gyro from the previous one."""
        n = self.angle_noise_deg
        if n:
            pitch += self.rng.gauss(0, n)
            roll += self.rng.gauss(0, n)
            yaw += self.rng.gauss(0, n)
        rm = self.chip_matrix(pitch, roll, yaw)
        q = matrix_to_quat(rm)
        if self.corrupt_next > 0:
            self.corrupt_next -= 1
            q = tuple(c * 0.8 for c in q)  # |q|^2 = 0.64: fails the magnitude check
        g = rm[2]  # specific force at rest: world up (R^T e_z) in chip coordinates
        an = self.accel_noise_lsb
        acc = [_i16(c * ACCEL_LSB_PER_G + (self.rng.gauss(0, an) if an else 0)) for c in g]
        gyr = [0, 0, 0]
        if self._prev_r is not None and dt:
            rv = _rotation_vector(_matmul(_transpose(self._prev_r), rm))
            gn = self.gyro_noise_lsb
            gyr = [_i16(math.degrees(c / dt) * GYRO_LSB_PER_DPS + (self.rng.gauss(0, gn) if gn else 0))
                   for c in rv]
        self._prev_r = rm
        return struct.pack(">iiiihhhhhh", *[_q30(c) for c in q], *acc, *gyr)

    def _push(self, data):
        size = self.fifo_size()
        fifo_mode = self.regs[0x1A] & 0x40
        for b in data:
            if len(self.fifo) >= size:
                self.regs[0x3A] |= 0x10
                self.overflows += 1
                if fifo_mode:
                    continue  # stop writing when full
                del self.fifo[0]  # overwrite the oldest
            self.fifo.append(b)
        self.regs[0x3A] |= 0x02  # DMP_INT

    def _emit(self, period):
        pkt = self.make_packet(*self.orientation_deg(), dt=period)
        if self.drop_byte_next > 0:
            self.drop_byte_next -= 1
            pkt = pkt[:-1]
        self._push(pkt)
        self.packets_made += 1

    def force_overflow(self):
        """Knob: fill the FIFO past its size now (as if the host had not read for a while)."""
        p = self.make_packet(*self.orientation_deg())
        while not self.regs[0x3A] & 0x10:
            self._push(p)

    def _update(self):
        if not self.running() or self._next_emit is None:
            return
        now = self.now()
        period = self.dmp_period_s()
        if now - self._next_emit > period * 64:  # long jump: skip ahead (FIFO overflows anyway)
            self._next_emit = now - period * 64
        while self._next_emit <= now + 1e-12:
            if not self.stall:
                self._emit(period)
            self._next_emit += period

    # --- SPI device contract (hil_bench.buses) -------------------------------------------------
    def on_select(self):
        self._update()
        self._sel = True
        self._first = True

    def on_deselect(self):
        self._sel = False

    def exchange(self, data):
        out = bytearray(len(data))
        busy = self.now() < self._busy_until
        for i, b in enumerate(data):
            if self._first:
                self._first = False
                self._addr = b & 0x7F
                self._rd = bool(b & 0x80)
                continue
            if busy:
                self.ignored_accesses += 1
            elif self._rd:
                out[i] = self._read(self._addr)
            else:
                self._write(self._addr, b)
            if self._addr not in (0x74, 0x6F):
                self._addr = (self._addr + 1) & 0x7F
        return bytes(out)
