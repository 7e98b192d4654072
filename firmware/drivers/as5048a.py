# AS5048A 14-bit magnetic rotary encoder on SPI (mode 1, 16-bit frames, even parity).
#
# Wire authority: shared/reference/as5048a.md (cited as "FS §n").  Seed §3 (Encoders): four of
# these measure both hips and both knees.  Design notes and the frame budget are in
# docs/drivers/as5048a.md.
#
# read() is tick code: no allocation, ints only, never raises.  Each normal call costs ONE
# 16-bit frame: it sends "read angle" (0xFFFF) and receives the angle addressed by the previous
# call's frame (FS §4 pipelining), so the value is one tick old.  Extra frames are spent only when
# the pipeline is not primed, on an interleaved diagnostics read, on a parity retry and on
# error-flag recovery (at most 7 frames in the worst case).
from array import array

from firmware.compat import const
from firmware import kernels as _K
from firmware.fixed import counts_to_mdeg

# Command words (FS §10, parity included).
CMD_NOP = const(0x0000)
CMD_READ_ANGLE = const(0xFFFF)
CMD_READ_DIAG = const(0x7FFD)
CMD_READ_MAGNITUDE = const(0x7FFE)
CMD_READ_ERROR = const(0x4001)  # reading the error register clears it and EF (FS §6)

# Register addresses (FS §5).
REG_NOP = const(0x0000)
REG_ERROR = const(0x0001)
REG_PROG = const(0x0003)
REG_ZERO_HI = const(0x0016)
REG_ZERO_LO = const(0x0017)
REG_DIAG = const(0x3FFD)
REG_MAGNITUDE = const(0x3FFE)
REG_ANGLE = const(0x3FFF)

# Response word fields (FS §3).
_PAR = const(0x8000)
_EF = const(0x4000)
_DATA = const(0x3FFF)
# Error register bits (FS §5/§6); anything else set in its answer means the line is broken.
ERR_FRAMING = const(0x0001)
ERR_COMMAND = const(0x0002)
ERR_PARITY = const(0x0004)
_ERR_UNDEFINED = const(0x3FF8)
# Diagnostics register bits (FS §7).
DIAG_AGC_MASK = const(0x00FF)
DIAG_OCF = const(0x0100)
DIAG_COF = const(0x0200)
DIAG_COMP_LOW = const(0x0400)   # field too strong
DIAG_COMP_HIGH = const(0x0800)  # field too weak

# .flags bits.  "Per call" bits describe the most recent read(); diag bits are latched from the
# most recent diagnostics read (interleaved by read() or done by diagnose()).
F_PARITY = const(0x0001)             # per call: a response failed even parity
F_ERROR_FLAG = const(0x0002)         # per call: a response carried EF = 1 (error register read)
F_LINE = const(0x0004)               # per call: impossible answer (MISO stuck high / floating)
F_STALE = const(0x0008)              # no good angle for more than STALE_AFTER calls
F_FROZEN = const(0x0010)             # the same count FROZEN_AFTER times in a row (stuck sensor?)
F_BUSY = const(0x0020)               # per call: skipped, diagnose() owned the bus
F_DIAG_OCF = const(0x0100)           # offset compensation not finished: angle invalid
F_DIAG_COF = const(0x0200)           # CORDIC overflow: angle invalid (magnet lost)
F_DIAG_MAGNET_HIGH = const(0x0400)   # Comp Low: field too strong (warning)
F_DIAG_MAGNET_LOW = const(0x0800)    # Comp High: field too weak (warning)
F_NO_DIAG = const(0x1000)            # no diagnostics word read yet: validity of angles unknown
_PER_CALL = const(0x0027)            # F_PARITY | F_ERROR_FLAG | F_LINE | F_BUSY
_DIAG_FLAGS = const(0x1F00)
_DIAG_INVALID = const(0x1300)        # F_DIAG_OCF | F_DIAG_COF | F_NO_DIAG: angle not usable

STALE_AFTER = const(5)       # calls (= ms at 1 kHz) without a good angle before F_STALE
FROZEN_AFTER = const(500)    # identical counts in a row before F_FROZEN (0.5 s at 1 kHz)
DIAG_PERIOD = const(50)      # default: interleave a DIAG read every 50 calls (+1 frame, 2 %)
_AGE_CAP = const(0x3FFFFFF)


