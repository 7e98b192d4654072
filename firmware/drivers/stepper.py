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
# The driver's state is one int array (TMC5130._s, S_* below; the public names read as
# attributes through __getattr__), so that poll() is one kernel call (kernels.stp_poll, or its
# plain twin poll_plain here) and the hardware layer reads a clutch's lock state and flags as
# array words (docs/performance.md 10.15).
#
# Every SPI access is one 40-bit datagram (FS §2): byte 0 = W bit | address, bytes 1..4 = data,
# MSB first.  The chip answers with SPI_STATUS and the data belonging to the PREVIOUS datagram
# (pipelining, FS §2), so the driver remembers what it asked for last (`_pending`) and decodes
# each reply as the answer to that earlier request.
from array import array

from firmware.compat import const
from firmware import kernels as _K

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


# State words of TMC5130._s.  Their names (_NAMES) read as attributes (drv.lock_state); they
# are written only through the array (set_timeout() for the move limit).  Private but the two
# the hardware layer reads: a public const is a module global, in RAM on a board.
S_LOCK = const(0)          # lock_state
S_FLAGS = const(1)         # flags
_S_SEEN = const(2)         # flags_seen
_S_STATUS = const(3)       # status: last SPI_STATUS byte
_S_RAMP = const(4)         # ramp_stat: last RAMP_STAT (14 bits)
_S_DRV_HI = const(5)       # drv_hi: last DRV_STATUS bits 31..24
_S_CS = const(6)           # cs_actual: last actual current scale (DRV_STATUS[20:16])
_S_SG = const(7)           # sg_result: last stallGuard2 load value (DRV_STATUS[9:0])
_S_MOVE = const(8)         # move_ms: polls since the current move was commanded
_S_LAST_MOVE = const(9)    # last_move_ms: duration of the last completed move (polls)
_S_XFERS = const(10)       # transfers
_S_BAD = const(11)         # bad_replies
_S_BAD_RUN = const(12)     # consecutive implausible replies
_S_PENDING = const(13)     # what the previous datagram asked for (_PENDING_NONE: a write)
_S_NEXT = const(14)        # the register poll() reads next
_S_SETTLE = const(15)      # replies still ignored after a go-to
_S_HOME = const(16)        # 0 idle, 1 running into the stop, 2/3 re-referencing
_S_TIMEOUT = const(17)     # timeout_ms: a move's limit, polls (set_timeout)
_S_QF_RS = const(18)       # .flags after the last quiet RAMP_STAT reply (-1: none, see __init__)
_S_QF_DS = const(19)       # the same for DRV_STATUS
_S_HOMED = const(20)       # homed: XACTUAL agrees with the tang (cleared by every LOCK_FAULT)
_S_TIMEOUTS = const(21)    # timeouts
_S_STALLS = const(22)      # stalls
_S_LOCK_FAULTS = const(23)  # lock_faults
_S_WORDS = const(24)

_NAMES = ("lock_state", "flags", "flags_seen", "status", "ramp_stat", "drv_hi", "cs_actual",
          "sg_result", "move_ms", "last_move_ms", "transfers", "bad_replies", "_bad_run",
          "_pending", "_next_read", "_settle", "_home_phase", "timeout_ms", "_qf_rs", "_qf_ds",
          "homed", "timeouts", "stalls", "lock_faults")     # by word (a tuple: no dict in RAM)

# poll_plain / kernels.stp_poll: the result when the driver is re-referencing after homing
# (_home_phase 2, 3): poll() writes instead (_poll_homing); every other result is the new
# lock state
_R_HOMING = const(-1)


def _raise_s(s, bit):
    s[S_FLAGS] |= bit
    s[_S_SEEN] |= bit


def fault_plain(s):
    """Whatever went wrong, steps may have been lost: home before the next move."""
    s[_S_HOMED] = 0
    s[_S_HOME] = 0
    if s[S_LOCK] != LOCK_FAULT:
        s[S_LOCK] = LOCK_FAULT
        s[_S_LOCK_FAULTS] += 1


