# SD logger: schema, block format, ring overflow accounting, write failures, card full, torn
# blocks and resume.  Runs under CPython (pytest) and both MicroPython ports (mp_runner.py).
# The checks decode the card with struct + binascii.crc32 directly, not with the driver's own
# helpers, so a wrong CRC range or header offset in the driver shows up here.
import struct
from array import array
import binascii

from firmware.compat import heap_lock, heap_unlock, mem_alloc
from firmware.drivers import sdlog as S
from hil_bench.stand_ins.chips.ramdisk import RamBlockDev


def _rec(i):
    r = array("i", [0] * S.N_FIELDS)
    r[S.I_TICK] = i
    r[S.I_TIME_MS] = i % 1000
    r[S.I_STATE] = i % 13
    r[S.I_SWING] = i & 1
    r[S.I_HIP_L] = -40000 + i
    r[S.I_HIP_R] = 130000 - i
    r[S.I_TORQUE_CMD_L] = -152000
    r[S.I_TORQUE_CMD_R] = 152000
    r[S.I_TICK_US] = 300 + (i % 50)
    r[S.I_FAULTS] = (1 << 29) | i
    r[S.I_PARAM_SEQ] = 7
    return r


def _blocks(dev, first=0, n=None):
    """Independent decoder: list of (block_no, seq, lost, flags, [records]) for every block
    whose magic and CRC-32 (binascii) check; and the list of bad block numbers."""
    if n is None:
        n = dev.nblocks - first
    good = []
    bad = []
    for b in range(first, first + n):
        base = b * 512
        blk = dev.data[base:base + 512]
        if blk[0] == 0xFF and blk[1] == 0xFF:
            continue  # erased
        magic, schema, rsize, seq, lost, count, flags = struct.unpack_from("<HBBIIBB", blk, 0)
        crc = struct.unpack_from("<I", blk, 508)[0]
        if magic != 0x4C50 or crc != (binascii.crc32(blk[0:508]) & 0xFFFFFFFF):
            bad.append(b)
            continue
        assert schema == S.SCHEMA_VERSION and rsize == S.RECORD_SIZE
        recs = []
        for k in range(count):
            recs.append(struct.unpack_from(S.RECORD_FORMAT, blk, 16 + k * rsize))
        good.append((b, seq, lost, flags, recs))
    return good, bad


def _ticks(blocks):
    out = []
    for blk in blocks:
        for r in blk[4]:
            out.append(r[0])
    return out


def test_crc32_available_with_fact_sheet_check_value():
    # ble_uart.md section 6: CRC-32/ISO-HDLC check("123456789") = 0xCBF43926
    assert binascii.crc32(b"123456789") & 0xFFFFFFFF == 0xCBF43926


def test_schema_fits_block():
    assert S.RECORD_FORMAT == "<" + "".join([f[1] for f in S.RECORD_FIELDS])
    assert S.RECORD_SIZE == struct.calcsize(S.RECORD_FORMAT) == 82
    assert S.RECORDS_PER_BLOCK == 6
    assert S.HEADER_SIZE + S.RECORDS_PER_BLOCK * S.RECORD_SIZE <= S.CRC_OFFSET
    assert S.CRC_OFFSET + 4 == S.BLOCK_SIZE == 512
    assert struct.calcsize(S.HEADER_FORMAT) == S.HEADER_SIZE
    names = [f[0] for f in S.RECORD_FIELDS]
    for need in ("tick", "time_ms", "state", "swing", "knee_lock_l", "knee_lock_r", "hip_l_mdeg",
                 "hip_r_mdeg", "knee_l_mdeg", "knee_r_mdeg", "pitch_mdeg", "hip_ref_l_mdeg",
                 "hip_ref_r_mdeg", "torque_cmd_l_mnm", "torque_cmd_r_mnm", "drive_pos_l_mdeg",
                 "drive_vel_r_mdeg_s", "drive_torque_r_mnm", "tick_us", "faults", "param_seq"):
        assert need in names
    assert names.index("faults") == S.I_FAULTS and names.index("param_seq") == S.I_PARAM_SEQ
    assert names.index("tick_us") == S.I_TICK_US and names.index("pitch_mdeg") == S.I_PITCH


