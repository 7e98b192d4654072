# TMC5130A stepper controller + driver on SPI: the knee-lock actuator.
#
# Wire authority: shared/reference/tmc5130.md (cited as "FS §n").  Domain: seed §2.4 (the
# wrap-spring clutch of each knee is locked / unlocked by moving its spring tang with a small
# stepper; "the chopper driver allows for go-to commands by programming a velocity profile";
# 100-200 ms to change) and seed §4.8 ("this delay can be up to 200 ms").  Design notes, the
# ramp computation and the bus budget are in docs/drivers/tmc5130.md.
#
# Tick API (allocation-free, never raises): poll(), lock(), unlock().
# Background API (may allocate): init(), write_reg(), read_reg().
#
# Every SPI access is one 40-bit datagram (FS §2): byte 0 = W bit | address, bytes 1..4 = data,
# MSB first.  The chip answers with SPI_STATUS and the data belonging to the PREVIOUS datagram
# (pipelining, FS §2), so the driver remembers what it asked for last (`_pending`) and decodes
# each reply as the answer to that earlier request.
from firmware.compat import const

# Register addresses (FS §4).
GCONF = const(0x00)
GSTAT = const(0x01)
IOIN = const(0x04)
IHOLD_IRUN = const(0x10)
TPOWERDOWN = const(0x11)
TCOOLTHRS = const(0x14)
RAMPMODE = const(0x20)
XACTUAL = const(0x21)
VACTUAL = const(0x22)
VSTART = const(0x23)
A1 = const(0x24)
V1 = const(0x25)
AMAX = const(0x26)
VMAX = const(0x27)
DMAX = const(0x28)
D1 = const(0x2A)
VSTOP = const(0x2B)
XTARGET = const(0x2D)
SW_MODE = const(0x34)
RAMP_STAT = const(0x35)
CHOPCONF = const(0x6C)
COOLCONF = const(0x6D)
DRV_STATUS = const(0x6F)

_WRITE = const(0x80)  # FS §2: write address = 0x80 + addr

# SPI_STATUS bits, the first reply byte of every datagram (FS §3).
ST_RESET_FLAG = const(0x01)
ST_DRIVER_ERROR = const(0x02)
ST_SG2 = const(0x04)
ST_STANDSTILL = const(0x08)
ST_VELOCITY_REACHED = const(0x10)
ST_POSITION_REACHED = const(0x20)
ST_STOP_L = const(0x40)
ST_STOP_R = const(0x80)

# RAMP_STAT bits (FS §6).
RS_EVENT_STOP_SG = const(0x0040)
RS_EVENT_POS_REACHED = const(0x0080)
RS_VELOCITY_REACHED = const(0x0100)
RS_POSITION_REACHED = const(0x0200)
RS_VZERO = const(0x0400)
RS_STATUS_SG = const(0x2000)

# DRV_STATUS bits 31..24 (FS §6), as found in reply byte 1 (keeps the tick inside small ints).
DS_STALLGUARD = const(0x01)  # bit 24
DS_OT = const(0x02)          # bit 25 over-temperature shutdown
DS_OTPW = const(0x04)        # bit 26 over-temperature pre-warning
DS_S2GA = const(0x08)        # bit 27 short to ground phase A (driver off)
DS_S2GB = const(0x10)        # bit 28
DS_OLA = const(0x20)         # bit 29 open load A (informative)
DS_OLB = const(0x40)         # bit 30
DS_STST = const(0x80)        # bit 31 standstill

# Lock state machine (docs/architecture.md).
UNLOCKED = const(0)
LOCKING = const(1)
LOCKED = const(2)
UNLOCKING = const(3)
LOCK_FAULT = const(4)