def stall_plain(s):
    hp = s[_S_HOME]
    if hp == 1:
        s[_S_HOME] = 2                    # the end stop: re-reference on the next poll
        return
    ls = s[S_LOCK]
    if hp == 0 and (ls == LOCKING or ls == UNLOCKING):
        s[_S_STALLS] += 1
        _raise_s(s, F_STALL)
        fault_plain(s)


def decode_plain(s, r, answered):
    """Decode the reply r as the answer to `answered`.  Returns 1 for a quiet reply
    (plausible, not all zero, no stall or stop event): one whose decode depends on nothing
    but the reply and .flags (poll() may skip decoding it again), else 0."""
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
            s[_S_BAD] = (s[_S_BAD] + 1) & 0x3FFFFFFF
            if s[_S_BAD_RUN] < 1000:
                s[_S_BAD_RUN] += 1
            if s[_S_BAD_RUN] >= _NO_RESPONSE_AFTER:
                _raise_s(s, F_NO_RESPONSE)
            return 0
    # .flags computed in a local and stored once (flags_seen once: every bit .flags ever
    # had is in flags_seen already, each setter ORs both)
    f = s[S_FLAGS]
    if not allzero:
        s[_S_BAD_RUN] = 0
        f &= ~F_NO_RESPONSE
    s[_S_STATUS] = st
    # SPI_STATUS reset_flag / driver_error are F_RESET / F_DRIVER_ERROR bit for bit
    f = (f & ~(F_RESET | F_DRIVER_ERROR)) | (st & (ST_RESET_FLAG | ST_DRIVER_ERROR))
    quiet = 0 if allzero else 1
    if answered == RAMP_STAT:
        s[S_FLAGS] = f
        s[_S_SEEN] |= f
        rs = (r[3] << 8) | r[4]
        s[_S_RAMP] = rs
        if rs & RS_EVENT_STOP_SG:
            stall_plain(s)
            quiet = 0
    elif answered == DRV_STATUS:
        hi = r[1]
        s[_S_DRV_HI] = hi
        s[_S_CS] = r[2] & 0x1F
        s[_S_SG] = ((r[3] & 0x03) << 8) | r[4]
        # ot, otpw, s2ga, s2gb are F_OT .. F_S2GB one bit up (checked at import)
        f = (f & ~_DS_FLAGS) | ((hi & _DS_SHIFTED) << 1)
        if hi & (DS_OLA | DS_OLB):
            f |= F_OPEN_LOAD
        s[S_FLAGS] = f
        s[_S_SEEN] |= f
        # stallGuard is meaningful only while moving (FS §6: at standstill it is not valid)
        if hi & DS_STALLGUARD:
            quiet = 0
            ls = s[S_LOCK]
            if ls == LOCKING or ls == UNLOCKING:
                stall_plain(s)
    else:
        s[S_FLAGS] = f
        s[_S_SEEN] |= f
    return quiet


