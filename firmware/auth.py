# Authentication of state-changing app messages (docs/security.md, docs/protocol.md s.3.3).
#
#   tag = HMAC-SHA256(key, VF | TYPE | SEQ | LEN | body | COUNTER u32le)[0:16]   (RFC 2104)
#
# with a 32-byte per-device key provisioned over a wired link, a counter that must strictly
# increase per key (replay protection across sessions and reboots: BLE link-layer encryption only
# stops replay inside one connection, fact sheet ble_uart.md s.4), and an exponential lockout
# after failed tag checks (bounds an online tag search and the CPU spent on HMACs).
#
# Background context only (may allocate): BleLink.poll() calls verify(); the 1 kHz tick never
# touches this module.  MicroPython-compatible: hashlib.sha256 with update()/digest() only (no
# .copy(), no hmac module, no int.from_bytes with keywords).
#
# Persistence (KeyStore): one key record in two alternating copies (A/B, like firmware/params.py
# ParamStore) on a block device area of its own - on a board internal flash, on the bench blocks
# KEY_FIRST_BLOCK..+1 of the SD card, never the parameter slots or the log.  The record holds the
# key and a counter HIGH-WATER MARK: write-ahead, before a frame with a counter above the mark is
# acted on, the mark is raised to counter + COUNTER_STEP and persisted.  After a reboot every
# counter <= mark is refused, so no frame accepted before the reboot can be replayed, while flash
# is written only once per COUNTER_STEP accepted frames (a reboot skips at most COUNTER_STEP
# counter values; the host resyncs from GET_AUTH).
import hashlib
import struct

from firmware.compat import const
from firmware import card as CARD
from firmware.params import seq_newer

KEY_LEN = const(32)            # bytes; HMAC-SHA256 keys shorter than the block are zero-padded
TAG_LEN = const(16)            # HMAC-SHA256 truncated to 128 bits (RFC 4231 test case 5 style)
COUNTER_MAX = 0xFFFFFFFF       # u32 on the wire; a key whose counter is exhausted must be replaced
COUNTER_STEP = const(64)       # high-water mark step: one flash write per 64 accepted frames

# Back-off (docs/security.md "Lockout"): the first FREE_FAILURES consecutive bad tags cost
# nothing (a host with a stale counter, a bit error the CRC missed); failure n > FREE_FAILURES
# locks the authenticated messages for LOCKOUT_BASE_MS << (n - FREE_FAILURES - 1), capped at
# LOCKOUT_MAX_MS.  Frames that arrive during a lockout are refused without an HMAC and do not
# extend it.  One accepted frame clears the failure count.  Not persisted: a reboot needs
# physical access (and the 128-bit tag makes an online search hopeless anyway).
FREE_FAILURES = const(3)
LOCKOUT_BASE_MS = const(1000)
LOCKOUT_MAX_MS = const(60000)
_MAX_SHIFT = const(16)

# verify() results
A_OK = const(0)
A_DUP = const(1)         # the very frame last accepted, again (a host retry): no new action
A_UNSIGNED = const(2)    # no trailer on a message that needs one
A_BAD_TAG = const(3)
A_REPLAY = const(4)      # counter not greater than the last accepted one
A_LOCKED = const(5)
A_NO_KEY = const(6)      # no key provisioned: nothing can be authenticated (fail closed)
A_STORE = const(7)       # the high-water mark could not be persisted: refuse (write-ahead)
RESULT_NAMES = ("ok", "duplicate", "unsigned", "bad_tag", "replay", "locked", "no_key",
                "store_error")

# Key record: magic, generation u32, format u8, key length u8, reserved u16, counter mark u32,
# key, CRC-32 of everything before it.
KEY_FIRST_BLOCK = CARD.KEY_FIRST_BLOCK   # after the parameter slots, before the log:
KEY_BLOCKS = CARD.KEY_BLOCKS             # firmware/card.py, docs/card-layout.md
_BLOCK = const(512)
_MAGIC = b"PHKY"
_FORMAT = const(1)
_REC_CRC = const(48)           # 16 header bytes + 32 key bytes
_REC_LEN = const(52)
_GEN_MASK = const(0x3FFFFFFF)

_MASK30 = const(0x3FFFFFFF)
_HALF30 = const(0x20000000)


def _crc32(buf):
    try:
        from binascii import crc32
    except ImportError:
        from firmware.fixed import crc32
    return crc32(buf) & 0xFFFFFFFF


def hmac_sha256(key, msg):
    """RFC 2104 HMAC with SHA-256 (block size 64): H((K ^ opad) | H((K ^ ipad) | msg))."""
    if len(key) > 64:
        key = hashlib.sha256(key).digest()
    ipad = bytearray(64)
    opad = bytearray(64)
    for i in range(64):
        k = key[i] if i < len(key) else 0
        ipad[i] = k ^ 0x36
        opad[i] = k ^ 0x5C
    return _hmac_pads(ipad, opad, msg)


