# Byte-level AS5048A stand-in for firmware tests (CPython and MicroPython, allocation-free).
#
# Follows shared/reference/as5048a.md: 16-bit frames, even parity, one-frame-late answers
# (§4), error register cleared by reading (§6), DIAG/AGC and magnitude registers (§5/§7),
# write-command + data-frame sequence.  Set `.angle` (14-bit count) directly; the stub has no
# notion of time or noise (hil_bench/devices/as5048a.py is the full twin).
#
# Knobs: `.flip_next` XOR mask applied to the next MISO word; `.mosi_flip_next` XOR mask applied
# to the next received command (the device then sees a parity error); `.line` LINE_OK /
# LINE_HIGH / LINE_LOW (MISO disconnected); `.diag`, `.magnitude`, `.err` registers.
# `.log` is a ring of the last 64 MOSI words (`.nlog` counts frames) for sequence checks.
from array import array

LINE_OK = 0
LINE_HIGH = 1
LINE_LOW = 2


def _parity(w):
    w ^= w >> 8
    w ^= w >> 4
    w ^= w >> 2
    w ^= w >> 1
    return w & 1


class StubAS5048A:
    def __init__(self, angle=0):
        self.angle = angle
        self.diag = 0x0180          # AGC 0x80, OCF 1 (FS §10 example)
        self.magnitude = 0x0F00
        self.err = 0
        self.zero_hi = 0
        self.zero_lo = 0
        self.prog = 0
        self.pending = 0            # data of the next answer
        self.write_addr = -1        # >= 0: the next frame is the data frame of a write
        self.flip_next = 0
        self.mosi_flip_next = 0
        self.line = LINE_OK
        self.log = array("H", [0] * 64)
        self.nlog = 0
        self._reg = 0               # 16-bit shift register
        self._bits = 0

    def _word(self):
        w = self.pending & 0x3FFF
        if self.err:
            w |= 0x4000
        if _parity(w):
            w |= 0x8000
        return w

    def on_select(self):
        w = self._word() ^ self.flip_next
        self.flip_next = 0
        if self.line == LINE_HIGH:
            w = 0xFFFF
        elif self.line == LINE_LOW:
            w = 0
        self._reg = w
        self._bits = 0

    def exchange_into(self, wbuf, rbuf):
        n = len(rbuf) if wbuf is None else len(wbuf)
        i = 0
        while i < n:
            b = 0 if wbuf is None else wbuf[i]
            if rbuf is not None:
                rbuf[i] = (self._reg >> 8) & 0xFF
            self._reg = ((self._reg << 8) | b) & 0xFFFF
            self._bits += 8
            i += 1

    def on_deselect(self):
        if self._bits != 16:
            self.err |= 1  # framing error: frame ignored
            return
        cmd = self._reg ^ self.mosi_flip_next
        self.mosi_flip_next = 0
        self.log[self.nlog & 63] = cmd
        self.nlog += 1
        if _parity(cmd):
            self.err |= 4  # parity error: not executed
            return
        if self.write_addr >= 0:
            a = self.write_addr
            self.write_addr = -1
            self._store(a, cmd & 0x3FFF)
            self.pending = self._load(a)
            return
        addr = cmd & 0x3FFF
        if addr == 0:
            self.pending = 0
        elif cmd & 0x4000:
            self.pending = self._load(addr)
            if addr == 1:
                self.err = 0  # reading the error register clears it (and EF)
        elif addr in (3, 0x16, 0x17):
            self.pending = self._load(addr)  # old content shows during the data frame
            self.write_addr = addr
        else:
            self.err |= 2
            self.pending = 0

    def _load(self, a):
        if a == 0x3FFF:
            return self.angle
        if a == 0x3FFD:
            return self.diag
        if a == 0x3FFE:
            return self.magnitude
        if a == 1:
            return self.err
        if a == 3:
            return self.prog
        if a == 0x16:
            return self.zero_hi
        if a == 0x17:
            return self.zero_lo
        self.err |= 2
        return 0

    def _store(self, a, v):
        if a == 3:
            self.prog = v
        elif a == 0x16:
            self.zero_hi = v & 0xFF
        elif a == 0x17:
            self.zero_lo = v & 0x3F

    def last_mosi(self, k):
        """The k-th most recent MOSI word (k = 1: the last frame)."""
        return self.log[(self.nlog - k) & 63]
