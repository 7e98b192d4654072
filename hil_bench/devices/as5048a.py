"""Wire-level twin of the ams AS5048A 14-bit magnetic encoder (SPI, 16-bit frames).

Authority: shared/reference/as5048a.md ("FS §n").  The twin plugs into hil_bench.buses.SPI:

    twin = AS5048ATwin(angle=lambda: plant.hip_deg(LEFT), clock=scheduler.now_s, seed=1)
    spi.attach(cs_pin, twin)

Plant interface: ``angle`` is either a callable returning the true joint/shaft angle in degrees or
a number; with a number the twin reads its ``angle_deg`` attribute (settable).  The angle is
sampled at the CSn rising edge that ends an angle-read command (FS §4 ⚠), quantised to 16384
counts, offset by the zero-position registers and given Gaussian noise of ``noise_lsb`` counts.

Time: pass ``clock`` (a callable returning seconds) or call ``advance(dt_s)``; time only matters
for OCF, which stays 0 for ``ocf_delay_s`` after power-up (FS §7/§11).

Byte level: a 16-bit shift register per CSn-low window.  Each byte clocked shifts the answer's
next byte out on MISO and a MOSI byte in.  At CSn rising edge: bit count != 16 -> framing error
(frame ignored); command with odd parity -> parity error, not executed (FS §6 ⚠); otherwise the
command is executed and the *next* frame's answer is loaded (FS §4).  EF (bit 14 of every answer)
is the OR of the error register bits; reading 0x0001 returns and clears them.

Fault-injection knobs (attributes, change any time):
  miso_flip_rate   probability per frame that one MISO bit is flipped (host sees a parity error)
  mosi_flip_rate   probability per frame that one received command bit is flipped (device
                   parity error -> EF)
  glitch_rate      probability per frame that the device counts a wrong number of clocks
                   (framing error -> EF, frame ignored)
  stuck_count      None or a 14-bit value the angle register returns forever (frozen sensor)
  field            magnet field strength, 1.0 nominal.  AGC = 128 - 64*log2(field) clamped to
                   0..255; AGC 0 -> Comp Low (too strong), AGC 255 -> Comp High (too weak);
                   field < 0.1 -> magnet lost: COF = 1, angle held at the last valid value,
                   magnitude ~0.  ``magnet_lost = True`` is a shortcut for field 0.
  stuck_ef         True: EF stays 1 and the error register keeps reporting ``stuck_ef_bits``
  disconnect       None, "high" (MISO reads 0xFFFF) or "low" (MISO reads 0x0000)
  ocf_delay_s      OCF = 0 for this long after power-up / power_cycle()
Counters: frames, framing_errors, parity_errors (device-side), command_errors, burn_attempts.
"""

import math
import random

_PAR = 0x8000
_EF = 0x4000
_DATA = 0x3FFF

REG_NOP = 0x0000
REG_ERROR = 0x0001
REG_PROG = 0x0003
REG_ZERO_HI = 0x0016
REG_ZERO_LO = 0x0017
REG_DIAG = 0x3FFD
REG_MAGNITUDE = 0x3FFE
REG_ANGLE = 0x3FFF
_WRITABLE = (REG_PROG, REG_ZERO_HI, REG_ZERO_LO)
_READABLE = (REG_ERROR, REG_PROG, REG_ZERO_HI, REG_ZERO_LO, REG_DIAG, REG_MAGNITUDE, REG_ANGLE)


def parity_bit(w):
    """1 if the word has an odd number of ones (so PAR must be set to make it even)."""
    return (w & 0xFFFF).bit_count() & 1


def with_parity(w):
    w &= 0x7FFF
    return w | (_PAR if parity_bit(w) else 0)