def _hmac_pads(ipad, opad, msg):
    h = hashlib.sha256(ipad)
    h.update(msg)
    inner = h.digest()
    h = hashlib.sha256(opad)
    h.update(inner)
    return h.digest()


def ct_equal(a, b):
    """Constant-time comparison (time depends on the length only, never on where bytes differ)."""
    if len(a) != len(b):
        return False
    d = 0
    for i in range(len(a)):
        d |= a[i] ^ b[i]
    return d == 0


def key_id(key):
    """A public 32-bit fingerprint of a key (first 4 bytes of SHA-256(key), little-endian): tells
    host and device whether they hold the same key without revealing it."""
    return struct.unpack_from("<I", hashlib.sha256(key).digest(), 0)[0]


def _ms_since(now, then):
    return (now - then) & _MASK30


class KeyStore:
    """A/B key record on a MicroPython block device (readblocks/writeblocks/ioctl, 512-byte
    blocks), at blocks first_block and first_block + 1."""

    def __init__(self, bdev, first_block=KEY_FIRST_BLOCK):
        count = bdev.ioctl(4, 0)
        if first_block < 0 or count is None or first_block + KEY_BLOCKS > count:
            raise ValueError("block device too small for the key record")
        self.bdev = bdev
        self.first_block = first_block
        self._buf = bytearray(_BLOCK)
        self.gen = 0
        self.writes = 0

    def _read(self, copy):
        """(key, mark, gen) of one copy, or None if it is absent or damaged."""
        buf = self._buf
        try:
            self.bdev.readblocks(self.first_block + copy, buf)
        except OSError:
            return None
        if bytes(buf[0:4]) != _MAGIC or buf[8] != _FORMAT or buf[9] != KEY_LEN:
            return None
        if _crc32(memoryview(buf)[0:_REC_CRC]) != struct.unpack_from("<I", buf, _REC_CRC)[0]:
            return None
        return (bytes(buf[16:16 + KEY_LEN]), struct.unpack_from("<I", buf, 12)[0],
                struct.unpack_from("<I", buf, 4)[0])

    def _newest(self):
        best = None
        best_copy = -1
        for copy in (0, 1):
            r = self._read(copy)
            if r is not None and (best is None or seq_newer(r[2], best[2])):
                best = r
                best_copy = copy
        return best, best_copy

    def load(self):
        """(key, counter mark) of the newest valid copy, or (None, 0) if no key is stored."""
        r, _copy = self._newest()
        if r is None:
            self.gen = 0
            return None, 0
        self.gen = r[2]
        return r[0], r[1]

    def save(self, key, mark):
        """Write (key, mark) into the copy that does not hold the newest record, read it back.
        OSError if the medium does not keep it."""
        if len(key) != KEY_LEN:
            raise ValueError("key must be KEY_LEN bytes")
        r, copy = self._newest()
        gen = 1
        target = 0
        if r is not None:
            gen = ((r[2] + 1) & _GEN_MASK) or 1
            target = 1 - copy
        buf = self._buf
        for i in range(_BLOCK):
            buf[i] = 0
        buf[0:4] = _MAGIC
        struct.pack_into("<IBBHI", buf, 4, gen, _FORMAT, KEY_LEN, 0, mark)
        buf[16:16 + KEY_LEN] = key
        struct.pack_into("<I", buf, _REC_CRC, _crc32(memoryview(buf)[0:_REC_CRC]))
        self.bdev.writeblocks(self.first_block + target, buf)
        self.writes += 1
        got = self._read(target)
        if got is None or got[0] != bytes(key) or got[1] != mark or got[2] != gen:
            raise OSError(5)  # EIO
        self.gen = gen
        return gen

    def erase(self):
        """Maintenance only (physical access, REPL): forget the key, both copies."""
        buf = self._buf
        for i in range(_BLOCK):
            buf[i] = 0
        for copy in (0, 1):
            self.bdev.writeblocks(self.first_block + copy, buf)
        self.gen = 0