def parity_ok(w):
    """True when the 16-bit word has an even number of 1 bits (FS §2)."""
    w ^= w >> 8
    w ^= w >> 4
    w ^= w >> 2
    w ^= w >> 1
    return (w & 1) == 0


# The viper kernel (firmware/kernels.py) where the runtime has it; parity_ok_plain stays the
# reference (test_kernels.py: both agree on all 65536 words).
parity_ok_plain = parity_ok
if _K.parity_even is not None:
    parity_ok = _K.parity_even


def counts_mdeg_plain(c, zero, sign):
    """angle_mdeg() of count c >= 0: fixed.counts_to_mdeg(c, zero) written out, negated for
    sign < 0 (except -180000, which has no positive twin in [-180000, 180000)).  Plain twin of
    kernels.counts_mdeg; test_as5048a checks it against counts_to_mdeg for every count."""
    d = c - zero
    if d >= 8192:
        d -= 16384
    elif d < -8192:
        d += 16384
    p = d * 5625                  # (count - zero) * 360000 / 16384 = * 5625 / 256
    if p >= 0:
        a = (p >> 8) + ((p >> 7) & 1)
    else:
        p = -p
        a = -((p >> 8) + ((p >> 7) & 1))
    if sign < 0 and a != -180000:
        a = -a
    return a


counts_mdeg = _K.counts_mdeg or counts_mdeg_plain

# The driver's state in one array("i") (AS5048A._s), so that the tick's common path is one
# kernel call over it (enc_read) instead of a dozen attribute loads and stores.  The public names
# (.flags, .count, .mdeg, .age, .zero, .sign, .frozen_events) read these words through
# __getattr__; they are read-only (write the word, or use set_zero()).  The tick side reads the
# words directly (firmware/hw.py: e._s[S_MDEG], e._s[S_FLAGS]).
S_FLAGS = const(0)      # .flags (F_* bits)
S_COUNT = const(1)      # .count: last good 14-bit count, -1 = none yet
S_MDEG = const(2)       # .mdeg: angle_mdeg() of the last good count, kept by read()/set_zero()
S_AGE = const(3)        # .age: calls since the last good count (capped at _AGE_CAP)
S_LEFT = const(4)       # calls left before the next interleaved DIAG read (0: this one)
S_PRIMED = const(5)     # 1 when the last frame sent was CMD_READ_ANGLE
S_BUSY = const(6)       # set by diagnose() while it owns the bus
S_SAME = const(7)       # identical counts in a row (up to FROZEN_AFTER)
S_ZERO = const(8)       # .zero: software zero count
S_SIGN = const(9)       # .sign: +1 or -1
S_FROZEN = const(10)    # .frozen_events: transitions into F_FROZEN
S_WORDS = const(11)
_NO_DIAG_LEFT = const(0x3FFFFFFF)   # S_LEFT with diag_period 0: no DIAG read due
_STATE_NAMES = {"flags": S_FLAGS, "count": S_COUNT, "mdeg": S_MDEG, "age": S_AGE,
                "zero": S_ZERO, "sign": S_SIGN, "frozen_events": S_FROZEN}

# enc_read() results besides a count 1..16383
R_FAILED = const(-1)    # no valid angle this call (a diag bit says the angle is invalid)
R_FULL = const(-2)      # busy, not primed or a DIAG read due: read() takes its full path
R_BAD_WORD = const(-3)  # the answer in rx failed parity, carries EF or is count 0: recovery