# .flags bits.  "live" bits mirror the latest chip report and clear themselves; "latched" bits
# stay set until the next lock()/unlock() command (or a successful init()).  .flags_seen keeps
# the OR of every bit ever raised, for the log, until clear_seen().
F_RESET = const(0x0001)         # live: SPI_STATUS reset_flag, the chip lost its registers -> init()
F_DRIVER_ERROR = const(0x0002)  # live: SPI_STATUS driver_error (GSTAT drv_err)
F_OT = const(0x0004)            # live: DRV_STATUS ot, driver shut down
F_OTPW = const(0x0008)          # live: DRV_STATUS otpw, pre-warning only
F_S2GA = const(0x0010)          # live: short to ground A, driver off until init() rewrites TOFF
F_S2GB = const(0x0020)          # live: short to ground B
F_OPEN_LOAD = const(0x0040)     # live: ola or olb (informative, FS §6)
F_STALL = const(0x0080)         # latched: stallGuard stop / stall seen during a move
F_NO_RESPONSE = const(0x0100)   # live: replies are all-ones / all-zeros (MISO stuck, chip dead)
F_LOCK_TIMEOUT = const(0x0200)  # latched: a move did not reach its target within timeout_ms
F_INIT_FAILED = const(0x0400)   # latched until a good init(): read-back of CHOPCONF wrong
F_HOME_FAILED = const(0x0800)   # latched: the homing move ended without finding the end stop

_LIVE = const(0x017F)           # the live bits above
_DS_FLAGS = const(0x007C)       # F_OT | F_OTPW | F_S2GA | F_S2GB | F_OPEN_LOAD
# F_RESET|F_DRIVER_ERROR|F_OT|F_S2GA|F_S2GB|F_NO_RESPONSE: the tang is no longer under control
_LOSS_OF_CONTROL = const(0x0137)
_DS_SHIFTED = const(0x1E)       # DS_OT | DS_OTPW | DS_S2GA | DS_S2GB: the F_* bits >> 1

_NO_RESPONSE_AFTER = const(2)   # consecutive implausible replies before F_NO_RESPONSE
_SETTLE = const(2)              # replies ignored after a go-to before trusting position_reached
_PENDING_NONE = const(-1)       # the previous datagram was a write (reply data = echo)

# Bring-up values (FS §5, §7, §10).  GCONF = 0: spreadCycle (stealthChop off) because
# stallGuard2 only works in spreadCycle; no diag outputs wired.
GCONF_VALUE = const(0x00000000)
CHOPCONF_VALUE = const(0x000100C3)    # FS §7 starter: TOFF 3, HSTRT 4, HEND 1, TBL 2, MRES 0 (256)
IHOLD_IRUN_VALUE = const(0x00061F0A)  # FS §10: IHOLD 10, IRUN 31, IHOLDDELAY 6
TPOWERDOWN_VALUE = const(10)          # FS §10
TCOOLTHRS_VALUE = const(0x000FFFFF)   # stallGuard active at every speed (FS §4, 20 bit)
SW_MODE_SG_STOP = const(0x0400)       # SW_MODE bit 10 sg_stop: a stall stops the ramp (FS §4)

# Clutch tang positions (XACTUAL, 1/256 microsteps, MRES = 0).  6400 usteps = 1/8 turn of a
# 200-step motor.  The tang has a mechanical end stop STOP_OFFSET usteps beyond the unlock
# position; homing runs into it with sg_stop armed and defines XACTUAL there.
DEFAULT_UNLOCK_POS = const(0)
DEFAULT_LOCK_POS = const(6400)
DEFAULT_STOP_POS = const(-800)
_HOME_OVERTRAVEL = const(800)         # drive this far past the stop so it is always reached
DEFAULT_TIMEOUT_MS = const(300)       # > the 200 ms worst case of seed §4.8, with margin
DEFAULT_FCLK_HZ = const(12000000)     # internal oscillator, nominal (FS §9 ⚠: 12..13.2 MHz)

# Ramp profile in physical units (usteps/s, usteps/s^2):
# (VSTART, A1, V1, AMAX, VMAX, DMAX, D1, VSTOP).  Lock / unlock of 6400 usteps takes ~145 ms;
# the computation is in docs/drivers/tmc5130.md.
DEFAULT_PROFILE = (1000, 2000000, 25600, 1000000, 76800, 1000000, 2000000, 1000)


