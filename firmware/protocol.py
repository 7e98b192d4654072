# Wire protocol of the BLE-UART link: crutch buttons (pilot channel) and the therapist's tablet
# app (app channel) <-> firmware.  docs/protocol.md is the interface control document; this file
# is its executable form, shared by the firmware (firmware/drivers/ble.py), the bench twin
# (hil_bench/devices/ble_module.py) and host_tools.  MicroPython-compatible.
#
# Layers (fact sheet ble_uart.md section 5, "recommended frame", plus one stuffing step):
#   frame   = VF | TYPE | SEQ | LEN | body | [COUNTER u32le | TAG 16 B] | CRC-16/CCITT-FALSE (big-endian)
#   cobs    = COBS(frame)                 -> contains no 0x00
#   wire    = stuff(cobs) + 0x00          -> contains no 0x24 '$', no 0x25 '%'
# stuff(): 0x24, 0x25 and the escape 0x7D itself are sent as 0x7D, byte ^ 0x20 (HDLC style).
# Why: an RN4871 injects %...% status strings into the data it hands the MCU and may enter command
# mode on '$$$' in the data the MCU sends (fact sheet section 3).  With neither byte ever inside a
# frame, a '%' always starts/ends a status string (so one injected in the middle of a frame is
# cut out without losing the frame) and '$$$' can never appear.  Frames with none of the three
# bytes - e.g. the fact sheet's example - are byte-identical to plain COBS framing.
#
# Everything here may allocate (background / host) except Deframer.feed(), which only touches
# its preallocated buffers.
import struct

from firmware.compat import const
from firmware.fixed import crc16_ccitt
from firmware.params import (R_OK, R_UNKNOWN, R_BELOW_MIN, R_ABOVE_MAX, R_INCONSISTENT,
                             R_BAD_LENGTH, R_BAD_CRC, R_BAD_VERSION, table_crc)

# --- frame layout --------------------------------------------------------------------------------
VERSION = const(1)          # high nibble of the VF byte
F_AUTH = const(0x01)        # low nibble: COUNTER + TAG present (reserved for the authentication issue)
FLAGS_KNOWN = const(0x01)   # any other flag bit set -> R_BAD_VERSION (a newer peer)
HDR_LEN = const(4)          # VF, TYPE, SEQ, LEN (= body length)
CRC_LEN = const(2)
CTR_LEN = const(4)          # monotonic message counter, u32 little-endian
TAG_LEN = const(16)         # HMAC-SHA256 truncated to 128 bits
AUTH_LEN = const(20)        # CTR_LEN + TAG_LEN
MAX_BODY = const(224)
MAX_FRAME = const(250)      # HDR_LEN + MAX_BODY + AUTH_LEN + CRC_LEN; < 254 so COBS adds exactly one
#                             byte and the "254 non-zero bytes" encoder ambiguity (fact sheet s.5)
#                             never arises
MAX_COBS = const(251)       # MAX_FRAME + 1
DELIM = const(0x00)
ESC = const(0x7D)
ESC_XOR = const(0x20)
STATUS_DELIM = const(0x25)  # '%'
STATUS_MAX = const(48)      # longest status string body accepted (RN4871: "%CONNECT,1,<12 hex>%")

# --- channels and message types ------------------------------------------------------------------
# The channel follows from the type: 0x10-0x1F pilot, 0x20-0x5F app.  No app type commands motion
# or a state transition (seed Section 4.2: "the therapist cannot command state transitions from
# the app interface"): the only messages that reach the FSM are T_BUTTON frames of the pilot
# channel.
CH_PILOT = const(0)
CH_APP = const(1)
CH_MASK_PILOT = const(1)
CH_MASK_APP = const(2)
CH_MASK_ALL = const(3)

# pilot channel, crutch -> device
T_BUTTON = const(0x10)
T_HEARTBEAT = const(0x11)
# pilot channel, device -> crutch
T_PILOT_ACK = const(0x1F)
# app channel, app -> device (requests)
T_GET_INFO = const(0x20)
T_GET_PARAMS = const(0x21)
T_SET_PARAMS = const(0x22)
T_GET_STATUS = const(0x23)
T_SET_TELEMETRY = const(0x26)   # 0x24/0x25 skipped: they are the stuffed bytes
T_GET_AUTH = const(0x27)        # open: key present?, key id, counter, lockout (docs/security.md)
T_PROVISION = const(0x28)       # wired link only: install the device key
# app channel, device -> app (replies and the telemetry stream)
T_ACK = const(0x40)
T_NAK = const(0x41)
T_INFO = const(0x42)
T_PARAMS = const(0x43)
T_STATUS = const(0x44)
T_TELEMETRY = const(0x45)
T_AUTH_INFO = const(0x46)

