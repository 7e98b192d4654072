# SD-card logger: one fixed-size binary record per control cycle (seed Sections 4.8 and 6:
# "the Phoenix exoskeleton saves data at the control loop frequency from all the sensors, motors,
# and state information to a local SD card"), written through MicroPython's block-device protocol
# (readblocks / writeblocks / ioctl, 512-byte blocks, as micropython-lib's sdcard.py exposes it).
#
# The record schema is defined once here (RECORD_FIELDS); host_tools/logfmt.py and the app
# telemetry (firmware/protocol.py T_TELEMETRY) import it.  Card and block layout:
# docs/card-layout.md.
#
#   tick side  append(rec): packs the record into the block being filled in a RAM ring of
#              512-byte blocks; a full block is handed to the background.  Allocation-free.
#              If no free block is left the record is dropped and counted (.lost); the next block
#              header carries the cumulative loss count, so the loss is itself logged.
#   background background(): seals full blocks (magic, seq, CRC-32) and writes a bounded number
#              per call; OSError -> count, keep the block, retry next call; end of the log region
#              -> flag F_FULL and stop (further records are counted as lost).
#
# Tick/background sharing: a block's state byte is set 0 -> 1 only by the tick (block complete)
# and 1 -> 0 only by the background (block on the card), so neither side needs a lock.
import struct
from array import array

from firmware.compat import const
from firmware import kernels as _K

try:
    from binascii import crc32 as _crc32  # present on CPython and both MicroPython ports
except ImportError:  # a board build without it
    from firmware.fixed import crc32 as _crc32

# --- the record schema (one entry per field, in record order) ------------------------------------
# Units: docs/architecture.md.  Narrow fields ("B", "H") are masked/saturated by pack_record so
# a wild value never raises in the tick; every "i" field must stay within +-2**30 (small int on
# a 32-bit port).
RECORD_FIELDS = (
    ("tick", "i"),                 # control-cycle counter since boot (1 kHz)
    ("time_ms", "i"),              # ms since entry into the current state (FSM t_ms)
    ("state", "B"),                # FSM state (firmware/control/fsm.py)
    ("swing", "B"),                # swing leg: 0 left, 1 right
    ("knee_lock_l", "B"),          # knee clutch lock_state (stepper driver: 0 unlocked .. 4 fault)
    ("knee_lock_r", "B"),
    ("hip_l_mdeg", "i"),           # the four AS5048A angles
    ("hip_r_mdeg", "i"),
    ("knee_l_mdeg", "i"),
    ("knee_r_mdeg", "i"),
    ("pitch_mdeg", "i"),           # torso pitch from the IMU, + = leaning forward
    ("hip_ref_l_mdeg", "i"),       # commanded hip angles (spline sample or set point)
    ("hip_ref_r_mdeg", "i"),
    ("torque_cmd_l_mnm", "i"),     # commanded hip torques
    ("torque_cmd_r_mnm", "i"),
    ("drive_pos_l_mdeg", "i"),     # drive feedback (TPDO)
    ("drive_pos_r_mdeg", "i"),
    ("drive_vel_l_mdeg_s", "i"),
    ("drive_vel_r_mdeg_s", "i"),
    ("drive_torque_l_mnm", "i"),
    ("drive_torque_r_mnm", "i"),
    ("tick_us", "H"),              # duration of the previous tick, saturated at 65535
    ("buttons", "B"),              # held pilot buttons (protocol HELD_* bits)
    ("event", "B"),                # pilot event consumed this tick (protocol EV_*), 0 = none
    ("faults", "i"),               # fault flag bits (bits 0..29)
    ("param_seq", "H"),            # active parameter-set generation, low 16 bits: a change marks
    #                                the tick a new parameter set took effect
)
RECORD_FORMAT = "<" + "".join([f[1] for f in RECORD_FIELDS])
RECORD_SIZE = struct.calcsize(RECORD_FORMAT)
RECORD_NAMES = tuple([f[0] for f in RECORD_FIELDS])
N_FIELDS = len(RECORD_FIELDS)
SCHEMA_VERSION = const(1)