def velocity_reg(usteps_per_s, fclk_hz):
    """Register value of a velocity: v = value * fCLK / 2^24 (FS §9).  Background only."""
    return int(usteps_per_s * 16777216.0 / fclk_hz + 0.5)


def accel_reg(usteps_per_s2, fclk_hz):
    """Register value of an acceleration: a = value * fCLK^2 / 2^41 (FS §9).  Background only."""
    f = float(fclk_hz)
    return int(usteps_per_s2 * 2199023255552.0 / (f * f) + 0.5)


def ramp_registers(profile, fclk_hz):
    """The eight ramp registers (VSTART, A1, V1, AMAX, VMAX, DMAX, D1, VSTOP) for `profile`."""
    vs, a1, v1, amax, vmax, dmax, d1, vstop = profile
    regs = (velocity_reg(vs, fclk_hz), accel_reg(a1, fclk_hz), velocity_reg(v1, fclk_hz),
            accel_reg(amax, fclk_hz), velocity_reg(vmax, fclk_hz), accel_reg(dmax, fclk_hz),
            accel_reg(d1, fclk_hz), velocity_reg(vstop, fclk_hz))
    # FS §8: VSTOP >= VSTART, VSTOP >= 10 (datasheet advice), D1 != 0 in positioning mode;
    # FS §4 widths: VSTART/VSTOP 18 bit, A1/AMAX/DMAX/D1 16 bit, V1 20 bit, VMAX 23 bit.
    if regs[7] < regs[0] or regs[7] < 10 or regs[6] == 0:
        raise ValueError("ramp profile violates FS 8 (VSTOP >= VSTART, VSTOP >= 10, D1 != 0)")
    limits = (1 << 18, 1 << 16, 1 << 20, 1 << 16, (1 << 23) - 511, 1 << 16, 1 << 16, 1 << 18)
    for i in range(8):
        if not 0 <= regs[i] < limits[i]:
            raise ValueError("ramp register %d out of range: %d" % (i, regs[i]))
    return regs