TYPE_NAMES = {
    T_BUTTON: "BUTTON", T_HEARTBEAT: "HEARTBEAT", T_PILOT_ACK: "PILOT_ACK",
    T_GET_INFO: "GET_INFO", T_GET_PARAMS: "GET_PARAMS", T_SET_PARAMS: "SET_PARAMS",
    T_GET_STATUS: "GET_STATUS", T_SET_TELEMETRY: "SET_TELEMETRY",
    T_ACK: "ACK", T_NAK: "NAK", T_INFO: "INFO", T_PARAMS: "PARAMS", T_STATUS: "STATUS",
    T_TELEMETRY: "TELEMETRY", T_GET_AUTH: "GET_AUTH", T_PROVISION: "PROVISION",
    T_AUTH_INFO: "AUTH_INFO",
}
APP_REQUESTS = (T_GET_INFO, T_GET_PARAMS, T_SET_PARAMS, T_GET_STATUS, T_SET_TELEMETRY,
                T_GET_AUTH, T_PROVISION)
# Requests that change device state: they need a valid authentication trailer (counter + tag)
# on a link with an Authenticator (docs/security.md).  GET_* stay open.  SET_TELEMETRY changes
# neither motion nor the gait, but it does change state: the telemetry stream takes up to ~40 %
# of the UART's transmit time (20 ms period), which delays the PILOT_ACKs the crutch waits for,
# and it broadcasts the pilot's joint data - so it is authenticated like SET_PARAMS.
AUTHENTICATED = (T_SET_PARAMS, T_SET_TELEMETRY, T_PROVISION)


def channel_of(t):
    """CH_PILOT, CH_APP, or -1 for a type outside both ranges."""
    if 0x10 <= t < 0x20:
        return CH_PILOT
    if 0x20 <= t < 0x60:
        return CH_APP
    return -1


# --- pilot messages ------------------------------------------------------------------------------
BTN_FORWARD = const(1)
BTN_BACKWARD = const(2)
ACT_RELEASE = const(0)
ACT_PRESS = const(1)
HELD_FWD = const(1)         # bits of the `held` byte (levels of the two buttons)
HELD_BACK = const(2)
BATTERY_UNKNOWN = const(255)
BUTTON_FMT = "<BBB"         # button, action, held-after-event
BUTTON_LEN = const(3)
HEARTBEAT_FMT = "<BB"       # held, crutch battery % (255 = unknown)
HEARTBEAT_LEN = const(2)
PILOT_ACK_FMT = "<BB"       # acked type, acked seq

# Pilot events queued for the tick (same codes as firmware/control/loop.py EV_*).
EV_NONE = const(0)
EV_FWD_PRESS = const(1)
EV_FWD_RELEASE = const(2)
EV_BACK_PRESS = const(3)
EV_BACK_RELEASE = const(4)

# --- timing (docs/protocol.md "Timing") --------------------------------------------------------
HEARTBEAT_PERIOD_MS = const(200)   # crutch sends a heartbeat at least this often
PILOT_TIMEOUT_MS = const(600)      # 3 missed heartbeats: pilot link lost, held buttons released
BUTTON_RETRY_MS = const(50)        # crutch resends an un-ACKed BUTTON (same seq) this often ...
BUTTON_RETRIES = const(5)          # ... this many times
DEDUP_WINDOW_MS = const(1000)      # a pilot seq not newer than the last one within this window is a duplicate
SET_STAGE_TIMEOUT_MS = const(2000) # a chunked SET_PARAMS must complete within this time
REPLY_CACHE_MS = const(2000)       # a state-changing request's reply is resent for a byte-identical
#                                    retry within this (> the app's 1 + 2 tries x 500 ms)
TELEMETRY_MIN_PERIOD_MS = const(20)
TELEMETRY_DEFAULT_PERIOD_MS = const(100)