def test_pack_record_every_field_lands_in_its_place():
    buf = bytearray(S.RECORD_SIZE + 3)
    for i in range(S.N_FIELDS):
        r = array("i", [0] * S.N_FIELDS)
        code = S.RECORD_FIELDS[i][1]
        v = {"B": 201, "H": 40001, "i": -123456789}[code]
        r[i] = v
        S.pack_record(buf, 3, r)
        got = struct.unpack_from(S.RECORD_FORMAT, buf, 3)
        for j in range(S.N_FIELDS):
            assert got[j] == (v if j == i else 0), (i, j)


def test_pack_record_never_raises_on_wild_narrow_values():
    r = array("i", [0] * S.N_FIELDS)
    r[S.I_TICK_US] = 100000
    r[S.I_STATE] = 300
    r[S.I_PARAM_SEQ] = 70000
    buf = bytearray(S.RECORD_SIZE)
    S.pack_record(buf, 0, r)
    got = struct.unpack(S.RECORD_FORMAT, buf)
    assert got[S.I_TICK_US] == 65535          # saturated: an overrun stays visible
    assert got[S.I_STATE] == 300 & 0xFF
    assert got[S.I_PARAM_SEQ] == 70000 & 0xFFFF  # a sequence wraps
    r[S.I_TICK_US] = -5
    S.pack_record(buf, 0, r)
    assert struct.unpack(S.RECORD_FORMAT, buf)[S.I_TICK_US] == 0


def test_every_record_reaches_the_card_in_order():
    dev = RamBlockDev(64)
    log = S.SdLog(dev, first_block=4, n_blocks=40)
    for i in range(100):
        assert log.append(_rec(i)) == 1
        if i % 3 == 0:
            log.background()
    assert log.close() == 0
    assert log.lost == 0 and log.accepted() == 100
    good, bad = _blocks(dev, 4, 40)
    assert bad == []
    assert _ticks(good) == list(range(100))
    # blocks are consecutive from first_block with consecutive seq; none straddles
    for k in range(len(good)):
        assert good[k][0] == 4 + k and good[k][1] == k
        assert len(good[k][4]) <= S.RECORDS_PER_BLOCK
    assert good[0][3] & S.BF_SESSION_START
    assert good[-2][3] & S.BF_PARTIAL          # 100 = 16*6 + 4: the last block was sealed short
    # close() ends the session with an empty block flagged BF_END (docs/card-layout.md)
    assert good[-1][3] == S.BF_PARTIAL | S.BF_END and good[-1][4] == []
    assert len(good) == 18 and not any(g[3] & S.BF_END for g in good[:-1])
    r = good[0][4][5]
    assert r[S.I_FAULTS] == (1 << 29) | 5 and r[S.I_TORQUE_CMD_L] == -152000
    # blocks 0..3 (before the region) untouched
    for i in range(4 * 512):
        assert dev.data[i] == 0xFF


class _NoDmaDev(RamBlockDev):
    """A card whose writeblocks() must never be handed the ring's own memory (the SD DMA of an
    STM32F4 cannot read its CCM RAM, where the board puts the ring)."""

    def __init__(self, n, ring):
        RamBlockDev.__init__(self, n)
        self.ring = ring
        self.ring_writes = 0

    def writeblocks(self, block_num, buf, offset=0):
        b = buf[0]
        self.ring[0] ^= 0xFF            # a buffer that is a view of the ring sees this change
        if buf[0] != b:
            self.ring_writes += 1
        self.ring[0] ^= 0xFF
        return RamBlockDev.writeblocks(self, block_num, buf, offset)