# Field indices for the code that fills a record (rec[I_TICK] = ...).
I_TICK = const(0)
I_TIME_MS = const(1)
I_STATE = const(2)
I_SWING = const(3)
I_KNEE_LOCK_L = const(4)
I_KNEE_LOCK_R = const(5)
I_HIP_L = const(6)
I_HIP_R = const(7)
I_KNEE_L = const(8)
I_KNEE_R = const(9)
I_PITCH = const(10)
I_HIP_REF_L = const(11)
I_HIP_REF_R = const(12)
I_TORQUE_CMD_L = const(13)
I_TORQUE_CMD_R = const(14)
I_DRIVE_POS_L = const(15)
I_DRIVE_POS_R = const(16)
I_DRIVE_VEL_L = const(17)
I_DRIVE_VEL_R = const(18)
I_DRIVE_TORQUE_L = const(19)
I_DRIVE_TORQUE_R = const(20)
I_TICK_US = const(21)
I_BUTTONS = const(22)
I_EVENT = const(23)
I_FAULTS = const(24)
I_PARAM_SEQ = const(25)

# pack_record() spells the fields out (one pack_into call, no *args tuple): keep it in step.
_PACKED_AS = "<iiBBBBiiiiiiiiiiiiiiiHBBiH"
if RECORD_FORMAT != _PACKED_AS or N_FIELDS != 26:
    raise ImportError("sdlog: pack_record() does not match RECORD_FIELDS")


def pack_record(buf, off, rec):
    """Pack rec (array('i') in schema order) at buf[off:off+RECORD_SIZE].  Tick-safe: no
    allocation, never raises for any int32 values."""
    tu = rec[21]
    if tu > 65535:
        tu = 65535
    elif tu < 0:
        tu = 0
    struct.pack_into(_PACKED_AS, buf, off, rec[0], rec[1], rec[2] & 0xFF, rec[3] & 0xFF,
                     rec[4] & 0xFF, rec[5] & 0xFF, rec[6], rec[7], rec[8], rec[9], rec[10],
                     rec[11], rec[12], rec[13], rec[14], rec[15], rec[16], rec[17], rec[18],
                     rec[19], rec[20], tu, rec[22] & 0xFF, rec[23] & 0xFF, rec[24],
                     rec[25] & 0xFFFF)


def _probe_record():
    # a record that exercises every field's width, sign and saturation
    from array import array

    rec = array("i", [0] * N_FIELDS)
    for k in range(N_FIELDS):
        rec[k] = (-1 if k & 1 else 1) * (0x1234567 + k * 0x10203)
    rec[21] = 70000
    return rec


# The viper kernel (firmware/kernels.py) replaces the plain twin above where the runtime has it,
# after proving at import that both write the same bytes (test_kernels.py checks many records).
if _K.pack_record is not None:
    _a = bytearray(RECORD_SIZE)
    _b = bytearray(RECORD_SIZE)
    _r = _probe_record()
    pack_record(_a, 0, _r)
    _K.pack_record(_b, 0, _r)
    if _a != _b:
        raise ImportError("sdlog: the viper pack_record disagrees with the plain twin")
    pack_record_plain = pack_record
    pack_record = _K.pack_record
    _a = _b = _r = None
else:
    pack_record_plain = pack_record


# --- block layout ------------------------------------------------------------------------------
BLOCK_SIZE = const(512)
MAGIC = const(0x4C50)          # b"PL" little-endian
HEADER_FORMAT = "<HBBIIBBBB"   # magic, schema, record size, seq, lost, count, flags, kind, 0
HEADER_SIZE = const(16)
CRC_OFFSET = const(508)        # CRC-32 (IEEE, binascii.crc32) of bytes 0..507, little-endian
RECORDS_PER_BLOCK = (CRC_OFFSET - HEADER_SIZE) // RECORD_SIZE  # 6
# the same two numbers folded into append()'s bytecode (a module global costs a dict lookup)
_REC_SIZE = const(82)
_REC_PER_BLOCK = const(6)
if _REC_SIZE != RECORD_SIZE or _REC_PER_BLOCK != RECORDS_PER_BLOCK:
    raise ImportError("sdlog: _REC_SIZE / _REC_PER_BLOCK out of date")
_OFF_SEQ = const(4)
_OFF_LOST = const(8)
_OFF_COUNT = const(12)
_OFF_FLAGS = const(13)
_OFF_KIND = const(14)

