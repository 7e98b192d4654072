# Byte-level TMC5130A stub for the firmware tests (CPython and MicroPython, allocation-free on
# the transfer path so the driver can run under heap_lock).  Device contract of fakebus.py:
# on_select() / exchange_into(wbuf, rbuf) / on_deselect().
#
# What it models (shared/reference/tmc5130.md, "FS §n"):
#   - 40-bit datagrams, executed on CS rising edge when exactly 5 bytes were shifted (FS §2, §11)
#   - pipelining: reply = SPI_STATUS + the data of the PREVIOUS datagram (register value for a
#     read, the value just written for a write) (FS §2)
#   - GSTAT clears on read (FS §4), RAMP_STAT event bits clear on read / write-1 (FS §6 ⚠)
#   - an XTARGET write clears position_reached; it comes back `reach_after` datagrams later
#     (-1 = never), in both SPI_STATUS bit 5 and RAMP_STAT bit 9 (FS §3, §6)
#   - `stuck` = None or a byte driven on MISO (no response)
# Everything else (DRV_STATUS bits, status byte) is set by the test with set_reg()/status.

IOIN = 0x04
GSTAT = 0x01
XTARGET = 0x2D
RAMP_STAT = 0x35
DRV_STATUS = 0x6F

ST_STANDSTILL = 0x08
ST_POSITION_REACHED = 0x20


class StubTMC5130:
    def __init__(self):
        self.regs = bytearray(128 * 4)     # big-endian words, indexed addr * 4
        self.pending = bytearray(4)
        self.mosi = bytearray(5)
        self.n = 0
        self.status = ST_STANDSTILL | ST_POSITION_REACHED
        self.reach_after = 3
        self.countdown = -1
        self.stuck = None
        self.datagrams = 0
        self.framing_errors = 0
        self.record = False
        self.log = []                      # (mosi bytes, miso bytes) when record is True
        self._miso = bytearray(5)
        self.set_reg(IOIN, 0x11000000)                       # VERSION 0x11 (FS §4)
        self.set_reg(DRV_STATUS, 0x80000000 | (10 << 16))    # stst, CS_ACTUAL = IHOLD
        self.set_reg(RAMP_STAT, 0x0600)                      # position_reached + vzero

    # -- test helpers (allocate freely) --------------------------------------------------------
    def set_reg(self, addr, value):
        value &= 0xFFFFFFFF
        i = addr * 4
        self.regs[i] = (value >> 24) & 0xFF
        self.regs[i + 1] = (value >> 16) & 0xFF
        self.regs[i + 2] = (value >> 8) & 0xFF
        self.regs[i + 3] = value & 0xFF

    def reg(self, addr):
        i = addr * 4
        r = self.regs
        return (r[i] << 24) | (r[i + 1] << 16) | (r[i + 2] << 8) | r[i + 3]

    def sent(self):
        """The MOSI datagrams recorded so far as upper-case hex strings."""
        out = []
        for mosi, miso in self.log:
            out.append("".join("%02X" % b for b in mosi))
        return out

    # -- bus contract ---------------------------------------------------------------------------
    def on_select(self):
        self.n = 0
        m = self._miso
        m[0] = self.status
        m[1] = self.pending[0]
        m[2] = self.pending[1]
        m[3] = self.pending[2]
        m[4] = self.pending[3]

    def exchange_into(self, wbuf, rbuf):
        k = len(wbuf) if wbuf is not None else len(rbuf)
        i = 0
        while i < k:
            n = self.n
            b = wbuf[i] if wbuf is not None else 0
            if rbuf is not None:
                if self.stuck is not None:
                    rbuf[i] = self.stuck
                elif n < 5:
                    rbuf[i] = self._miso[n]
                else:
                    rbuf[i] = self.mosi[(n - 5) % 5]
            if n < 5:
                self.mosi[n] = b
            self.n = n + 1
            i += 1

    def on_deselect(self):
        if self.n != 5:
            if self.n:
                self.framing_errors += 1
            return
        self.datagrams += 1
        if self.record:
            self.log.append((bytes(self.mosi), bytes(self._miso)))
        m = self.mosi
        addr = m[0] & 0x7F
        i = addr * 4
        r = self.regs
        p = self.pending
        if m[0] & 0x80:
            if addr == RAMP_STAT:
                r[i + 3] &= ~(m[4] & 0xC0)           # write-1-to-clear events
            elif addr != GSTAT:
                r[i] = m[1]
                r[i + 1] = m[2]
                r[i + 2] = m[3]
                r[i + 3] = m[4]
            p[0] = m[1]
            p[1] = m[2]
            p[2] = m[3]
            p[3] = m[4]
            if addr == XTARGET:
                self.status &= ~ST_POSITION_REACHED
                r[RAMP_STAT * 4 + 2] &= ~0x02
                self.countdown = self.reach_after
        else:
            p[0] = r[i]
            p[1] = r[i + 1]
            p[2] = r[i + 2]
            p[3] = r[i + 3]
            if addr == GSTAT:
                r[i + 3] = 0
                self.status &= ~0x03
            elif addr == RAMP_STAT:
                r[i + 3] &= ~0xC0                    # event bits clear on read
        if self.countdown > 0:
            self.countdown -= 1
        if self.countdown == 0:
            self.countdown = -1
            self.status |= ST_POSITION_REACHED
            r[RAMP_STAT * 4 + 2] |= 0x02