def enc_read_plain(s, rx, bus):
    """The common path of AS5048A.read() over its state words s (S_*): one READ_ANGLE frame
    on bus = (cs.value, spi.write_readinto, READ_ANGLE frame bytes, rx), the answer's parity,
    EF and data bits, the FS §7 validity rule, the frozen check, count -> mdeg, age and the
    stale bit.  Returns the count 1..16383, or R_FAILED, R_FULL (no frame sent), R_BAD_WORD
    (the word is left in rx).  Plain twin of kernels.enc_read (test_kernels: bit for bit)."""
    f = s[S_FLAGS] & ~_PER_CALL
    s[S_FLAGS] = f
    left = s[S_LEFT] - 1
    if s[S_BUSY] != 0 or s[S_PRIMED] == 0 or left < 0:
        return R_FULL
    s[S_LEFT] = left
    cs = bus[0]
    cs(0)
    bus[1](bus[2], bus[3])
    cs(1)
    w = (rx[0] << 8) | rx[1]
    p = w ^ (w >> 8)
    p ^= p >> 4
    p ^= p >> 2
    p ^= p >> 1
    c = w & _DATA
    if p & 1 or w & _EF or c == 0:
        # a bad word (parity, EF: recovery frames) or count 0 (the stuck-low check)
        return R_BAD_WORD
    if f & _DIAG_INVALID:
        # FS §7 validity rule: OCF = 1 and COF = 0 required (AS5048A._fail, written out)
        a = s[S_AGE]
        if a < _AGE_CAP:
            a += 1
            s[S_AGE] = a
        if a > STALE_AFTER:
            f |= F_STALE
        s[S_FLAGS] = f
        return R_FAILED
    if c == s[S_COUNT]:
        n = s[S_SAME]
        if n < FROZEN_AFTER:
            n += 1
            s[S_SAME] = n
            if n == FROZEN_AFTER:
                s[S_FROZEN] += 1
                f |= F_FROZEN
    else:
        s[S_SAME] = 0
        f &= ~F_FROZEN
        s[S_COUNT] = c
        s[S_MDEG] = counts_mdeg_plain(c, s[S_ZERO], s[S_SIGN])   # once per new count
    s[S_AGE] = 0
    s[S_FLAGS] = f & ~F_STALE
    return c


enc_read = _K.enc_read or enc_read_plain


def command(addr, read):
    """Command word for `addr` (R/W bit 1 = read) with the even-parity bit (FS §2)."""
    w = (addr & _DATA) | (0x4000 if read else 0)
    if not parity_ok(w):
        w |= _PAR
    return w