# block flags
BF_PARTIAL = const(1)          # sealed by flush()/close() before it was full
BF_SESSION_START = const(2)    # first block written after boot (tick counter restarted)
BF_AFTER_LOSS = const(4)       # records were dropped between the previous block and this one
BF_END = const(8)              # the last block of a session closed by close(): the log ends here

# block kinds (header byte 14; byte 15 stays 0)
KIND_RECORDS = const(0)        # count records of RECORD_SIZE bytes from HEADER_SIZE
KIND_PARAMS = const(1)         # a parameter-set dump (log_params), count 0:
PARAMS_FORMAT = "<HIiH"        #   param_seq u16, table CRC-32 u32, tick i32, n u16,
PARAMS_SIZE = const(12)        #   then n values as i32 (params.TABLE order)
PARAMS_MAX = (CRC_OFFSET - HEADER_SIZE - PARAMS_SIZE) // 4  # 120 values

# driver flags (.flags)
F_WRITE_ERROR = const(1)       # a writeblocks raised OSError (block kept, retried)
F_FULL = const(2)              # end of the log region: logging stopped
F_READ_ERROR = const(4)        # resume() could not read the card
F_OVERFLOW = const(8)          # the RAM ring overflowed at least once (see .lost)

# Non-standard ioctl (MicroPython's block-device ops are 1..6): returns non-zero while the card
# is busy programming, so background() can skip instead of blocking.  Real drivers that do not
# know it return None/0, which reads as "not busy" - their writeblocks then simply blocks.
IOCTL_BUSY = const(0x50)

_ST_FREE = const(0)
_ST_FULL = const(1)

# The tick side's ring bookkeeping, in one array('i') (SdLog._t) that the sd_put kernel reads
# and writes (docs/performance.md 10.11).  Slot numbers are spelled out in the kernel: keep them.
_T_FILL = const(0)      # ring block being filled
_T_NREC = const(1)      # records in it
_T_RECORDS = const(2)   # records accepted into the ring (accepted())
_T_GO = const(3)        # 1: sd_put may store, open and close blocks alone: no flush request,
#                         not stopped, no loss since the last block was opened (then .lost is
#                         _T_LOST); 0: SdLog.append's Python path does it (and sets _T_GO again)
_T_LOST = const(4)      # .lost when the last block was opened: the next header's loss count
_T_BFLAGS = const(5)    # BF_* of the block being filled
_T_RB = const(6)        # ring_blocks
_T_CLOSED = const(7)    # blocks closed by the tick since boot (pending() = that - _freed)
_T_STATE = const(8)     # + b: block b's state, _ST_FREE / _ST_FULL (set 0 -> 1 only by the
#                         tick, 1 -> 0 only by the background)


def sd_put_plain(ring, t, rec, src):
    """The plain twin of kernels.sd_put: rec's fields gathered from src = (meas, out, pairs)
    (pairs: hw._LOG_MAP, byte pairs (record index, source index, bit 7 = out), 0xFF at the
    end), then, while t[_T_GO], the record stored in the open ring block (opened and closed
    here) as SdLog.append stores it.  Returns 0 (not stored: SdLog.append must take it), 1
    (stored) or 2 (stored and the block closed)."""
    meas = src[0]
    out = src[1]
    pairs = src[2]
    i = 0
    while pairs[i] != 0xFF:
        j = pairs[i + 1]
        if j & 0x80:
            rec[pairs[i]] = out[j & 0x7F]
        else:
            rec[pairs[i]] = meas[j]
        i += 2
    if not t[_T_GO]:
        return 0
    b = t[_T_FILL]
    n = t[_T_NREC]
    base = b * BLOCK_SIZE
    if n == 0:
        if t[_T_STATE + b] != _ST_FREE:
            return 0
        struct.pack_into("<I", ring, base + _OFF_LOST, t[_T_LOST])
    pack_record(ring, base + HEADER_SIZE + n * _REC_SIZE, rec)
    n += 1
    t[_T_RECORDS] += 1
    if n < _REC_PER_BLOCK:
        t[_T_NREC] = n
        return 1
    ring[base + _OFF_COUNT] = n
    ring[base + _OFF_FLAGS] = t[_T_BFLAGS]
    t[_T_BFLAGS] = 0
    t[_T_NREC] = 0
    t[_T_STATE + b] = _ST_FULL
    t[_T_CLOSED] += 1
    b += 1
    if b >= t[_T_RB]:
        b = 0
    t[_T_FILL] = b
    return 2


