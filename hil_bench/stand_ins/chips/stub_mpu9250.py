# Byte-level MPU-9250 + DMP stand-in for firmware tests (CPython and MicroPython).
#
# Follows shared/reference/mpu9250_dmp.md: first byte = R/W bit + address, then data with
# auto-increment except FIFO_R_W (0x74) and MEM_R_W (0x6F) which stream (§1); H_RESET defaults
# (§9); memory port BANK_SEL/MEM_START_ADDR/MEM_R_W with 256-byte banks (§3); FIFO_COUNT latched
# by reading COUNTH; FIFO of 512/1024 bytes (ACCEL_CONFIG2 bits 7..6) dropping the oldest bytes
# and setting INT_STATUS.FIFO_OFLOW on overflow (§2); FIFO_RST / DMP_RST in USER_CTRL.
# No notion of time: the test pushes packets with push() (the full twin with a clock and the
# plant is hil_bench/devices/mpu9250.py).  Every method used on the bus path, and push(), is
# allocation-free.
#
# The stub refuses to accept packets (push() returns 0) until the DMP is running: all 3062 image
# bytes written and read back since their last write, PRGM_START = 0x0400 written after that,
# USER_CTRL.DMP_EN and FIFO_EN set.  Knobs: .who (WHO_AM_I value), .corrupt_mem_at (a memory
# address whose writes are stored bit-inverted -> read-back mismatch).

IMAGE_SIZE = 3062
_MEM_SIZE = 3072


class StubMPU9250:
    def __init__(self):
        self.who = 0x71
        self.mem = bytearray(_MEM_SIZE)
        self.written = bytearray(_MEM_SIZE)    # 1 = written, 2 = written and read back
        self.fifo = bytearray(4096)
        self.regs = bytearray(128)
        self.corrupt_mem_at = -1
        self.bank_crossings = 0
        self.h_resets = 0
        self.fifo_resets = 0
        self.dmp_resets = 0
        self.image_verified = 0
        self.pops = 0          # FIFO bytes read out (the bench's cost model counts them)
        self._reset_regs()
        self._wrapped = 0
        self._first = 0
        self._addr = 0
        self._read = 0

    def _reset_regs(self):
        r = self.regs
        i = 0
        while i < 128:
            r[i] = 0
            i += 1
        r[0x6B] = 0x01
        self._head = 0
        self._n = 0
        self._latched = 0
        self.prgm_start = -1

    # --- helpers for tests ---------------------------------------------------------------------
    def fifo_size(self):
        s = self.regs[0x1D] & 0xC0
        if s == 0x40:
            return 1024
        if s == 0x80:
            return 2048
        if s == 0xC0:
            return 4096
        return 512

    def running(self):
        return (self.image_verified and self.prgm_start == 0x0400
                and (self.regs[0x6A] & 0xC0) == 0xC0)

    def push(self, pkt, n=-1):
        """Append n bytes of pkt to the FIFO as the DMP would; 0 if the DMP is not running."""
        if not self.running():
            return 0
        if n < 0:
            n = len(pkt)
        size = self.fifo_size()
        i = 0
        while i < n:
            if self._n >= size:  # overwrite oldest (CONFIG.FIFO_MODE = 0)
                self._head = (self._head + 1) % size
                self._n -= 1
                self.regs[0x3A] |= 0x10
            self.fifo[(self._head + self._n) % size] = pkt[i]
            self._n += 1
            i += 1
        self.regs[0x3A] |= 0x02  # DMP_INT
        return 1

    def fifo_level(self):
        return self._n

    # --- SPI device contract (hil_bench/stand_ins/chips/fakebus.py) ---------------------------------------
    def on_select(self):
        self._first = 1
        self._wrapped = 0

    def on_deselect(self):
        self._first = 0

    def exchange_into(self, wbuf, rbuf):
        n = len(rbuf) if wbuf is None else len(wbuf)
        i = 0
        while i < n:
            b = 0 if wbuf is None else wbuf[i]
            out = 0
            if self._first:
                self._first = 0
                self._addr = b & 0x7F
                self._read = b & 0x80
            elif self._read:
                out = self._rd(self._addr)
                self._next()
            else:
                self._wr(self._addr, b)
                self._next()
            if rbuf is not None:
                rbuf[i] = out
            i += 1

    def _next(self):
        a = self._addr
        if a != 0x74 and a != 0x6F:
            self._addr = (a + 1) & 0x7F

    def _mem_step(self):
        if self._wrapped:
            self.bank_crossings += 1  # a byte accessed after wrapping: burst crossed a bank
            self._wrapped = 0
        off = self.regs[0x6E] + 1
        if off > 0xFF:
            off = 0
            self._wrapped = 1  # the real part wraps inside the bank
        self.regs[0x6E] = off

    def _rd(self, a):
        if a == 0x75:
            return self.who
        if a == 0x72:
            self._latched = self._n
            return (self._n >> 8) & 0x1F
        if a == 0x73:
            return self._latched & 0xFF
        if a == 0x74:
            if self._n == 0:
                return 0
            self.pops += 1
            size = self.fifo_size()
            v = self.fifo[self._head]
            self._head = (self._head + 1) % size
            self._n -= 1
            return v
        if a == 0x3A:
            v = self.regs[0x3A]
            self.regs[0x3A] = 0
            return v
        if a == 0x6F:
            m = (self.regs[0x6D] << 8) | self.regs[0x6E]
            v = 0
            if m < _MEM_SIZE:
                v = self.mem[m]
                if self.written[m]:
                    self.written[m] = 2
            self._mem_step()
            return v
        return self.regs[a]

    def _wr(self, a, v):
        if a == 0x6B:
            if v & 0x80:
                self.h_resets += 1
                self._reset_regs()
                return
        elif a == 0x6A:
            if v & 0x04:
                self._head = 0
                self._n = 0
                self.fifo_resets += 1
            if v & 0x08:
                self.dmp_resets += 1
            v &= ~0x0D  # reset bits self-clear
        elif a == 0x6F:
            m = (self.regs[0x6D] << 8) | self.regs[0x6E]
            if m < _MEM_SIZE and not (self.regs[0x6B] & 0x40):
                self.mem[m] = (v ^ 0xFF) if m == self.corrupt_mem_at else v
                self.written[m] = 1
            self._mem_step()
            return
        elif a == 0x71:
            self.regs[0x71] = v
            self.prgm_start = (self.regs[0x70] << 8) | v
            self.image_verified = 1
            i = 0
            while i < IMAGE_SIZE:
                if self.written[i] != 2:
                    self.image_verified = 0
                    break
                i += 1
            return
        self.regs[a] = v
