"""Wire-level twin of the TMC5130A stepper controller/driver that moves a knee clutch tang.

Wire authority: shared/reference/tmc5130.md ("FS §n"); the twin follows the FS §11 checklist:
a 5-byte shift register per CSN window (any other length is ignored and counted), the pending
reply word of the pipelined read (FS §2), SPI_STATUS assembled from GSTAT / RAMP_STAT /
DRV_STATUS (FS §3), write-only registers reading back as 0, the six-point ramp generator
integrated in time (FS §8) with the register units of FS §9, and fault knobs.

Mechanics (seed §2.4): the stepper turns the wrap-spring tang.  ``tang_usteps`` is where the
tang physically is; it follows XACTUAL only while the power stage drives the motor and the rotor
is free.  With a stall, over-temperature shutdown or a short the ramp generator keeps counting
open-loop (as the real chip does) unless sg_stop stops it - so XACTUAL and the tang can disagree
(lost steps).  ``clutch_engaged`` is True when the tang is within ``engage_window`` usteps of the
lock position: the spring closes on the hub over the last part of the tang travel
(docs/drivers/tmc5130.md).  The plant reads ``clutch_engaged``.

The tang has mechanical end stops (``stop_pos`` beyond the unlock position, ``far_stop_pos``
beyond the lock position); running into one blocks the rotor like a stall, which is how the
firmware homes.

Knobs: ``stall`` (rotor blocked), ``overtemp`` (0 none, 1 pre-warning, 2 shutdown),
``short_a`` / ``short_b`` (s2ga / s2gb, driver off until the short is gone and CHOPCONF is
rewritten with TOFF != 0), ``open_load``, ``miso_stuck`` (None or a byte value driven on MISO),
``power_cycle()`` (registers cleared, reset_flag set; the tang stays where it is).
"""

# register addresses (FS §4)
GCONF, GSTAT, IOIN = 0x00, 0x01, 0x04
IHOLD_IRUN, TPOWERDOWN, TSTEP = 0x10, 0x11, 0x12
RAMPMODE, XACTUAL, VACTUAL = 0x20, 0x21, 0x22
VSTART, A1, V1, AMAX, VMAX, DMAX, D1, VSTOP = 0x23, 0x24, 0x25, 0x26, 0x27, 0x28, 0x2A, 0x2B
TZEROWAIT, XTARGET = 0x2C, 0x2D
SW_MODE, RAMP_STAT, XLATCH = 0x34, 0x35, 0x36
CHOPCONF, COOLCONF, DRV_STATUS, PWM_SCALE, LOST_STEPS = 0x6C, 0x6D, 0x6F, 0x71, 0x73

VERSION = 0x11  # IOIN[31:24] (FS §4 ⚠)

# write masks (FS §4 widths); registers not listed keep 32 bits
_WIDTH = {GCONF: 0x3FFFF, IHOLD_IRUN: 0xF1F1F, TPOWERDOWN: 0xFF, 0x13: 0xFFFFF, 0x14: 0xFFFFF,
          0x15: 0xFFFFF, RAMPMODE: 0x3, VSTART: 0x3FFFF, A1: 0xFFFF, V1: 0xFFFFF, AMAX: 0xFFFF,
          VMAX: 0x7FFFFF, DMAX: 0xFFFF, D1: 0xFFFF, VSTOP: 0x3FFFF, TZEROWAIT: 0xFFFF,
          0x33: 0x7FFFFF, SW_MODE: 0xFFF, COOLCONF: 0x1FFFFFF, 0x70: 0x3FFFFF}
# registers that read back what was written (FS §4 "RW"); other writable ones read as 0
_RW = {GCONF, RAMPMODE, XACTUAL, XTARGET, SW_MODE, CHOPCONF, 0x38, 0x39}

# RAMP_STAT bits (FS §6)
RS_EVENT_STOP_SG = 1 << 6
RS_EVENT_POS_REACHED = 1 << 7
RS_VELOCITY_REACHED = 1 << 8
RS_POSITION_REACHED = 1 << 9
RS_VZERO = 1 << 10
RS_SECOND_MOVE = 1 << 12
RS_STATUS_SG = 1 << 13
_RS_LATCHED = RS_EVENT_STOP_SG | RS_EVENT_POS_REACHED | RS_SECOND_MOVE | 0x0C


def _s32(v):
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v & 0x80000000 else v