sd_put = _K.sd_put or sd_put_plain


def block_crc(buf, base=0):
    return _crc32(memoryview(buf)[base:base + CRC_OFFSET]) & 0xFFFFFFFF


def block_valid(buf, base=0):
    """Header magic/schema/size right and CRC-32 matches (background / host)."""
    magic, schema, rsize = struct.unpack_from("<HBB", buf, base)
    if magic != MAGIC or schema != SCHEMA_VERSION or rsize != RECORD_SIZE:
        return False
    if buf[base + _OFF_COUNT] > RECORDS_PER_BLOCK or buf[base + _OFF_KIND] > KIND_PARAMS:
        return False
    return struct.unpack_from("<I", buf, base + CRC_OFFSET)[0] == block_crc(buf, base)


class SdLog:
    """ring: where the RAM ring lives - None: a bytearray on the GC heap; else a writable buffer
    of ring_blocks * BLOCK_SIZE bytes the board provides outside the heap (firmware/board.py: the
    STM32F405's CCM RAM).  Such memory may be out of the SD DMA's reach (the F405's CCM is), so
    background() then copies each block into a 512-byte heap buffer before writeblocks()."""

    def __init__(self, bdev, first_block=0, n_blocks=None, ring_blocks=8, max_writes=4,
                 resume=True, ring=None):
        self.bdev = bdev
        self.first_block = first_block
        if n_blocks is None:
            n_blocks = bdev.ioctl(4, 0) - first_block
        self.n_blocks = n_blocks
        self.end_block = first_block + n_blocks
        self.ring_blocks = ring_blocks
        self.max_writes = max_writes           # blocks written per background() call
        if ring is None:
            self.ring = bytearray(ring_blocks * BLOCK_SIZE)
            self._bounce = None
        else:
            if len(ring) < ring_blocks * BLOCK_SIZE:
                raise ValueError("sdlog: ring buffer smaller than ring_blocks blocks")
            self.ring = ring
            self._bounce = bytearray(BLOCK_SIZE)
        self._mv = memoryview(self.ring)
        if ring is not None:                 # boot: memory of unknown content
            for b in range(ring_blocks):
                self._mv[b * BLOCK_SIZE:(b + 1) * BLOCK_SIZE] = self._bounce
        self._sealed = bytearray(ring_blocks)  # background: header+CRC already computed
        # tick side: fill block, records in it, accepted, block states ... (_T_* above)
        t = array("i", [0] * (_T_STATE + ring_blocks))
        t[_T_BFLAGS] = BF_SESSION_START
        t[_T_RB] = ring_blocks
        self._t = t
        self._flush_req = 0
        self.stopped = 0
        self.lost = 0           # records dropped (ring full, or after the card stopped)
        # background side
        self._wr = 0            # next ring block to write
        self.next_block = first_block
        self.seq = 0            # sequence number of the next block written
        self.flags = 0
        self.write_errors = 0
        self.blocks_written = 0
        self.busy_skips = 0
        self._end_queued = 0    # close() has queued the session's end block
        self._freed = 0         # blocks handed back to the tick (pending(): see _T_CLOSED)
        # parameter dump (background only): one block, written before the next ring block
        self._pbuf = bytearray(BLOCK_SIZE)
        self.params_pending = 0
        self.params_written = 0
        if resume:
            self.resume()
        self._go()

    # ------------------------------------------------------------------ background
    def _probe(self, k, buf):
        # block first_block + k is a valid log block; returns its seq or -1
        try:
            self.bdev.readblocks(self.first_block + k, buf)
        except OSError:
            self.flags |= F_READ_ERROR
            return -1
        if not block_valid(buf):
            return -1
        return struct.unpack_from("<I", buf, _OFF_SEQ)[0]

    def resume(self):
        """Continue after the log already on the card instead of overwriting it (background, at
        boot).  The log is a prefix of the region whose block k carries seq0 + k; binary search
        for its end costs O(log n) reads.  A torn last block (power cut) ends the prefix and is
        overwritten."""
        buf = bytearray(BLOCK_SIZE)
        seq0 = self._probe(0, buf)
        if seq0 < 0:
            self.next_block = self.first_block
            self.seq = 0
            return 0
        lo = 0
        hi = self.n_blocks
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._probe(mid, buf) == seq0 + mid:
                lo = mid
            else:
                hi = mid
        self.next_block = self.first_block + lo + 1
        self.seq = seq0 + lo + 1
        return lo + 1

    def _seal(self, b):
        base = b * BLOCK_SIZE
        ring = self.ring
        n = ring[base + _OFF_COUNT]
        struct.pack_into("<HBBI", ring, base, MAGIC, SCHEMA_VERSION, RECORD_SIZE, self.seq)
        ring[base + _OFF_KIND] = KIND_RECORDS
        ring[base + 15] = 0
        for i in range(base + HEADER_SIZE + n * RECORD_SIZE, base + CRC_OFFSET):
            ring[i] = 0
        struct.pack_into("<I", ring, base + CRC_OFFSET, block_crc(ring, base))
        self._sealed[b] = 1

    def _busy(self):
        try:
            return self.bdev.ioctl(IOCTL_BUSY, 0)
        except OSError:
            return 0

    def log_params(self, param_seq, table_crc, values, tick):
        """Background: queue a parameter-dump block (KIND_PARAMS) for the set that has just
        started to run; background() writes it before the next ring block.  Returns 0 (nothing
        queued) while the previous dump is still waiting or the log has stopped."""
        if self.params_pending or self.stopped:
            return 0
        buf = self._pbuf
        for i in range(BLOCK_SIZE):
            buf[i] = 0
        n = len(values)
        if n > PARAMS_MAX:
            n = PARAMS_MAX
        struct.pack_into(PARAMS_FORMAT, buf, HEADER_SIZE, param_seq & 0xFFFF,
                         table_crc & 0xFFFFFFFF, tick, n)
        for i in range(n):
            struct.pack_into("<i", buf, HEADER_SIZE + PARAMS_SIZE + 4 * i, values[i])
        self.params_pending = 1
        return 1

    def _seal_params(self):
        buf = self._pbuf
        struct.pack_into("<HBBIIBBBB", buf, 0, MAGIC, SCHEMA_VERSION, RECORD_SIZE, self.seq,
                         self.lost, 0, 0, KIND_PARAMS, 0)
        struct.pack_into("<I", buf, CRC_OFFSET, block_crc(buf))

    def background(self):
        """Write up to max_writes blocks: a queued parameter dump first, then completed ring
        blocks in order.  Returns the number written."""
        if self.stopped:
            return 0
        written = 0
        while written < self.max_writes:
            b = -1 if self.params_pending else self._wr
            if b >= 0 and self._t[_T_STATE + b] != _ST_FULL:
                break
            if self.next_block >= self.end_block:
                self._stop_full()
                break
            if self._busy():
                self.busy_skips += 1
                break
            if b < 0:
                self._seal_params()
                data = self._pbuf
            else:
                if not self._sealed[b]:
                    self._seal(b)
                base = b * BLOCK_SIZE
                data = self._mv[base:base + BLOCK_SIZE]
                if self._bounce is not None:
                    self._bounce[:] = data      # out of a memory the DMA may not reach
                    data = self._bounce
            try:
                self.bdev.writeblocks(self.next_block, data)
            except OSError:
                self.write_errors += 1
                self.flags |= F_WRITE_ERROR
                break  # keep the block, retry on a later call
            if b < 0:
                self.params_pending = 0
                self.params_written += 1
            else:
                self._sealed[b] = 0
                self._t[_T_STATE + b] = _ST_FREE
                self._freed += 1
                self._wr = (b + 1) % self.ring_blocks
            self.next_block += 1
            self.seq += 1
            self.blocks_written += 1
            written += 1
        return written

    def _stop_full(self):
        # The region is used up: flag, stop, and count what can no longer be stored.  stopped
        # before _T_GO = 0: a tick between the two sees one or the other and stops.
        self.flags |= F_FULL
        self.stopped = 1
        t = self._t
        t[_T_GO] = 0
        self.params_pending = 0
        for b in range(self.ring_blocks):
            if t[_T_STATE + b] == _ST_FULL:
                self.lost += self.ring[b * BLOCK_SIZE + _OFF_COUNT]
                t[_T_STATE + b] = _ST_FREE
                self._freed += 1

    def pending(self):
        """Blocks waiting in the ring for the card: those the tick closed minus those the
        background handed back (each counter has one writer, so neither side needs a lock)."""
        return self._t[_T_CLOSED] - self._freed

    def accepted(self):
        """Records accepted into the ring since boot."""
        return self._t[_T_RECORDS]

    def in_ram(self):
        """Records in the ring, not on the card yet: the open block's and the full blocks'."""
        t = self._t
        n = t[_T_NREC]
        for b in range(self.ring_blocks):
            if t[_T_STATE + b]:
                n += self.ring[b * BLOCK_SIZE + _OFF_COUNT]
        return n

    def flush(self):
        """Ask the tick to seal the partial block at its next append(), then write what is
        ready.  Use close() when the tick is stopped."""
        self._flush_req = 1
        self._t[_T_GO] = 0      # after the request: a tick between the two sees the request
        return self.background()

    def close(self, max_calls=64):
        """Shutdown (tick stopped): seal the partial block, then queue the session's end block
        (no records, flag BF_END, the final loss count in its header - so a reader can tell a
        log that ended here from one cut short), write everything pending.  Returns what is
        still outstanding (0 = all on the card); call again while the card is busy.  The end
        block is queued once: close() ends the session (a reboot starts the next one)."""
        t = self._t
        if t[_T_NREC]:
            self._close_block(BF_PARTIAL)
        calls = 0
        while not self.stopped:
            fill = t[_T_FILL]
            if not self._end_queued and t[_T_STATE + fill] == _ST_FREE:
                struct.pack_into("<I", self.ring, fill * BLOCK_SIZE + _OFF_LOST, self.lost)
                if self.lost != t[_T_LOST]:
                    t[_T_BFLAGS] |= BF_AFTER_LOSS
                t[_T_LOST] = self.lost
                self._close_block(BF_PARTIAL | BF_END)
                self._end_queued = 1
            if not (self.pending() or self.params_pending) or calls >= max_calls:
                break
            self.background()
            calls += 1
        self._go()
        if self.stopped:
            return 0
        return self.pending() + self.params_pending + (0 if self._end_queued else 1)

    # ------------------------------------------------------------------ tick
    def _close_block(self, extra):
        t = self._t
        b = t[_T_FILL]
        base = b * BLOCK_SIZE
        self.ring[base + _OFF_COUNT] = t[_T_NREC]
        self.ring[base + _OFF_FLAGS] = t[_T_BFLAGS] | extra
        t[_T_BFLAGS] = 0
        t[_T_NREC] = 0
        t[_T_STATE + b] = _ST_FULL
        t[_T_CLOSED] += 1
        t[_T_FILL] = (b + 1) % self.ring_blocks

    def _go(self):
        # _T_GO: may sd_put store alone (no flush request, not stopped, no loss unrecorded)?
        t = self._t
        t[_T_GO] = 0 if self._flush_req or self.stopped or self.lost != t[_T_LOST] else 1

    def append(self, rec):
        """Tick: log one record (array('i') of N_FIELDS in schema order).  Returns 1 if stored
        in the ring, 0 if dropped (counted in .lost).  Allocation-free, never raises.
        (DriverHw.log stores through sd_put first, the same bookkeeping in one kernel call, and
        comes here when that returns 0.)"""
        t = self._t
        if self._flush_req:
            self._flush_req = 0
            if t[_T_NREC]:
                self._close_block(BF_PARTIAL)
        if self.stopped:
            if t[_T_NREC]:  # the open block can no longer reach the card either
                self.lost += t[_T_NREC]
                t[_T_NREC] = 0
            self.lost += 1
            self._go()
            return 0
        b = t[_T_FILL]
        base = b * BLOCK_SIZE
        n = t[_T_NREC]
        if n == 0:
            if t[_T_STATE + b] != _ST_FREE:
                self.lost += 1
                self.flags |= F_OVERFLOW
                self._go()
                return 0
            # open the block: it records the loss count before its first record
            struct.pack_into("<I", self.ring, base + _OFF_LOST, self.lost)
            if self.lost != t[_T_LOST]:
                t[_T_BFLAGS] |= BF_AFTER_LOSS
                t[_T_LOST] = self.lost
        pack_record(self.ring, base + HEADER_SIZE + n * _REC_SIZE, rec)
        n += 1
        t[_T_NREC] = n
        t[_T_RECORDS] += 1
        if n == _REC_PER_BLOCK:
            self._close_block(0)
        self._go()
        return 1