# --- app messages --------------------------------------------------------------------------------
PID_FRAME = const(0xFF)      # "pid" of a NAK entry that concerns the whole frame (params uses -1)
SP_FIRST = const(0x01)       # SET_PARAMS flags: first chunk (discard anything staged) ...
SP_MORE = const(0x02)        # ... more chunks follow: stage, do not apply yet
SET_PAIR_FMT = "<Bi"         # pid u8, value int32 (stored units of firmware/params.py)
SET_PAIR_LEN = const(5)
# Pairs per SET_PARAMS frame.  The applied ACK echoes every pair of the frame: ACK body =
# acked type + seq (2) + result (1) + param_seq u16 + table_crc u32 + n u8 + 5 n = 10 + 5 n, and
# 2 bytes are kept in reserve for one more u16 in that tail: 12 + 5 n <= MAX_BODY -> n <= 42.
# (43 pairs fit a request, 217 bytes, but their echo, 225 bytes, would not fit a reply.)
MAX_SET_PAIRS = const(42)
MAX_STAGED_PAIRS = const(128)
MAX_GET_COUNT = const(55)    # values per PARAMS frame
ACK_APPLIED = const(0)
ACK_STAGED = const(1)
INFO_FMT = "<BBIHBBBB"       # proto version, n_params, params table_id, params format version,
#                              log schema version, log record size, max body, tag length
# STATUS body: (name, struct code), in order; the handler's on_get_status() returns the values.
STATUS_FIELDS = (
    ("state", "B"), ("swing", "B"), ("knee_l", "B"), ("knee_r", "B"),
    ("faults", "i"), ("param_seq", "H"), ("battery_pct", "B"),
    ("pilot_ok", "B"), ("held", "B"), ("pilot_age_ms", "H"),
    ("log_lost", "i"), ("log_flags", "B"), ("uptime_s", "i"),
    ("param_saved_seq", "H"),   # param_seq of the newest set the parameter store holds
    ("running_seq", "H"),       # param_seq of the set that runs now (= param_seq once committed)
    ("running_crc", "I"),       # table_crc of the running set
    ("commit_states", "H"),     # bit s: static state s is where the staged set will take effect
)
STATUS_FMT = "<" + "".join([f[1] for f in STATUS_FIELDS])
STATUS_LEN = struct.calcsize(STATUS_FMT)

# Link-level reasons of the authentication layer (after firmware/params.py's 0..7, which they
# never overlap; they concern the frame, so they come with pid PID_FRAME).
R_AUTH = const(8)            # trailer missing or tag wrong; PROVISION on a wireless link
R_REPLAY = const(9)          # counter not greater than the last one accepted for this key
R_LOCKED = const(10)         # back-off after failed tags: refused without checking
R_NO_KEY = const(11)         # no key provisioned: state-changing messages are refused
REASONS = (R_OK, R_UNKNOWN, R_BELOW_MIN, R_ABOVE_MAX, R_INCONSISTENT, R_BAD_LENGTH, R_BAD_CRC,
           R_BAD_VERSION, R_AUTH, R_REPLAY, R_LOCKED, R_NO_KEY)
REASON_NAMES = ("ok", "unknown", "below_min", "above_max", "inconsistent", "bad_length",
                "bad_crc", "bad_version", "auth", "replay", "locked", "no_key")

# GET_AUTH -> AUTH_INFO: flags u8, key_id u32, counter u32 (last accepted: the next frame must
# carry a greater one), lockout_left_ms u32, consecutive failures u16.
AUTH_INFO_FMT = "<BIIIH"
AI_KEY = const(0x01)         # a key is provisioned
AI_ENFORCED = const(0x02)    # this link checks trailers on AUTHENTICATED messages
AI_WIRED = const(0x04)       # this is the wired (provisioning) link
PROVISION_FMT = "<B"         # PROVISION body: key length u8 (= 32), key

_LIMITS = {"B": (0, 255), "H": (0, 65535), "h": (-32768, 32767), "i": (-2147483648, 2147483647),
           "I": (0, 4294967295)}


def pack_fields(fields, values):
    """Pack values with the (name, code) schema `fields`, saturating each value to its code's
    range so a wild value never raises (background)."""
    out = bytearray(struct.calcsize("<" + "".join([f[1] for f in fields])))
    off = 0
    for i in range(len(fields)):
        code = fields[i][1]
        lo, hi = _LIMITS[code]
        v = int(values[i])
        if v < lo:
            v = lo
        elif v > hi:
            v = hi
        struct.pack_into("<" + code, out, off, v)
        off += struct.calcsize(code)
    return bytes(out)