def poll_plain(s, r, bus, q):
    """The plain twin of kernels.stp_poll: poll() up to its homing writes.  s = TMC5130._s,
    r = the 5-byte reply buffer, bus = (cs.value, spi.write_readinto, the RAMP_STAT and the
    DRV_STATUS read datagrams, r: the kernel hands the buffer on as an object), q = the last
    quiet RAMP_STAT reply (bytes 0..4) and DRV_STATUS reply (5..9).  One datagram: read
    RAMP_STAT and DRV_STATUS alternately (each reply carries the other one's data, FS §2), then
    the lock state machine.  Returns the lock state, or _R_HOMING (nothing done) while
    re-referencing after homing."""
    if s[_S_HOME] >= 2:
        return _R_HOMING
    # the read datagram, then its reply decoded unless it is the quiet reply already decoded
    # for that register (see TMC5130.__init__)
    nxt = s[_S_NEXT]
    cs = bus[0]
    cs(0)
    if nxt == RAMP_STAT:
        s[_S_NEXT] = DRV_STATUS
        bus[1](bus[2], bus[4])
    else:
        s[_S_NEXT] = RAMP_STAT
        bus[1](bus[3], bus[4])
    cs(1)
    s[_S_XFERS] = (s[_S_XFERS] + 1) & 0x3FFFFFFF
    answered = s[_S_PENDING]
    s[_S_PENDING] = nxt
    if answered == RAMP_STAT or answered == DRV_STATUS:
        o = 0 if answered == RAMP_STAT else 5
        qf = _S_QF_RS if answered == RAMP_STAT else _S_QF_DS
        if (s[S_FLAGS] == s[qf] and r[0] == q[o] and r[1] == q[o + 1] and r[2] == q[o + 2]
                and r[3] == q[o + 3] and r[4] == q[o + 4]):
            s[_S_STATUS] = r[0]
        elif decode_plain(s, r, answered):
            for i in range(5):
                q[o + i] = r[i]
            s[qf] = s[S_FLAGS]
        else:
            s[_S_QF_RS] = -1            # (a bad reply also changes what the other one means)
            s[_S_QF_DS] = -1
    else:
        s[_S_QF_RS] = -1
        s[_S_QF_DS] = -1
        decode_plain(s, r, answered)
    ls = s[S_LOCK]
    if s[S_FLAGS] & _LOSS_OF_CONTROL:
        # Driver off, shorted or silent: the tang position can no longer be vouched for.
        fault_plain(s)
        return s[S_LOCK]
    if ls & 1:                         # LOCKING or UNLOCKING (the odd states, checked below)
        m = s[_S_MOVE] + 1
        s[_S_MOVE] = m
        if s[_S_SETTLE] > 0:
            s[_S_SETTLE] -= 1
        elif (s[_S_STATUS] & ST_POSITION_REACHED) and s[_S_BAD_RUN] == 0:
            if s[_S_HOME] == 1:
                # travelled the whole way without meeting the stop: no reference
                _raise_s(s, F_HOME_FAILED)
                fault_plain(s)
                return s[S_LOCK]
            ls = LOCKED if ls == LOCKING else UNLOCKED
            s[S_LOCK] = ls
            s[_S_LAST_MOVE] = m
            return ls
        limit = s[_S_TIMEOUT]
        if s[_S_HOME] == 1:
            limit = limit + limit
        if m > limit:
            s[_S_TIMEOUTS] += 1
            _raise_s(s, F_LOCK_TIMEOUT)
            fault_plain(s)
            return s[S_LOCK]
    return ls