class Authenticator:
    """Verifies (counter, tag) trailers under the device key; owns the counter, its persisted
    high-water mark and the lockout.  `store` is a KeyStore or None (RAM only: tests)."""

    def __init__(self, store=None, key=None, free_failures=FREE_FAILURES,
                 lockout_base_ms=LOCKOUT_BASE_MS, lockout_max_ms=LOCKOUT_MAX_MS,
                 counter_step=COUNTER_STEP):
        self.store = store
        self.free_failures = free_failures
        self.lockout_base_ms = lockout_base_ms
        self.lockout_max_ms = lockout_max_ms
        self.counter_step = counter_step
        self.key = None
        self.key_id = 0
        self.counter = 0          # last accepted counter (after a boot: the persisted mark)
        self.mark = 0             # persisted high-water mark: counters <= mark were or may be used
        self._ipad = None
        self._opad = None
        self._last_tag = None
        self.failures = 0         # consecutive bad tags
        self._lock_start = 0
        self._lock_ms = 0
        # counters (docs/security.md)
        self.accepted = 0
        self.dups = 0
        self.unsigned = 0
        self.bad_tags = 0
        self.replays = 0
        self.locked_refusals = 0
        self.no_key = 0
        self.store_errors = 0
        self.lockouts = 0
        if store is not None:
            k, mark = store.load()
            if k is not None:
                self._set_key(k, mark)
        if key is not None:
            self._set_key(key, 0)

    # ------------------------------------------------------------------ key
    def _set_key(self, key, mark):
        key = bytes(key)
        self.key = key
        self.key_id = key_id(key)
        self.counter = mark
        self.mark = mark
        ipad = bytearray(64)
        opad = bytearray(64)
        for i in range(64):
            k = key[i] if i < len(key) else 0
            ipad[i] = k ^ 0x36
            opad[i] = k ^ 0x5C
        self._ipad = bytes(ipad)
        self._opad = bytes(opad)
        self._last_tag = None
        self.failures = 0
        self._lock_ms = 0

    def has_key(self):
        return self.key is not None

    def provision(self, key):
        """Install a new key (the caller has checked that the request may do so): persisted
        first, counter restarts at 0 for the new key.  OSError if it cannot be stored."""
        if len(key) != KEY_LEN:
            raise ValueError("key must be KEY_LEN bytes")
        if self.store is not None:
            self.store.save(key, 0)
        self._set_key(key, 0)

    def tag(self, signed):
        """Truncated HMAC of the bytes VF..COUNTER under the device key."""
        return _hmac_pads(self._ipad, self._opad, signed)[0:TAG_LEN]

    # ------------------------------------------------------------------ lockout
    def lockout_left_ms(self, now_ms):
        if not self._lock_ms:
            return 0
        e = _ms_since(now_ms, self._lock_start)
        if e >= _HALF30:
            e = 0     # `now` behind the start (another link's clock lagging by a tick): locked
        if e >= self._lock_ms:
            self._lock_ms = 0
            return 0
        return self._lock_ms - e

    def _fail(self, now_ms):
        self.failures += 1
        n = self.failures - self.free_failures
        if n > 0:
            s = n - 1
            if s > _MAX_SHIFT:
                s = _MAX_SHIFT
            ms = self.lockout_base_ms << s
            if ms > self.lockout_max_ms:
                ms = self.lockout_max_ms
            self._lock_start = now_ms
            self._lock_ms = ms
            self.lockouts += 1

    # ------------------------------------------------------------------ verification
    def refuse_unsigned(self, now_ms):
        """Result for a message that needs a trailer but carries none."""
        if self.key is None:
            self.no_key += 1
            return A_NO_KEY
        if self.lockout_left_ms(now_ms):
            self.locked_refusals += 1
            return A_LOCKED
        self.unsigned += 1
        return A_UNSIGNED

    def verify(self, signed, counter, tag, now_ms):
        """Check one trailer.  `signed` = frame bytes VF..COUNTER, `counter` its u32 value, `tag`
        16 bytes.  On A_OK the counter is consumed, and - write-ahead - persisted before the
        caller acts on the frame."""
        if self.key is None:
            self.no_key += 1
            return A_NO_KEY
        if self.lockout_left_ms(now_ms):
            self.locked_refusals += 1
            return A_LOCKED
        if counter < self.counter:
            self.replays += 1
            return A_REPLAY
        good = ct_equal(self.tag(signed), tag)
        if not good:
            self.bad_tags += 1
            self._fail(now_ms)
            return A_BAD_TAG
        if counter == self.counter:
            # valid tag, same counter: the frame last accepted, resent (or a replay of it, which
            # the caller answers from its reply cache at most)
            if self._last_tag is not None and ct_equal(tag, self._last_tag):
                self.dups += 1
                return A_DUP
            self.replays += 1
            return A_REPLAY
        if counter > self.mark:
            mark = counter + self.counter_step
            if mark > COUNTER_MAX:
                mark = COUNTER_MAX
            if self.store is not None:
                try:
                    self.store.save(self.key, mark)
                except (OSError, ValueError):
                    self.store_errors += 1
                    return A_STORE
            self.mark = mark
        self.counter = counter
        self._last_tag = bytes(tag)
        self.failures = 0
        self.accepted += 1
        return A_OK