class AS5048ATwin:
    COUNTS = 16384

    def __init__(self, angle=0.0, clock=None, seed=0, noise_lsb=0.5, ocf_delay_s=0.0,
                 record=False):
        self._angle_fn = angle if callable(angle) else None
        self.angle_deg = 0.0 if callable(angle) else float(angle)
        self._clock = clock
        self._t = 0.0
        self.rng = random.Random(seed)
        self.noise_lsb = noise_lsb
        self.ocf_delay_s = ocf_delay_s
        # knobs
        self.miso_flip_rate = 0.0
        self.mosi_flip_rate = 0.0
        self.glitch_rate = 0.0
        self.stuck_count = None
        self.field = 1.0
        self.magnet_lost = False
        self.stuck_ef = False
        self.stuck_ef_bits = 0x0004
        self.disconnect = None
        # counters
        self.frames = 0
        self.framing_errors = 0
        self.parity_errors = 0
        self.command_errors = 0
        self.miso_flips = 0
        self.burn_attempts = 0
        self.record = [] if record else None  # (mosi_word, miso_word) per frame
        self.power_cycle()

    # --- time and plant ------------------------------------------------------------------------
    def now(self):
        return self._clock() if self._clock is not None else self._t

    def advance(self, dt_s):
        self._t += dt_s

    def power_cycle(self):
        """Power-up state: registers cleared, unburnt zero lost (FS §9 ⚠), OCF restarts."""
        self._t_power = self.now()
        self.err = 0
        self.zero_hi = 0
        self.zero_lo = 0
        self.prog = 0
        self.burned = False
        self.pending = 0
        self.write_addr = None
        self.last_valid = None
        self._shift = 0
        self._bits = 0
        self._miso = 0

    def true_angle_deg(self):
        return float(self._angle_fn()) if self._angle_fn is not None else float(self.angle_deg)

    def _lost(self):
        return self.magnet_lost or self.field < 0.1

    def agc(self):
        if self._lost():
            return 255
        return max(0, min(255, int(round(128 - 64 * math.log2(self.field)))))

    def _ocf(self):
        """Offset compensation finished (FS §7/§11)."""
        return self.now() - self._t_power >= self.ocf_delay_s

    def diag_word(self):
        agc = self.agc()
        d = agc
        if self._ocf():
            d |= 0x0100  # OCF
        if self._lost():
            d |= 0x0200  # COF
        if agc == 0:
            d |= 0x0400  # Comp Low: too strong
        if agc == 255:
            d |= 0x0800  # Comp High: too weak
        return d

    def magnitude(self):
        if self._lost():
            return self.rng.randrange(0, 8)
        return max(0, min(_DATA, int(round(4000 * min(self.field, 4.0)))))

    def zero_position(self):
        return ((self.zero_hi & 0xFF) << 6) | (self.zero_lo & 0x3F)

    def angle_count(self):
        """Angle register: quantised shaft angle minus the zero position (FS §5/§11)."""
        if self.stuck_count is not None:
            return self.stuck_count & _DATA
        if self._lost() or not self._ocf():  # the OCF bit of diag_word(), without the AGC
            # COF: output keeps the last valid angle; before OCF the angle is invalid (0 here)
            return self.last_valid if self.last_valid is not None else 0
        raw = self.true_angle_deg() * self.COUNTS / 360.0
        if self.noise_lsb:
            raw += self.rng.gauss(0.0, self.noise_lsb)
        c = (int(math.floor(raw + 0.5)) - self.zero_position()) % self.COUNTS
        self.last_valid = c
        return c

    # --- registers -----------------------------------------------------------------------------
    def _error_bits(self):
        return (self.err | (self.stuck_ef_bits if self.stuck_ef else 0)) & 7

    def _read_reg(self, addr):
        if addr == REG_ANGLE:
            return self.angle_count()
        if addr == REG_DIAG:
            return self.diag_word()
        if addr == REG_MAGNITUDE:
            return self.magnitude()
        if addr == REG_ERROR:
            v = self._error_bits()
            self.err = 0  # reading clears the bits and EF (FS §6)
            return v
        if addr == REG_PROG:
            return self.prog
        if addr == REG_ZERO_HI:
            return self.zero_hi
        if addr == REG_ZERO_LO:
            return self.zero_lo
        return 0

    def _write_reg(self, addr, value):
        if addr == REG_PROG:
            if value & 0x08:
                self.burn_attempts += 1
                if self.prog & 0x01:
                    self.burned = True  # one-time: zero registers become permanent
            self.prog = value & 0x49
        elif self.burned:
            return
        elif addr == REG_ZERO_HI:
            self.zero_hi = value & 0xFF
        elif addr == REG_ZERO_LO:
            self.zero_lo = value & 0x3F

    def answer_word(self):
        w = self.pending & _DATA
        if self._error_bits():
            w |= _EF
        return with_parity(w)

    # --- SPI device contract (hil_bench.buses) -------------------------------------------------
    def on_select(self):
        w = self.answer_word()
        if self.miso_flip_rate and self.rng.random() < self.miso_flip_rate:
            w ^= 1 << self.rng.randrange(16)
            self.miso_flips += 1
        if self.disconnect == "high":
            w = 0xFFFF
        elif self.disconnect == "low":
            w = 0x0000
        self._shift = w
        self._miso = w
        self._bits = 0

    def exchange(self, data):
        out = bytearray(len(data))
        for i, b in enumerate(data):
            out[i] = (self._shift >> 8) & 0xFF
            self._shift = ((self._shift << 8) | b) & 0xFFFF
            self._bits += 8
        if self.disconnect == "high":
            out = bytearray(b"\xff" * len(data))
        elif self.disconnect == "low":
            out = bytearray(len(data))
        return bytes(out)

    def on_deselect(self):
        self.frames += 1
        cmd = self._shift
        if self.record is not None:
            self.record.append((cmd, self._miso))
        if self._bits != 16 or (self.glitch_rate and self.rng.random() < self.glitch_rate):
            self.err |= 0x0001
            self.framing_errors += 1
            return
        if self.mosi_flip_rate and self.rng.random() < self.mosi_flip_rate:
            cmd ^= 1 << self.rng.randrange(16)
        if parity_bit(cmd):
            self.err |= 0x0004
            self.parity_errors += 1
            return
        if self.write_addr is not None:  # this frame is the data frame of a write (FS §4)
            addr, self.write_addr = self.write_addr, None
            self._write_reg(addr, cmd & _DATA)
            self.pending = self._read_reg(addr)  # new content shows in the next frame
            return
        addr = cmd & _DATA
        if addr == REG_NOP:
            self.pending = 0
        elif cmd & 0x4000:
            if addr in _READABLE:
                self.pending = self._read_reg(addr)
            else:
                self.err |= 0x0002
                self.command_errors += 1
                self.pending = 0
        elif addr in _WRITABLE:
            self.pending = self._read_reg(addr)  # old content shows during the data frame
            self.write_addr = addr
        else:
            self.err |= 0x0002
            self.command_errors += 1
            self.pending = 0