class TMC5130:
    """One TMC5130A behind chip-select `cs` on `spi` (SPI mode 3, <= 4 MHz, FS §1)."""

    def __init__(self, spi, cs, lock_pos=DEFAULT_LOCK_POS, unlock_pos=DEFAULT_UNLOCK_POS,
                 timeout_ms=DEFAULT_TIMEOUT_MS, fclk_hz=DEFAULT_FCLK_HZ, profile=DEFAULT_PROFILE,
                 stop_pos=DEFAULT_STOP_POS):
        self._xfer_spi = spi.write_readinto  # bound methods stored once (no per-tick allocation)
        self._cs = cs.value
        self._cs(1)
        self._w = bytearray(5)
        self._r = bytearray(5)
        self.lock_pos = lock_pos
        self.unlock_pos = unlock_pos
        self.stop_pos = stop_pos
        # homing target: past the stop from anywhere in the tang travel
        span = lock_pos - stop_pos if lock_pos > stop_pos else stop_pos - lock_pos
        step = span + _HOME_OVERTRAVEL
        self._home_target = stop_pos - step if stop_pos <= unlock_pos else stop_pos + step
        self.homed = False       # XACTUAL agrees with the tang (cleared by every LOCK_FAULT)
        self._home_phase = 0     # 0 idle, 1 running into the stop, 2/3 re-referencing
        self._final = 0          # where to go after homing
        self.homings = 0
        self.timeout_ms = timeout_ms
        self.fclk_hz = fclk_hz
        self.ramp = ramp_registers(profile, fclk_hz)
        self.lock_state = UNLOCKED
        self.flags = 0
        self.flags_seen = 0
        self.status = 0          # last SPI_STATUS byte
        self.ramp_stat = 0       # last RAMP_STAT (14 bits)
        self.drv_hi = 0          # last DRV_STATUS bits 31..24
        self.sg_result = 0       # last stallGuard2 load value (DRV_STATUS[9:0])
        self.cs_actual = 0       # last actual current scale (DRV_STATUS[20:16])
        self.version = 0         # IOIN[31:24] read by init()
        self.move_ms = 0         # polls since the current move was commanded
        self.last_move_ms = 0    # duration of the last completed move (polls)
        # counters
        self.transfers = 0
        self.bad_replies = 0
        self.timeouts = 0
        self.stalls = 0
        self.lock_faults = 0
        self._bad_run = 0
        self._pending = _PENDING_NONE
        self._next_read = RAMP_STAT
        self._settle = 0
        # poll()'s two read datagrams, constant (address byte, zero data): no byte stores
        self._w_rs = bytearray(5)
        self._w_rs[0] = RAMP_STAT
        self._w_ds = bytearray(5)
        self._w_ds[0] = DRV_STATUS
        # The last "quiet" reply decoded for each of the two polled registers (good, no stall
        # or stop event) and .flags as that decode left them.  The same reply again with the
        # same flags decodes to exactly the same state (_decode is a function of the reply and
        # the flags there), so poll() skips the decode: a clutch at rest answers the same two
        # replies for seconds.  Any other datagram (_xfer) forgets both (flags -1).
        self._q_rs = bytearray(5)
        self._q_ds = bytearray(5)
        self._qf_rs = -1
        self._qf_ds = -1

    # ------------------------------------------------------------------ datagram layer
    def _xfer(self, addr_byte, value):
        """Send one datagram and decode its reply as the answer to the previous one.  Tick-safe
        for |value| < 2**30 (byte extraction by shifts, no big ints)."""
        w = self._w
        w[0] = addr_byte
        w[1] = (value >> 24) & 0xFF
        w[2] = (value >> 16) & 0xFF
        w[3] = (value >> 8) & 0xFF
        w[4] = value & 0xFF
        self._cs(0)
        self._xfer_spi(w, self._r)
        self._cs(1)
        self.transfers = (self.transfers + 1) & 0x3FFFFFFF   # stays a small int (31-bit port)
        self._qf_rs = -1       # poll()'s quiet-reply shortcut: not across another datagram
        self._qf_ds = -1
        self._decode(self._pending)
        self._pending = _PENDING_NONE if addr_byte & _WRITE else addr_byte

    def _decode(self, answered):
        """Decode the reply in _r as the answer to `answered`.  Returns 1 for a quiet reply
        (plausible, not all zero, no stall or stop event): one whose decode depends on nothing
        but the reply and .flags (poll() may skip decoding it again), else 0."""
        r = self._r
        st = r[0]
        # MISO stuck / chip unpowered (FS §11 "no response"): an all-ones reply (0xFF status
        # would mean both stop switches, which are not wired) or an all-zero DRV_STATUS reply
        # (impossible: either stst = 1 or CS_ACTUAL >= IHOLD > 0).  (Tested only when the
        # status byte is one of the two: the other bytes need not be looked at otherwise.)
        allzero = False
        if st == 0xFF or st == 0:
            allones = st == 0xFF and r[1] == 0xFF and r[2] == 0xFF and r[3] == 0xFF and r[4] == 0xFF
            allzero = st == 0 and r[1] == 0 and r[2] == 0 and r[3] == 0 and r[4] == 0
            if allones or (allzero and answered == DRV_STATUS):
                self.bad_replies = (self.bad_replies + 1) & 0x3FFFFFFF
                if self._bad_run < 1000:
                    self._bad_run += 1
                if self._bad_run >= _NO_RESPONSE_AFTER:
                    self._raise(F_NO_RESPONSE)
                return 0
        # .flags computed in a local and stored once (flags_seen once: every bit .flags ever
        # had is in flags_seen already, each setter ORs both)
        f = self.flags
        if not allzero:
            self._bad_run = 0
            f &= ~F_NO_RESPONSE
        self.status = st
        # SPI_STATUS reset_flag / driver_error are F_RESET / F_DRIVER_ERROR bit for bit
        f = (f & ~(F_RESET | F_DRIVER_ERROR)) | (st & (ST_RESET_FLAG | ST_DRIVER_ERROR))
        quiet = 0 if allzero else 1
        if answered == RAMP_STAT:
            self.flags = f
            self.flags_seen |= f
            rs = (r[3] << 8) | r[4]
            self.ramp_stat = rs
            if rs & RS_EVENT_STOP_SG:
                self._stall()
                quiet = 0
        elif answered == DRV_STATUS:
            hi = r[1]
            self.drv_hi = hi
            self.cs_actual = r[2] & 0x1F
            self.sg_result = ((r[3] & 0x03) << 8) | r[4]
            # ot, otpw, s2ga, s2gb are F_OT .. F_S2GB one bit up (checked at import)
            f = (f & ~_DS_FLAGS) | ((hi & _DS_SHIFTED) << 1)
            if hi & (DS_OLA | DS_OLB):
                f |= F_OPEN_LOAD
            self.flags = f
            self.flags_seen |= f
            # stallGuard is meaningful only while moving (FS §6: at standstill it is not valid)
            if hi & DS_STALLGUARD:
                quiet = 0
                if self.lock_state == LOCKING or self.lock_state == UNLOCKING:
                    self._stall()
        else:
            self.flags = f
            self.flags_seen |= f
        return quiet

    def _raise(self, bit):
        self.flags |= bit
        self.flags_seen |= bit

    def _stall(self):
        if self._home_phase == 1:
            self._home_phase = 2             # the end stop: re-reference on the next poll
            return
        if self._home_phase == 0 and (self.lock_state == LOCKING or self.lock_state == UNLOCKING):
            self.stalls += 1
            self._raise(F_STALL)
            self._fault()

    def _fault(self):
        # whatever went wrong, steps may have been lost: home before the next move
        self.homed = False
        self._home_phase = 0
        if self.lock_state != LOCK_FAULT:
            self.lock_state = LOCK_FAULT
            self.lock_faults += 1

    # ------------------------------------------------------------------ tick API
    def poll(self):
        """One datagram: read RAMP_STAT and DRV_STATUS alternately (each reply carries the other
        one's data, FS §2), then step the lock state machine.  Returns .lock_state.  While
        re-referencing after homing it writes instead (2 datagrams, then 1)."""
        hp = self._home_phase
        if hp >= 2:
            return self._poll_homing(hp)
        # the read datagram (as _xfer(nxt, 0), written out), then its reply decoded unless it
        # is the quiet reply already decoded for that register (see __init__)
        nxt = self._next_read
        r = self._r
        cs = self._cs
        cs(0)
        if nxt == RAMP_STAT:
            self._next_read = DRV_STATUS
            self._xfer_spi(self._w_rs, r)
        else:
            self._next_read = RAMP_STAT
            self._xfer_spi(self._w_ds, r)
        cs(1)
        self.transfers = (self.transfers + 1) & 0x3FFFFFFF
        answered = self._pending
        self._pending = nxt
        if answered == RAMP_STAT:
            if self.flags == self._qf_rs and r == self._q_rs:
                self.status = r[0]
            elif self._decode(answered):
                self._q_rs[:] = r
                self._qf_rs = self.flags
            else:
                self._qf_rs = -1       # (a bad reply also changes what the other one means)
                self._qf_ds = -1
        elif answered == DRV_STATUS:
            if self.flags == self._qf_ds and r == self._q_ds:
                self.status = r[0]
            elif self._decode(answered):
                self._q_ds[:] = r
                self._qf_ds = self.flags
            else:
                self._qf_rs = -1
                self._qf_ds = -1
        else:
            self._qf_rs = -1
            self._qf_ds = -1
            self._decode(answered)
        ls = self.lock_state
        if self.flags & _LOSS_OF_CONTROL:
            # Driver off, shorted or silent: the tang position can no longer be vouched for.
            self._fault()
            return self.lock_state
        if ls & 1:                     # LOCKING or UNLOCKING (the odd states, checked below)
            m = self.move_ms + 1
            self.move_ms = m
            if self._settle > 0:
                self._settle -= 1
            elif (self.status & ST_POSITION_REACHED) and self._bad_run == 0:
                if self._home_phase == 1:
                    # travelled the whole way without meeting the stop: no reference
                    self._raise(F_HOME_FAILED)
                    self._fault()
                    return self.lock_state
                ls = LOCKED if ls == LOCKING else UNLOCKED
                self.lock_state = ls
                self.last_move_ms = m
                return ls
            limit = self.timeout_ms
            if self._home_phase == 1:
                limit = limit + limit
            if m > limit:
                self.timeouts += 1
                self._raise(F_LOCK_TIMEOUT)
                self._fault()
                return self.lock_state
        return ls

    def _poll_homing(self, hp):
        """poll() while re-referencing after homing (_home_phase 2, 3): writes, no read."""
        if hp == 2:
            # at the end stop (the ramp is held by the sg stop event): define XACTUAL there and
            # aim at the real target
            self._xfer(_WRITE | XACTUAL, self.stop_pos)
            self._xfer(_WRITE | XTARGET, self._final)
            self._home_phase = 3
            return self.lock_state
        if hp == 3:
            self._xfer(_WRITE | RAMP_STAT, RS_EVENT_STOP_SG)   # release the stop: move on
            self.ramp_stat &= ~RS_EVENT_STOP_SG
            self._home_phase = 0
            self.homed = True
            self.homings += 1
            self.move_ms = 0
            self._settle = _SETTLE
        return self.lock_state

    def lock(self):
        """Go to the lock position (no flexion, seed §2.4).  One datagram unless already there."""
        if self.lock_state == LOCKED or self.lock_state == LOCKING:
            return
        self._go(self.lock_pos, LOCKING)

    def unlock(self):
        """Go to the unlock position (knee free).  One datagram unless already there."""
        if self.lock_state == UNLOCKED or self.lock_state == UNLOCKING:
            return
        self._go(self.unlock_pos, UNLOCKING)

    def _go(self, target, state):
        if self.flags & F_DRIVER_ERROR:
            # GSTAT drv_err is latched (FS §4): read and write back ones so a cleared condition
            # (cooled down) stops reporting; a persisting one sets it again.
            self._xfer(GSTAT, 0)
            self._xfer(_WRITE | GSTAT, 0x02)
            self.flags &= ~F_DRIVER_ERROR
        if self.lock_state == LOCK_FAULT and (self.ramp_stat & RS_EVENT_STOP_SG):
            # release a stallGuard stop before retrying (write-1-to-clear; FS §4/§6 ⚠)
            self._xfer(_WRITE | RAMP_STAT, RS_EVENT_STOP_SG)
            self.ramp_stat &= ~RS_EVENT_STOP_SG
        self.flags &= ~(F_STALL | F_LOCK_TIMEOUT | F_HOME_FAILED)
        if self.homed:
            self._xfer(_WRITE | XTARGET, target)
        else:
            # home first: run into the end stop with sg_stop armed (SW_MODE bit 10)
            self._final = target
            self._home_phase = 1
            self._xfer(_WRITE | XTARGET, self._home_target)
        self.lock_state = state
        self.move_ms = 0
        self._settle = _SETTLE

    def clear_seen(self):
        self.flags_seen = self.flags

    # ------------------------------------------------------------------ background API
    def write_reg(self, addr, value):
        """Write a 32-bit register (background).  value may be negative (two's complement)."""
        w = self._w
        w[0] = _WRITE | addr
        v = value & 0xFFFFFFFF
        w[1] = (v >> 24) & 0xFF
        w[2] = (v >> 16) & 0xFF
        w[3] = (v >> 8) & 0xFF
        w[4] = v & 0xFF
        self._cs(0)
        self._xfer_spi(w, self._r)
        self._cs(1)
        self.transfers = (self.transfers + 1) & 0x3FFFFFFF
        self._qf_rs = -1
        self._qf_ds = -1
        self._decode(self._pending)
        self._pending = _PENDING_NONE

    def read_reg(self, addr):
        """Read a register (background): two datagrams (FS §2); returns the unsigned 32-bit value
        or -1 if the reply was implausible."""
        self._xfer(addr, 0)
        self._xfer(addr, 0)
        r = self._r
        if self._bad_run:
            return -1
        return (r[1] << 24) | (r[2] << 16) | (r[3] << 8) | r[4]

    def init(self, homed=False):
        """Bring-up (background): clear the reset flag, configure driver and ramp (FS §10),
        positioning mode, XACTUAL := unlock position.  Unless `homed` says the tang is known to
        be at the unlock position, it then starts homing against the tang's end stop followed by
        the move to the unlock position (lock_state UNLOCKING until poll() confirms UNLOCKED).  Returns True on success; on failure sets F_INIT_FAILED and LOCK_FAULT."""
        self._bad_run = 0
        self.read_reg(GSTAT)                 # FS §10: read GSTAT once to clear reset_flag
        self.write_reg(GSTAT, 0x07)          # FS §4 ⚠: some parts are write-1-to-clear
        self.write_reg(GCONF, GCONF_VALUE)
        self.write_reg(CHOPCONF, CHOPCONF_VALUE)   # TOFF != 0 also re-enables after s2g (FS §11)
        self.write_reg(IHOLD_IRUN, IHOLD_IRUN_VALUE)
        self.write_reg(TPOWERDOWN, TPOWERDOWN_VALUE)
        self.write_reg(TCOOLTHRS, TCOOLTHRS_VALUE)
        self.write_reg(SW_MODE, SW_MODE_SG_STOP)
        rg = self.ramp
        self.write_reg(VSTART, rg[0])
        self.write_reg(A1, rg[1])
        self.write_reg(V1, rg[2])
        self.write_reg(AMAX, rg[3])
        self.write_reg(VMAX, rg[4])
        self.write_reg(DMAX, rg[5])
        self.write_reg(D1, rg[6])
        self.write_reg(VSTOP, rg[7])
        self.write_reg(RAMPMODE, 0)          # positioning (FS §4)
        self.write_reg(XACTUAL, self.unlock_pos)
        self.write_reg(XTARGET, self.unlock_pos)
        chop = self.read_reg(CHOPCONF)
        io = self.read_reg(IOIN)
        self.version = (io >> 24) & 0xFF if io >= 0 else 0
        self.read_reg(GSTAT)                 # a reset during bring-up would show here
        self._next_read = RAMP_STAT
        self.move_ms = 0
        if chop != CHOPCONF_VALUE:
            self._raise(F_INIT_FAILED)
            self._fault()
            return False
        self.flags &= ~(F_INIT_FAILED | F_STALL | F_LOCK_TIMEOUT | F_RESET | F_HOME_FAILED)
        self._home_phase = 0
        self.homed = homed
        self.flags_seen = self.flags         # the power-up reset_flag is expected: start afresh
        if homed:
            self.lock_state = UNLOCKED
        else:
            # where the tang is, is unknown: home now and end up unlocked (poll() finishes it)
            self.lock_state = LOCK_FAULT
            self._go(self.unlock_pos, UNLOCKING)
        return True


# _decode() and poll() rely on these bit layouts (const copies folded into the bytecode)
if ((ST_RESET_FLAG, ST_DRIVER_ERROR) != (F_RESET, F_DRIVER_ERROR)
        or (DS_OT << 1, DS_OTPW << 1, DS_S2GA << 1, DS_S2GB << 1) != (F_OT, F_OTPW, F_S2GA, F_S2GB)
        or _DS_SHIFTED != DS_OT | DS_OTPW | DS_S2GA | DS_S2GB
        or _DS_FLAGS != F_OT | F_OTPW | F_S2GA | F_S2GB | F_OPEN_LOAD
        or [v & 1 for v in (UNLOCKED, LOCKING, LOCKED, UNLOCKING, LOCK_FAULT)] != [0, 1, 0, 1, 0]):
    raise ImportError("stepper: a bit layout that _decode / poll rely on changed")