# --- COBS and stuffing (background / host; allocate) ---------------------------------------------
def cobs_encode(data):
    """COBS (Cheshire & Baker); fact sheet examples: 11 22 00 33 -> 03 11 22 02 33."""
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out.extend(block)
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out.extend(block)
                block = bytearray()
    out.append(len(block) + 1)
    out.extend(block)
    return bytes(out)


def cobs_decode(enc):
    """Inverse of cobs_encode; None if `enc` is not valid COBS (contains 0x00 or overruns).
    Accepts both encodings of a 254-byte run (with or without the trailing 01)."""
    out = bytearray()
    i = 0
    n = len(enc)
    while i < n:
        code = enc[i]
        if code == 0:
            return None
        i += 1
        end = i + code - 1
        if end > n:
            return None
        while i < end:
            if enc[i] == 0:
                return None
            out.append(enc[i])
            i += 1
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def stuff(data):
    """Escape 0x24, 0x25, 0x7D as 0x7D, b ^ 0x20."""
    out = bytearray()
    for b in data:
        if b == 0x24 or b == 0x25 or b == ESC:
            out.append(ESC)
            out.append(b ^ ESC_XOR)
        else:
            out.append(b)
    return bytes(out)


def frame_bytes(msg_type, seq, body=b"", flags=0, counter=0, tag=None):
    """The decoded frame (header, body, optional auth trailer, CRC) before COBS."""
    if len(body) > MAX_BODY:
        raise ValueError("body longer than MAX_BODY")
    f = bytearray()
    f.append((VERSION << 4) | (flags & 0x0F))
    f.append(msg_type & 0xFF)
    f.append(seq & 0xFF)
    f.append(len(body))
    f.extend(body)
    if flags & F_AUTH:
        f.extend(struct.pack("<I", counter & 0xFFFFFFFF))
        t = bytes(tag) if tag is not None else bytes(TAG_LEN)
        if len(t) != TAG_LEN:
            raise ValueError("tag must be TAG_LEN bytes")
        f.extend(t)
    crc = crc16_ccitt(f, 0, len(f))
    f.append(crc >> 8)
    f.append(crc & 0xFF)
    return bytes(f)


def signing_bytes(msg_type, seq, body, counter):
    """The bytes an authentication tag covers: VF (with F_AUTH) | TYPE | SEQ | LEN | body |
    COUNTER u32le - i.e. the frame up to the tag.  The tag itself is computed by the holder of the
    key (firmware/auth.py on the device, Python's hmac module on the host)."""
    return frame_bytes(msg_type, seq, body, F_AUTH, counter, bytes(TAG_LEN))[0:HDR_LEN + len(body) + CTR_LEN]


def wrap(raw):
    """Raw frame bytes (already carrying their CRC) -> wire bytes, delimiter included."""
    return stuff(cobs_encode(raw)) + b"\x00"


def encode_frame(msg_type, seq, body=b"", flags=0, counter=0, tag=None):
    """Wire bytes of one message (what goes into uart.write / the app's GATT write)."""
    return wrap(frame_bytes(msg_type, seq, body, flags, counter, tag))


# --- body helpers (background / host) ------------------------------------------------------------
def button_body(button, action, held):
    return struct.pack(BUTTON_FMT, button, action, held)


def heartbeat_body(held, battery=BATTERY_UNKNOWN):
    return struct.pack(HEARTBEAT_FMT, held, battery)


def get_params_body(first, count):
    return struct.pack("<BB", first, count)


def set_params_body(pairs, flags=SP_FIRST):
    """flags u8, n u8, n x (pid u8, value i32le).  At most MAX_SET_PAIRS pairs."""
    if len(pairs) > MAX_SET_PAIRS:
        raise ValueError("more than MAX_SET_PAIRS pairs in one frame")
    out = bytearray(struct.pack("<BB", flags, len(pairs)))
    for pid, value in pairs:
        out.extend(struct.pack(SET_PAIR_FMT, pid, value))
    return bytes(out)


def set_params_chunks(pairs):
    """Split any number of (pid, value) pairs into SET_PARAMS bodies (first has SP_FIRST, all
    but the last SP_MORE)."""
    pairs = list(pairs)
    chunks = []
    i = 0
    while True:
        part = pairs[i:i + MAX_SET_PAIRS]
        i += MAX_SET_PAIRS
        flags = SP_FIRST if not chunks else 0
        if i < len(pairs):
            flags |= SP_MORE
        chunks.append(set_params_body(part, flags))
        if i >= len(pairs):
            return chunks