# the kernel where the runtime has viper, else the twin (test_stepper: they agree)
stp_poll = _K.stp_poll or poll_plain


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
        s = array("i", [0] * _S_WORDS)
        self._s = s
        self.lock_pos = lock_pos
        self.unlock_pos = unlock_pos
        self.stop_pos = stop_pos
        # homing target: past the stop from anywhere in the tang travel
        span = lock_pos - stop_pos if lock_pos > stop_pos else stop_pos - lock_pos
        step = span + _HOME_OVERTRAVEL
        self._home_target = stop_pos - step if stop_pos <= unlock_pos else stop_pos + step
        self._final = 0          # where to go after homing
        self.homings = 0
        s[_S_TIMEOUT] = timeout_ms
        self.fclk_hz = fclk_hz
        self.ramp = ramp_registers(profile, fclk_hz)
        s[S_LOCK] = UNLOCKED
        self.version = 0         # IOIN[31:24] read by init()
        s[_S_PENDING] = _PENDING_NONE
        s[_S_NEXT] = RAMP_STAT
        # poll()'s two read datagrams, constant (address byte, zero data): no byte stores
        w_rs = bytearray(5)
        w_rs[0] = RAMP_STAT
        w_ds = bytearray(5)
        w_ds[0] = DRV_STATUS
        self._bus = (self._cs, self._xfer_spi, w_rs, w_ds, self._r)
        # The last "quiet" reply decoded for each of the two polled registers (good, no stall
        # or stop event: RAMP_STAT in bytes 0..4, DRV_STATUS in 5..9) and .flags as that
        # decode left them (_S_QF_RS, _S_QF_DS).  The same reply again with the same flags
        # decodes to exactly the same state (the decode is a function of the reply and the
        # flags there), so poll() skips the decode: a clutch at rest answers the same two
        # replies for seconds.  Any other datagram (_xfer) forgets both (flags -1).
        self._q = bytearray(10)
        s[_S_QF_RS] = -1
        s[_S_QF_DS] = -1
        self._poll = stp_poll

    def __getattr__(self, name):
        # Only called for names that are no instance attribute: the state words' names
        # (_NAMES).  Not for the tick, which reads self._s itself.
        try:
            return self._s[_NAMES.index(name)]
        except ValueError:
            raise AttributeError(name)

    def set_timeout(self, ms):
        """The limit of a move (timeout_ms), polls (background)."""
        self._s[_S_TIMEOUT] = ms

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
        s = self._s
        s[_S_XFERS] = (s[_S_XFERS] + 1) & 0x3FFFFFFF   # stays a small int (31-bit port)
        s[_S_QF_RS] = -1        # poll()'s quiet-reply shortcut: not across another datagram
        s[_S_QF_DS] = -1
        decode_plain(s, self._r, s[_S_PENDING])
        s[_S_PENDING] = _PENDING_NONE if addr_byte & _WRITE else addr_byte

    def _raise(self, bit):
        _raise_s(self._s, bit)

    def _fault(self):
        fault_plain(self._s)

    # ------------------------------------------------------------------ tick API
    def poll(self):
        """One datagram: read RAMP_STAT and DRV_STATUS alternately (each reply carries the other
        one's data, FS §2), then step the lock state machine (stp_poll).  Returns .lock_state.
        While re-referencing after homing it writes instead (2 datagrams, then 1)."""
        r = self._poll(self._s, self._r, self._bus, self._q)
        if r == _R_HOMING:
            return self._poll_homing(self._s[_S_HOME])
        return r

    def _poll_homing(self, hp):
        """poll() while re-referencing after homing (_home_phase 2, 3): writes, no read."""
        s = self._s
        if hp == 2:
            # at the end stop (the ramp is held by the sg stop event): define XACTUAL there and
            # aim at the real target
            self._xfer(_WRITE | XACTUAL, self.stop_pos)
            self._xfer(_WRITE | XTARGET, self._final)
            s[_S_HOME] = 3
            return s[S_LOCK]
        if hp == 3:
            self._xfer(_WRITE | RAMP_STAT, RS_EVENT_STOP_SG)   # release the stop: move on
            s[_S_RAMP] &= ~RS_EVENT_STOP_SG
            s[_S_HOME] = 0
            s[_S_HOMED] = 1
            self.homings += 1
            s[_S_MOVE] = 0
            s[_S_SETTLE] = _SETTLE
        return s[S_LOCK]

    def lock(self):
        """Go to the lock position (no flexion, seed §2.4).  One datagram unless already there."""
        ls = self._s[S_LOCK]
        if ls == LOCKED or ls == LOCKING:
            return
        self._go(self.lock_pos, LOCKING)

    def unlock(self):
        """Go to the unlock position (knee free).  One datagram unless already there."""
        ls = self._s[S_LOCK]
        if ls == UNLOCKED or ls == UNLOCKING:
            return
        self._go(self.unlock_pos, UNLOCKING)

    def _go(self, target, state):
        s = self._s
        if s[S_FLAGS] & F_DRIVER_ERROR:
            # GSTAT drv_err is latched (FS §4): read and write back ones so a cleared condition
            # (cooled down) stops reporting; a persisting one sets it again.
            self._xfer(GSTAT, 0)
            self._xfer(_WRITE | GSTAT, 0x02)
            s[S_FLAGS] &= ~F_DRIVER_ERROR
        if s[S_LOCK] == LOCK_FAULT and (s[_S_RAMP] & RS_EVENT_STOP_SG):
            # release a stallGuard stop before retrying (write-1-to-clear; FS §4/§6 ⚠)
            self._xfer(_WRITE | RAMP_STAT, RS_EVENT_STOP_SG)
            s[_S_RAMP] &= ~RS_EVENT_STOP_SG
        s[S_FLAGS] &= ~(F_STALL | F_LOCK_TIMEOUT | F_HOME_FAILED)
        if s[_S_HOMED]:
            self._xfer(_WRITE | XTARGET, target)
        else:
            # home first: run into the end stop with sg_stop armed (SW_MODE bit 10)
            self._final = target
            s[_S_HOME] = 1
            self._xfer(_WRITE | XTARGET, self._home_target)
        s[S_LOCK] = state
        s[_S_MOVE] = 0
        s[_S_SETTLE] = _SETTLE

    def clear_seen(self):
        s = self._s
        s[_S_SEEN] = s[S_FLAGS]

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
        s = self._s
        s[_S_XFERS] = (s[_S_XFERS] + 1) & 0x3FFFFFFF
        s[_S_QF_RS] = -1
        s[_S_QF_DS] = -1
        decode_plain(s, self._r, s[_S_PENDING])
        s[_S_PENDING] = _PENDING_NONE

    def read_reg(self, addr):
        """Read a register (background): two datagrams (FS §2); returns the unsigned 32-bit value
        or -1 if the reply was implausible."""
        self._xfer(addr, 0)
        self._xfer(addr, 0)
        r = self._r
        if self._s[_S_BAD_RUN]:
            return -1
        return (r[1] << 24) | (r[2] << 16) | (r[3] << 8) | r[4]

    def init(self, homed=False):
        """Bring-up (background): clear the reset flag, configure driver and ramp (FS §10),
        positioning mode, XACTUAL := unlock position.  Unless `homed` says the tang is known to
        be at the unlock position, it then starts homing against the tang's end stop followed by
        the move to the unlock position (lock_state UNLOCKING until poll() confirms UNLOCKED).  Returns True on success; on failure sets F_INIT_FAILED and LOCK_FAULT."""
        s = self._s
        s[_S_BAD_RUN] = 0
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
        s[_S_NEXT] = RAMP_STAT
        s[_S_MOVE] = 0
        if chop != CHOPCONF_VALUE:
            self._raise(F_INIT_FAILED)
            self._fault()
            return False
        s[S_FLAGS] &= ~(F_INIT_FAILED | F_STALL | F_LOCK_TIMEOUT | F_RESET | F_HOME_FAILED)
        s[_S_HOME] = 0
        s[_S_HOMED] = 1 if homed else 0
        s[_S_SEEN] = s[S_FLAGS]               # the power-up reset_flag is expected: start afresh
        if homed:
            s[S_LOCK] = UNLOCKED
        else:
            # where the tang is, is unknown: home now and end up unlocked (poll() finishes it)
            s[S_LOCK] = LOCK_FAULT
            self._go(self.unlock_pos, UNLOCKING)
        return True


# _decode() and poll() rely on these bit layouts (const copies folded into the bytecode)
if ((ST_RESET_FLAG, ST_DRIVER_ERROR) != (F_RESET, F_DRIVER_ERROR)
        or (DS_OT << 1, DS_OTPW << 1, DS_S2GA << 1, DS_S2GB << 1) != (F_OT, F_OTPW, F_S2GA, F_S2GB)
        or _DS_SHIFTED != DS_OT | DS_OTPW | DS_S2GA | DS_S2GB
        or _DS_FLAGS != F_OT | F_OTPW | F_S2GA | F_S2GB | F_OPEN_LOAD
        or [v & 1 for v in (UNLOCKED, LOCKING, LOCKED, UNLOCKING, LOCK_FAULT)] != [0, 1, 0, 1, 0]):
    raise ImportError("stepper: a bit layout that _decode / poll rely on changed")