class TMC5130Twin:
    """SPI device (``on_select``/``exchange``/``on_deselect``) plus ``advance(dt_s)``."""

    def __init__(self, fclk_hz=12e6, lock_pos=6400, engage_window=1600, substep_s=20e-6,
                 stop_pos=-800, far_stop_pos=7200, tang_start=0.0, name="knee_stepper"):
        self.name = name
        self.fclk_hz = float(fclk_hz)
        self.lock_pos = lock_pos
        self.engage_window = engage_window
        self.stop_pos = stop_pos            # mechanical end stops of the tang travel
        self.far_stop_pos = far_stop_pos
        self.substep_s = substep_s
        # knobs
        self.stall = False
        self.overtemp = 0
        self.short_a = False
        self.short_b = False
        self.open_load = False
        self.miso_stuck = None
        # counters
        self.datagrams = 0
        self.framing_errors = 0
        self.tang_usteps = float(tang_start)
        self.time_s = 0.0
        self.log = []          # (time_s, mosi 5 bytes, miso 5 bytes) when record=True
        self.record = False
        self._power_on()

    # ------------------------------------------------------------------ state
    def _power_on(self):
        self.regs = {}
        self.gstat = 0x01          # reset flag (FS §4 GSTAT bit 0)
        self.x = 0.0               # XACTUAL (usteps, float inside, int on the wire)
        self.v = 0.0               # VACTUAL (usteps/s, signed)
        self.ramp_latched = 0
        self.second_move = False
        self.sg_stopped = False
        self.s2g_latched = False
        self.still_s = 1.0         # time since the last step
        self.stallguard = False
        self.pending = 0
        self._mosi = bytearray()
        self._miso = b""
        self._was_reached = True

    def power_cycle(self):
        """Chip reset: registers cleared, reset_flag set, XACTUAL = 0; the tang stays."""
        self._power_on()

    # register values in physical units (FS §9)
    def _vel(self, reg):
        return self.regs.get(reg, 0) * self.fclk_hz / 2 ** 24

    def _acc(self, reg):
        return self.regs.get(reg, 0) * self.fclk_hz ** 2 / 2 ** 41

    @property
    def xactual(self):
        return int(round(self.x))

    @property
    def xtarget(self):
        return _s32(self.regs.get(XTARGET, 0))

    @property
    def driver_enabled(self):
        toff = self.regs.get(CHOPCONF, 0) & 0xF
        return toff != 0 and self.overtemp < 2 and not self.s2g_latched

    @property
    def clutch_engaged(self):
        return abs(self.tang_usteps - self.lock_pos) <= self.engage_window

    @property
    def position_reached(self):
        return (self.regs.get(RAMPMODE, 0) == 0 and self.v == 0.0
                and self.xactual == self.xtarget)

    def ramp_stat(self):
        rs = self.ramp_latched
        if self.position_reached:
            rs |= RS_POSITION_REACHED
        vmax = self._vel(VMAX)
        if vmax > 0 and abs(abs(self.v) - vmax) < 1e-6:
            rs |= RS_VELOCITY_REACHED
        if self.v == 0.0:
            rs |= RS_VZERO
        if self.stallguard:
            rs |= RS_STATUS_SG
        return rs

    def drv_status(self):
        moving = self.v != 0.0
        stst = self.still_s >= 2 ** 20 / self.fclk_hz          # FS §6: ~2^20 clocks after the last step
        ihr = self.regs.get(IHOLD_IRUN, 0)
        cs = (ihr >> 8) & 0x1F if moving else ihr & 0x1F
        sg = 0 if self.stallguard else (300 if moving else 0)
        d = sg | (cs << 16)
        if self.stallguard:
            d |= 1 << 24
        if self.overtemp >= 2:
            d |= 1 << 25
        if self.overtemp >= 1:
            d |= 1 << 26
        if self.short_a:
            d |= 1 << 27
        if self.short_b:
            d |= 1 << 28
        if self.open_load:
            d |= (1 << 29) | (1 << 30)
        if stst:
            d |= 1 << 31
        return d

    def spi_status(self):
        """FS §3: reset_flag, driver_error, sg2, standstill, velocity_reached, position_reached,
        status_stop_l/r (no reference switches wired: 0)."""
        rs = self.ramp_stat()
        ds = self.drv_status()
        st = self.gstat & 0x03
        if ds & (1 << 24):
            st |= 0x04
        if ds & (1 << 31):
            st |= 0x08
        if rs & RS_VELOCITY_REACHED:
            st |= 0x10
        if rs & RS_POSITION_REACHED:
            st |= 0x20
        return st

    # ------------------------------------------------------------------ SPI side
    def on_select(self):
        self._mosi = bytearray()
        word = self.pending & 0xFFFFFFFF
        self._miso = bytes([self.spi_status()]) + word.to_bytes(4, "big")

    def exchange(self, data):
        out = bytearray()
        for b in data:
            n = len(self._mosi)
            # beyond 40 bits the chip's shift register passes the earlier bits on (daisy chain)
            out.append(self._miso[n] if n < 5 else self._mosi[n - 5])
            self._mosi.append(b)
        if self.miso_stuck is not None:
            return bytes([self.miso_stuck & 0xFF]) * len(data)
        return bytes(out)

    def on_deselect(self):
        mosi = bytes(self._mosi)
        self._mosi = bytearray()
        if len(mosi) != 5:
            if mosi:
                self.framing_errors += 1
            return
        self.datagrams += 1
        if self.record:
            miso = self._miso if self.miso_stuck is None else bytes([self.miso_stuck & 0xFF]) * 5
            self.log.append((self.time_s, mosi, miso))
        addr = mosi[0] & 0x7F
        value = int.from_bytes(mosi[1:5], "big")
        if mosi[0] & 0x80:
            self._write(addr, value)
            self.pending = value      # FS §2: the reply to a write is the value just written
        else:
            self.pending = self._read(addr)

    def _read(self, addr):
        if addr == GSTAT:
            v = self.gstat
            self.gstat = 0            # clear on read (FS §4)
            return v
        if addr == IOIN:
            return VERSION << 24
        if addr == XACTUAL:
            return self.xactual & 0xFFFFFFFF
        if addr == VACTUAL:
            return int(round(self.v * 2 ** 24 / self.fclk_hz)) & 0xFFFFFF  # 24-bit signed
        if addr == RAMP_STAT:
            rs = self.ramp_stat()
            self._clear_events(rs & _RS_LATCHED)   # "read to clear" (TMC-API)
            return rs
        if addr == DRV_STATUS:
            return self.drv_status()
        if addr == TSTEP:
            s = abs(self.v)
            return min(0xFFFFF, int(self.fclk_hz / (s * 256))) if s else 0xFFFFF
        if addr in _RW:
            return self.regs.get(addr, 0)
        return 0                      # write-only / unimplemented registers read as 0

    def _clear_events(self, bits):
        self.ramp_latched &= ~bits
        if bits & RS_EVENT_STOP_SG:
            self.sg_stopped = False   # clearing the stop event releases the motor (FS §6)

    def _write(self, addr, value):
        if addr == GSTAT:
            self.gstat &= ~value      # write-1-to-clear variant (FS §4 ⚠)
            return
        if addr == RAMP_STAT:
            self._clear_events(value & _RS_LATCHED)
            return
        value &= _WIDTH.get(addr, 0xFFFFFFFF)
        self.regs[addr] = value
        if addr == XACTUAL:
            self.x = float(_s32(value))
        elif addr == CHOPCONF and (value & 0xF) and not (self.short_a or self.short_b):
            self.s2g_latched = False  # FS §11: driver off until TOFF rewritten

    # ------------------------------------------------------------------ time
    def advance(self, dt_s):
        """Integrate the ramp generator and the tang for dt_s seconds of twin time."""
        if self.short_a or self.short_b:
            if not self.s2g_latched:
                self.s2g_latched = True
                self.gstat |= 0x02    # drv_err
        if self.overtemp >= 2:
            self.gstat |= 0x02
        if (self.v == 0.0 and not self.sg_stopped and self.regs.get(RAMPMODE, 0) == 0
                and self.x == float(self.xtarget)):
            # idle at the target: nothing moves, so skip the 20 us substeps (bench speed);
            # the same bookkeeping as _substep() does for a still motor
            self.stallguard = False
            self.still_s += dt_s
            reached = self.position_reached
            if reached and not self._was_reached:
                self.ramp_latched |= RS_EVENT_POS_REACHED
            self._was_reached = reached
            self.time_s += dt_s
            return
        n = max(1, int(round(dt_s / self.substep_s)))
        h = dt_s / n
        ramp = self._ramp()
        # the driver's enable and sg_stop only change over SPI or at the start of advance():
        # read once for the substeps (bench speed, issue 13)
        enabled = self.driver_enabled
        sg_stop = self.regs.get(SW_MODE, 0) & (1 << 10)
        substep = self._substep
        for _ in range(n):
            substep(h, ramp, enabled, sg_stop)
        self.time_s += dt_s

    def _ramp(self):
        """The ramp registers in physical units for one advance(): registers only change over
        SPI, between advances, so the 50 substeps of a 1 ms advance share them (bench speed)."""
        return (self.regs.get(RAMPMODE, 0), self._vel(VSTART), self._vel(VSTOP), self._vel(V1),
                self._vel(VMAX), self._acc(A1), self._acc(AMAX), self._acc(DMAX), self._acc(D1),
                self.xtarget)

    def _stop_distance(self, s, vstop, v1, dmax, d1):
        """Distance to slow from speed s to VSTOP with DMAX above V1 and D1 below (FS §8)."""
        if v1 <= 0 or d1 <= 0:
            a = dmax if dmax > 0 else d1
            return max(0.0, (s * s - vstop * vstop) / (2 * a)) if a > 0 else 0.0
        if s > v1:
            hi = (s * s - v1 * v1) / (2 * dmax) if dmax > 0 else 0.0
            return hi + max(0.0, (v1 * v1 - vstop * vstop) / (2 * d1))
        return max(0.0, (s * s - vstop * vstop) / (2 * d1))

    def _substep(self, h, ramp, enabled, sg_stop):
        mode = ramp[0]
        x0 = self.x
        self.stallguard = False
        if self.sg_stopped:
            self.v = 0.0
        elif mode == 0:
            self._position_step(h, ramp)
        elif mode in (1, 2):
            self._velocity_step(h, 1.0 if mode == 1 else -1.0, ramp)
        moved = self.x - x0
        if moved != 0.0:
            self.still_s = 0.0
            t = self.tang_usteps + moved
            blocked = self.stall or t < self.stop_pos or t > self.far_stop_pos
            if blocked and enabled:
                self.stallguard = True
                if sg_stop:
                    self.x = x0
                    self.v = 0.0
                    self.sg_stopped = True
                    self.ramp_latched |= RS_EVENT_STOP_SG
                moved = 0.0
            elif enabled:
                self.tang_usteps += moved
        else:
            self.still_s += h
        # position_reached, with the advance's registers
        reached = mode == 0 and self.v == 0.0 and int(round(self.x)) == ramp[9]
        if reached and not self._was_reached:
            self.ramp_latched |= RS_EVENT_POS_REACHED
        self._was_reached = reached

    def _position_step(self, h, ramp):
        _mode, vstart, vstop, v1, vmax, a1, amax, dmax, d1, xtarget = ramp
        d = xtarget - self.x
        if vmax <= 0:
            self.v = 0.0
            return
        if self.v == 0.0:
            if abs(d) < 0.5:
                self.x = float(xtarget)
                return
            self.v = vstart if d > 0 else -vstart
        s = abs(self.v)
        sign = 1.0 if self.v > 0 else -1.0
        if s == 0.0:
            sign = 1.0 if d > 0 else -1.0
        if d * sign <= 0 and s > 0:
            # target behind us (changed on the fly): brake to zero, then a second move
            a = dmax if (s > v1 and v1 > 0) or v1 <= 0 else d1
            s -= a * h
            self.second_move = True
            if s <= vstop:
                self.v = 0.0
                self.ramp_latched |= RS_SECOND_MOVE
                return
        elif abs(d) <= self._stop_distance(s, vstop, v1, dmax, d1) + s * h:
            a = dmax if (v1 <= 0 or s > v1) else d1
            s = max(s - a * h, vstop, 1e-9)
        else:
            a = a1 if (v1 > 0 and s < v1) else amax
            if s < vmax:
                s = min(s + a * h, vmax)
            elif s > vmax:
                s = max(s - amax * h, vmax)
        step = s * h
        if d * sign > 0 and step >= abs(d):
            self.x = float(xtarget)             # arrive: stop at XTARGET (FS §8)
            self.v = 0.0
            return
        self.x += sign * step
        self.v = sign * s

    def _velocity_step(self, h, direction, ramp):
        vmax, amax = ramp[4], ramp[6]
        target = direction * vmax
        if self.v < target:
            self.v = min(self.v + amax * h, target)
        elif self.v > target:
            self.v = max(self.v - amax * h, target)
        self.x += self.v * h