def test_external_ring_outside_the_heap():
    # the board passes a buffer of unknown content (CCM RAM after reset): the log must not depend
    # on it being zero, and must write the card only from its own bounce buffer
    ring = bytearray([0xA5] * (8 * S.BLOCK_SIZE + 7))
    dev = _NoDmaDev(64, ring)
    log = S.SdLog(dev, ring_blocks=8, ring=ring)
    assert log.ring is ring
    for i in range(100):
        assert log.append(_rec(i)) == 1
        if i % 3 == 0:
            log.background()
    assert log.close() == 0
    assert dev.ring_writes == 0
    good, bad = _blocks(dev)
    assert bad == [] and _ticks(good) == list(range(100))
    try:
        S.SdLog(dev, ring_blocks=9, ring=ring)
        assert False, "a ring buffer too small for ring_blocks was accepted"
    except ValueError:
        pass


def test_ring_overflow_is_counted_and_logged():
    dev = RamBlockDev(64)
    log = S.SdLog(dev, ring_blocks=8)
    cap = 8 * S.RECORDS_PER_BLOCK
    for i in range(cap + 10):  # the card is not serviced: the ring fills, 10 records drop
        log.append(_rec(i))
    assert log.lost == 10 and log.flags & S.F_OVERFLOW
    while log.pending():
        log.background()
    for i in range(cap + 10, cap + 20):
        log.append(_rec(i))
    log.close()
    good, bad = _blocks(dev)
    assert bad == []
    ticks = _ticks(good)
    assert ticks == list(range(cap)) + list(range(cap + 10, cap + 20))
    first_after = good[8]
    assert first_after[2] == 10 and first_after[3] & S.BF_AFTER_LOSS  # the loss is in the log
    assert good[7][2] == 0 and not (good[7][3] & S.BF_AFTER_LOSS)


class _FlakyDev(RamBlockDev):
    def __init__(self, n, fail_first):
        RamBlockDev.__init__(self, n)
        self.fail = fail_first

    def writeblocks(self, block_num, buf, offset=0):
        if self.fail > 0:
            self.fail -= 1
            raise OSError(5)
        return RamBlockDev.writeblocks(self, block_num, buf, offset)


def test_write_failures_are_counted_and_retried_without_loss():
    dev = _FlakyDev(32, 5)
    log = S.SdLog(dev)
    for i in range(30):
        log.append(_rec(i))
        log.background()
    log.close()
    assert log.write_errors == 5 and log.flags & S.F_WRITE_ERROR
    assert log.lost == 0
    good, bad = _blocks(dev)
    assert bad == [] and _ticks(good) == list(range(30))
    assert [g[1] for g in good] == list(range(6))  # seq has no holes despite the retries
    assert good[-1][3] & S.BF_END


def test_card_full_flags_stops_and_counts():
    dev = RamBlockDev(16)
    log = S.SdLog(dev, first_block=2, n_blocks=3)
    for i in range(40):
        log.append(_rec(i))
        log.background()
    assert log.flags & S.F_FULL and log.stopped
    assert log.blocks_written == 3
    assert log.lost == 40 - 18
    good, bad = _blocks(dev)
    assert _ticks(good) == list(range(18)) and bad == []
    assert dev.data[5 * 512] == 0xFF  # nothing written past the region


def test_power_cut_mid_block_leaves_only_whole_blocks_valid():
    dev = RamBlockDev(32)
    log = S.SdLog(dev)
    for i in range(24):  # four full blocks
        log.append(_rec(i))
    log.background()     # max_writes = 4: all four written
    for i in range(24, 36):
        log.append(_rec(i))
    dev.write_budget = 200  # power fails 200 bytes into the next block
    log.background()
    assert log.write_errors >= 1
    good, bad = _blocks(dev)
    assert _ticks(good) == list(range(24))  # everything written before the cut is intact
    assert bad == [4]                       # the torn block is detected, not misread
    # reboot: a new logger continues at the torn block and keeps the old blocks
    dev.write_budget = -1
    log2 = S.SdLog(dev)
    assert log2.next_block == 4 and log2.seq == 4
    for i in range(1000, 1006):
        log2.append(_rec(i))
    log2.close()
    good, bad = _blocks(dev)
    assert bad == []
    assert _ticks(good) == list(range(24)) + list(range(1000, 1006))
    assert good[4][3] & S.BF_SESSION_START