def parse_set_params(body):
    """-> (flags, [(pid, value), ...]) or None if the length does not match."""
    if len(body) < 2:
        return None
    flags, n = struct.unpack_from("<BB", body, 0)
    if len(body) != 2 + n * SET_PAIR_LEN:
        return None
    pairs = []
    off = 2
    for _ in range(n):
        pairs.append(struct.unpack_from(SET_PAIR_FMT, body, off))
        off += SET_PAIR_LEN
    return flags, pairs


def ack_body(acked_type, acked_seq, extra=b""):
    return bytes((acked_type & 0xFF, acked_seq & 0xFF)) + bytes(extra)


def nak_body(acked_type, acked_seq, errs):
    """errs: [(pid, reason)]; pid -1 (params' "whole set") is sent as PID_FRAME."""
    errs = list(errs)[:(MAX_BODY - 3) // 2]
    out = bytearray((acked_type & 0xFF, acked_seq & 0xFF, len(errs)))
    for pid, reason in errs:
        out.append(PID_FRAME if (pid < 0 or pid > 254) else pid)
        out.append(reason & 0xFF)
    return bytes(out)


def parse_nak(body):
    """-> (acked_type, acked_seq, [(pid, reason)]) or None."""
    if len(body) < 3 or len(body) != 3 + 2 * body[2]:
        return None
    errs = [(body[3 + 2 * i], body[4 + 2 * i]) for i in range(body[2])]
    return body[0], body[1], errs


def applied_ack_extra(param_seq, table_crc, pairs):
    """ACK tail for an applied SET_PARAMS: result, param_seq u16, CRC-32 of the whole active
    table (int32le values in pid order), then the echo (pid, active value) of this frame's pids."""
    out = bytearray(struct.pack("<BHIB", ACK_APPLIED, param_seq & 0xFFFF,
                                table_crc & 0xFFFFFFFF, len(pairs)))
    for pid, value in pairs:
        out.extend(struct.pack(SET_PAIR_FMT, pid, value))
    return bytes(out)


def parse_set_ack(body):
    """ACK of SET_PARAMS -> dict (host side)."""
    d = {"acked_type": body[0], "acked_seq": body[1], "result": body[2]}
    if body[2] == ACK_STAGED:
        d["staged"] = body[3]
        return d
    d["param_seq"], d["table_crc"], n = struct.unpack_from("<HIB", body, 3)
    d["echo"] = [struct.unpack_from(SET_PAIR_FMT, body, 10 + SET_PAIR_LEN * i) for i in range(n)]
    return d


def params_body(first, param_seq, values):
    out = bytearray(struct.pack("<BBH", first, len(values), param_seq & 0xFFFF))
    for v in values:
        out.extend(struct.pack("<i", v))
    return bytes(out)


def parse_params(body):
    """PARAMS -> (first, param_seq, [values]) or None."""
    if len(body) < 4:
        return None
    first, n, pseq = struct.unpack_from("<BBH", body, 0)
    if len(body) != 4 + 4 * n:
        return None
    return first, pseq, [struct.unpack_from("<i", body, 4 + 4 * i)[0] for i in range(n)]


def pack_status(status):
    """STATUS body from a dict name -> value holding exactly the STATUS_FIELDS names (the
    handler's on_get_status()); a missing or unknown name is a handler bug: KeyError."""
    if len(status) != len(STATUS_FIELDS):
        raise KeyError("status fields")
    return pack_fields(STATUS_FIELDS, [status[f[0]] for f in STATUS_FIELDS])


def parse_status(body):
    """STATUS -> dict name -> value."""
    vals = struct.unpack(STATUS_FMT, body)
    d = {}
    for i in range(len(STATUS_FIELDS)):
        d[STATUS_FIELDS[i][0]] = vals[i]
    return d


# --- incremental deframer ----------------------------------------------------------------------
READY_NONE = const(0)
READY_FRAME = const(1)     # .frame[0:.length] holds a CRC-checked decoded frame
READY_STATUS = const(2)    # .status[0:.status_len] holds a module status string (without the %)


class Deframer:
    """Byte stream -> frames and module status strings, in bounded memory, for ANY input.

    feed(buf, i, end) consumes bytes from buf[i] until a frame or status string completes or the
    input ends; it returns the index of the next unconsumed byte and sets .ready.  Corrupt input
    is dropped up to the next 0x00 and counted; nothing raises, nothing allocates."""

    def __init__(self):
        self.enc = bytearray(MAX_COBS)
        self.frame = bytearray(MAX_FRAME)
        self.status = bytearray(STATUS_MAX)
        self.length = 0
        self.status_len = 0
        self.ready = READY_NONE
        self._n = 0            # bytes in enc
        self._esc = 0          # previous byte was ESC
        self._skip = 0         # discarding until the next delimiter
        self._in_status = 0
        # error counters (docs/protocol.md "Receiver error counters")
        self.frames = 0
        self.crc_errors = 0
        self.cobs_errors = 0
        self.escape_errors = 0   # bad escape sequence or a raw 0x24 / 0x7D misuse
        self.oversize = 0        # longer than MAX_FRAME
        self.runts = 0           # shorter than header + CRC
        self.length_errors = 0   # LEN does not match the frame length
        self.status_strings = 0
        self.status_errors = 0   # '%' ... not closed by '%' within STATUS_MAX printable bytes
        self.dropped_bytes = 0   # bytes thrown away while resynchronising

    def reset(self):
        """Forget a partial frame (a peer connected or disconnected)."""
        if self._n:
            self.dropped_bytes += self._n
        self._n = 0
        self._esc = 0
        self._skip = 0

    def feed(self, buf, i, end):
        self.ready = READY_NONE
        enc = self.enc
        while i < end:
            b = buf[i]
            i += 1
            if self._in_status:
                if b == STATUS_DELIM:
                    self._in_status = 0
                    self.status_strings += 1
                    self.ready = READY_STATUS
                    return i
                if 0x20 <= b < 0x7F and self.status_len < STATUS_MAX:
                    self.status[self.status_len] = b
                    self.status_len += 1
                    continue
                # not a status string after all: count it and treat b as stream data
                self._in_status = 0
                self.status_errors += 1
                self.dropped_bytes += self.status_len
            if b == STATUS_DELIM:
                self._in_status = 1
                self.status_len = 0
                continue
            if b == DELIM:
                if self._skip or self._esc:
                    if self._esc:
                        self.escape_errors += 1
                    self.dropped_bytes += self._n
                    self._skip = 0
                    self._esc = 0
                    self._n = 0
                    continue
                n = self._n
                self._n = 0
                if n == 0:
                    continue  # empty frame: a sender's resync delimiter
                if self._decode(n):
                    self.frames += 1
                    self.ready = READY_FRAME
                    return i
                continue
            if self._skip:
                self.dropped_bytes += 1
                continue
            if self._esc:
                self._esc = 0
                b ^= ESC_XOR
                if b != 0x24 and b != 0x25 and b != ESC:
                    self.escape_errors += 1
                    self._skip = 1
                    continue
            elif b == ESC:
                self._esc = 1
                continue
            elif b == 0x24:
                self.escape_errors += 1  # never sent raw by a conforming encoder
                self._skip = 1
                continue
            if self._n >= MAX_COBS:
                self.oversize += 1
                self._skip = 1
                continue
            enc[self._n] = b
            self._n += 1
        return i

    def _decode(self, n):
        # COBS-decode enc[0:n] into frame, then check length and CRC (residue 0, fact sheet s.6).
        enc = self.enc
        out = self.frame
        i = 0
        o = 0
        while i < n:
            code = enc[i]
            i += 1
            stop = i + code - 1
            if stop > n:
                self.cobs_errors += 1
                self.dropped_bytes += n
                return 0
            while i < stop:
                out[o] = enc[i]
                o += 1
                i += 1
            if code < 0xFF and i < n:
                out[o] = 0
                o += 1
        if o < HDR_LEN + CRC_LEN:
            self.runts += 1
            self.dropped_bytes += n
            return 0
        if crc16_ccitt(out, 0, o) != 0:
            self.crc_errors += 1
            self.dropped_bytes += n
            return 0
        # LEN must account for every byte.  The CRC alone cannot catch a frame that gained
        # trailing zero bytes (a delimiter hit by a bit error decodes as an extra 0x00, and
        # CRC-16/CCITT-FALSE of M|CRC|00 is still valid), so the length is checked as well.
        # (Only for version-1 frames: other versions are passed on, for the dispatcher to
        # refuse with R_BAD_VERSION.)
        want = o
        if (out[0] >> 4) == VERSION:
            want = HDR_LEN + out[3] + CRC_LEN
            if out[0] & F_AUTH:
                want += AUTH_LEN
        if o != want:
            self.length_errors += 1
            self.dropped_bytes += n
            return 0
        self.length = o
        return 1