class AS5048A:
    def __init__(self, spi, cs, diag_period=DIAG_PERIOD):
        self._cs = cs.value          # bound methods stored once (no per-tick allocation)
        self._wr = spi.write_readinto
        self._tx = bytearray(2)
        self._rx = bytearray(2)
        # what enc_read() needs to send a READ_ANGLE frame (the frame bytes are never written)
        self._bus = (self._cs, self._wr, bytearray(b"\xff\xff"), self._rx)
        cs.value(1)
        s = array("i", [0] * S_WORDS)
        self._s = s
        # 0 disables the interleaved DIAG read; fixed after construction (with 0, _read_full
        # parks S_LEFT at _NO_DIAG_LEFT)
        self.diag_period = diag_period
        s[S_LEFT] = 0                   # 0 -> next read() interleaves a DIAG read
        s[S_COUNT] = -1
        s[S_FLAGS] = F_NO_DIAG
        s[S_SIGN] = 1
        self.parity_errors = 0          # MISO words failing parity
        self.ef_events = 0              # responses with EF = 1
        self.framing_errors = 0         # framing errors reported by the device (error bit 0)
        self.command_errors = 0         # "command invalid" reported by the device (bit 1)
        self.mosi_parity_errors = 0     # parity errors the device saw in our frames (bit 2)
        self.line_faults = 0            # impossible answers (stuck/floating MISO)
        self.diag_faults = 0            # diagnostics reads with OCF = 0 or COF = 1
        self.busy_skips = 0             # read() calls skipped because diagnose() held the bus
        self.last_error = 0             # last error-register bits read
        self.diag = -1                  # last diagnostics word (bits 13..0), -1 = none
        self.agc = -1
        self.magnitude = -1

    def __getattr__(self, name):
        # Only called for names that are no instance attribute: the state words' public names
        # (_STATE_NAMES).  Not for the tick, which reads self._s itself.
        i = _STATE_NAMES.get(name)
        if i is None:
            raise AttributeError(name)
        return self._s[i]

    # --- bus -----------------------------------------------------------------------------------
    def _xfer(self, cmd):
        """One 16-bit frame: send `cmd`, return the MISO word (answer to the previous frame)."""
        tx = self._tx
        rx = self._rx
        tx[0] = cmd >> 8
        tx[1] = cmd & 0xFF
        self._cs(0)
        self._wr(tx, rx)
        self._cs(1)
        return (rx[0] << 8) | rx[1]

    def _apply_diag(self, d):
        d &= _DATA
        self.diag = d
        self.agc = d & DIAG_AGC_MASK
        s = self._s
        f = s[S_FLAGS] & ~_DIAG_FLAGS
        if not d & DIAG_OCF:
            f |= F_DIAG_OCF
        if d & DIAG_COF:
            f |= F_DIAG_COF
        if d & DIAG_COMP_LOW:
            f |= F_DIAG_MAGNET_HIGH
        if d & DIAG_COMP_HIGH:
            f |= F_DIAG_MAGNET_LOW
        if f & (F_DIAG_OCF | F_DIAG_COF):
            self.diag_faults += 1
        s[S_FLAGS] = f

    def _diag_frames(self):
        """Two frames: READ_DIAG, then READ_ANGLE (whose answer is the DIAG word).

        Returns the first frame's answer (the register addressed by the previous frame) and
        leaves the pipeline primed with an angle read.  EF in the DIAG answer is left for the
        angle path to handle (EF stays set until the error register is read).
        """
        # (the two _xfer() calls written out: the DIAG read is the tick's slot-9 work, 10.13)
        tx = self._tx
        rx = self._rx
        cs = self._cs
        wr = self._wr
        tx[0] = CMD_READ_DIAG >> 8
        tx[1] = CMD_READ_DIAG & 0xFF
        cs(0)
        wr(tx, rx)
        cs(1)
        w = (rx[0] << 8) | rx[1]
        tx[0] = CMD_READ_ANGLE >> 8
        tx[1] = CMD_READ_ANGLE & 0xFF
        cs(0)
        wr(tx, rx)
        cs(1)
        d = (rx[0] << 8) | rx[1]
        self._s[S_PRIMED] = 1
        if not parity_ok(d):
            self.parity_errors += 1
            self._s[S_FLAGS] |= F_PARITY
        elif not d & _EF:
            self._apply_diag(d)
        return w

    def _clear_error(self):
        """EF was seen: read (and so clear) the error register, FS §6 / §10 sequence.

        Sends 0x4001 then 0xFFFF: the second frame's answer is the error register and the
        pipeline is left primed with an angle read.  Returns False if the answer is impossible.
        """
        s = self._s
        self.ef_events += 1
        s[S_FLAGS] |= F_ERROR_FLAG
        self._xfer(CMD_READ_ERROR)
        e = self._xfer(CMD_READ_ANGLE)
        s[S_PRIMED] = 1
        if not parity_ok(e):
            self.parity_errors += 1
            s[S_FLAGS] |= F_PARITY
            return True  # the read still cleared the register; retry the angle
        if e & _ERR_UNDEFINED:
            self.line_faults += 1
            s[S_FLAGS] |= F_LINE
            return False
        e &= 7
        self.last_error = e
        if e & ERR_FRAMING:
            self.framing_errors += 1
        if e & ERR_COMMAND:
            self.command_errors += 1
        if e & ERR_PARITY:
            self.mosi_parity_errors += 1
        return True

    # --- tick ----------------------------------------------------------------------------------
    def read(self):
        """Angle count 0..16383, or -1 if no valid angle was obtained this call (tick-safe)."""
        # The tick's common path (2-4 encoders per tick): one READ_ANGLE frame, its answer
        # checked, the frozen check and the mdeg update, all in one kernel call (enc_read).
        c = enc_read(self._s, self._rx, self._bus)
        if c >= R_FAILED:
            return c
        return self.resume(c)

    def resume(self, c):
        """The rest of a read whose common path (enc_read, or hw.read_fold) returned c =
        R_FULL (no frame sent) or R_BAD_WORD (the answer in rx needs the recovery path)."""
        if c == R_FULL:
            return self._read_full()
        rx = self._rx
        return self._read_word((rx[0] << 8) | rx[1], 0)

    def _read_full(self):
        """read() when the pipeline is not primed, diagnose() holds the bus, or a DIAG read
        is due (enc_read cleared the per-call flags and sent no frame)."""
        s = self._s
        if s[S_BUSY]:
            self.busy_skips += 1
            s[S_FLAGS] |= F_BUSY
            return self._fail()
        if not s[S_PRIMED]:
            self._xfer(CMD_READ_ANGLE)  # first answer after another command is stale (FS §4)
            s[S_PRIMED] = 1
        diag_done = 0
        left = s[S_LEFT] - 1
        if self.diag_period > 0 and left < 0:
            s[S_LEFT] = self.diag_period - 1
            w = self._diag_frames()  # the angle addressed last call
            diag_done = 1
        else:
            # no DIAG read due; with diag_period 0 none ever is, so the next calls take the
            # common path (the same frame and checks as this one)
            s[S_LEFT] = left if self.diag_period > 0 else _NO_DIAG_LEFT
            w = self._xfer(CMD_READ_ANGLE)
        return self._read_word(w, diag_done)

    def _read_word(self, w, diag_done):
        s = self._s
        tries = 0
        while True:
            if not parity_ok(w):
                self.parity_errors += 1
                s[S_FLAGS] |= F_PARITY
            elif w & _EF:
                if not self._clear_error():
                    return self._fail()
            else:
                break
            tries += 1
            if tries > 1:
                return self._fail()
            w = self._xfer(CMD_READ_ANGLE)  # one fresh frame to recover within this call
        c = w & _DATA
        if c == 0 and not diag_done:
            # MISO stuck low reads as a perfect "angle 0" (parity even, EF 0).  A real count of
            # exactly 0 is rare, so confirm it with a DIAG read (OCF = 0 on a dead line).
            self._diag_frames()
        if s[S_FLAGS] & _DIAG_INVALID:
            return self._fail()  # FS §7 validity rule: OCF = 1 and COF = 0 required
        if c == s[S_COUNT]:
            if s[S_SAME] < FROZEN_AFTER:
                s[S_SAME] += 1
                if s[S_SAME] == FROZEN_AFTER:
                    s[S_FROZEN] += 1
                    s[S_FLAGS] |= F_FROZEN
        else:
            s[S_SAME] = 0
            s[S_FLAGS] &= ~F_FROZEN
            s[S_COUNT] = c
            self._update_mdeg()         # precomputed once per new count, not per use
        s[S_AGE] = 0
        s[S_FLAGS] &= ~F_STALE
        return c

    def stagger(self, calls):
        """Put the next interleaved DIAG read `calls` calls later (background, before the
        tick runs): the hardware layer spreads the encoders' DIAG frames over different ticks
        so that no tick pays for two of them."""
        if self.diag_period > 0:
            self._s[S_LEFT] = calls % self.diag_period

    def _fail(self):
        s = self._s
        if s[S_AGE] < _AGE_CAP:
            s[S_AGE] += 1
        if s[S_AGE] > STALE_AFTER:
            s[S_FLAGS] |= F_STALE
        return -1

    # --- background ----------------------------------------------------------------------------
    def diagnose(self):
        """Read DIAG/AGC and magnitude now (background / start-up); returns the DIAG word or -1.

        Owns the bus for 3 frames; a read() that preempts it (hard-timer tick) skips its frame
        and sets F_BUSY instead of corrupting the pipeline.  Leaves the pipeline primed.
        """
        s = self._s
        s[S_BUSY] = 1
        self._xfer(CMD_READ_DIAG)
        d = self._xfer(CMD_READ_MAGNITUDE)
        m = self._xfer(CMD_READ_ANGLE)
        s[S_PRIMED] = 1
        s[S_BUSY] = 0
        if parity_ok(m) and not m & _EF:
            self.magnitude = m & _DATA
        if not parity_ok(d):
            self.parity_errors += 1
            return -1
        if d & _EF:
            return -1  # the next read() clears the error register; diagnose again later
        self._apply_diag(d)
        return d & _DATA

    def set_zero(self, count, sign=1):
        """Software zero: angle_mdeg() is (count - zero) * sign in mdeg (never burns OTP)."""
        s = self._s
        s[S_ZERO] = count & _DATA
        s[S_SIGN] = -1 if sign < 0 else 1
        self._update_mdeg()

    def angle_mdeg(self):
        """Last good angle in mdeg relative to the zero, wrapped to [-180000, 180000).  read()
        and set_zero() keep the same value in the state word S_MDEG (.mdeg), which the tick
        reads."""
        s = self._s
        if s[S_COUNT] < 0:
            return 0
        a = counts_to_mdeg(s[S_COUNT], s[S_ZERO])
        if s[S_SIGN] < 0 and a != -180000:
            a = -a
        return a

    def _update_mdeg(self):
        s = self._s
        c = s[S_COUNT]
        s[S_MDEG] = counts_mdeg(c, s[S_ZERO], s[S_SIGN]) if c >= 0 else 0