def test_resume_appends_after_previous_session():
    dev = RamBlockDev(256)
    log = S.SdLog(dev, first_block=8)
    for i in range(6 * 37 + 1):
        log.append(_rec(i))
        log.background()
    log.close()
    n1 = log.next_block
    log2 = S.SdLog(dev, first_block=8)
    assert log2.next_block == n1 and log2.seq == n1 - 8
    log2.append(_rec(5000))
    log2.close()
    good, bad = _blocks(dev, 8, 248)
    assert bad == [] and _ticks(good)[-1] == 5000 and _ticks(good)[0] == 0
    # resume=False starts over (explicit choice, e.g. after erasing)
    log3 = S.SdLog(dev, first_block=8, resume=False)
    assert log3.next_block == 8


class _BusyDev(RamBlockDev):
    def __init__(self, n):
        RamBlockDev.__init__(self, n)
        self.busy = 1

    def ioctl(self, op, arg):
        if op == S.IOCTL_BUSY:
            return self.busy
        return RamBlockDev.ioctl(self, op, arg)


def test_busy_card_is_skipped_not_waited_for():
    dev = _BusyDev(16)
    log = S.SdLog(dev)
    for i in range(12):
        log.append(_rec(i))
    assert log.background() == 0 and log.busy_skips == 1 and dev.writes == 0
    dev.busy = 0
    assert log.background() == 2


def test_flush_seals_partial_block_at_next_append():
    dev = RamBlockDev(16)
    log = S.SdLog(dev)
    for i in range(3):
        log.append(_rec(i))
    log.flush()
    assert log.pending() == 0          # sealed by the tick, not yet
    log.append(_rec(3))                # the tick honours the request first
    assert log.background() == 1
    good, _ = _blocks(dev)
    assert _ticks(good) == [0, 1, 2] and good[0][3] & S.BF_PARTIAL


def test_append_is_allocation_free():
    import gc
    dev = RamBlockDev(16)
    log = S.SdLog(dev, ring_blocks=4)
    rec = _rec(12345)
    append = log.append
    log.append(rec)
    gc.collect()
    before = mem_alloc()
    heap_lock()
    try:
        i = 0
        while i < 40:  # fills the ring and drops (overflow path) too
            rec[S.I_TICK] = i
            append(rec)
            i += 1
        log._flush_req = 1  # the flush path
        append(rec)
    finally:
        heap_unlock()
    assert mem_alloc() - before == 0
    assert log.lost > 0


def test_parameter_dump_block_goes_into_the_sequence_before_the_next_ring_block():
    dev = RamBlockDev(64)
    log = S.SdLog(dev)
    for i in range(6):
        log.append(_rec(i))                    # one full ring block waiting
    values = [1000 * k - 7 for k in range(63)]
    assert log.log_params(70001, 0xDEADBEEF, values, 1234) == 1
    assert log.log_params(3, 0, values, 0) == 0  # one dump at a time
    log.background()
    for i in range(6, 9):
        log.append(_rec(i))
    assert log.close() == 0
    assert log.params_written == 1 and log.params_pending == 0
    # independent read of the card (struct + binascii): block 0 is the dump, seq 0
    blk = dev.data[0:512]
    magic, schema, rsize, seq, lost, count, flags, kind = struct.unpack_from("<HBBIIBBB", blk, 0)
    assert (magic, schema, rsize, seq, count, kind) == (0x4C50, 1, 82, 0, 0, 1)
    assert struct.unpack_from("<I", blk, 508)[0] == binascii.crc32(blk[0:508]) & 0xFFFFFFFF
    pseq, crc, tick, n = struct.unpack_from("<HIiH", blk, 16)
    assert (pseq, crc, tick, n) == (70001 & 0xFFFF, 0xDEADBEEF, 1234, 63)
    assert [struct.unpack_from("<i", blk, 28 + 4 * k)[0] for k in range(63)] == values
    good, bad = _blocks(dev)
    assert bad == [] and [g[1] for g in good] == [0, 1, 2, 3]
    assert _ticks(good) == list(range(9))
    # resume() counts the dump as a log block
    log2 = S.SdLog(dev)
    assert log2.next_block == 4 and log2.seq == 4
