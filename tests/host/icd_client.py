"""An app-channel client written from docs/protocol.md and docs/security.md alone.

It does not import firmware/protocol.py, firmware/auth.py or host_tools: framing is the `cobs`
package (PyPI) + binascii.crc_hqx (CRC-16/CCITT-FALSE, ICD s.2.1) + the s.2.3 stuffing, tags are
Python's hmac (s.3.3), and every body layout below is transcribed from the ICD's tables.  Tests
use it as the independent reference for the device's app channel (issue 11 items 7 and 10).
"""
import binascii
import hashlib
import hmac
import struct

from cobs import cobs

# ICD s.4 message types
GET_INFO, GET_PARAMS, SET_PARAMS, GET_STATUS, SET_TELEMETRY, GET_AUTH = (
    0x20, 0x21, 0x22, 0x23, 0x26, 0x27)
ACK, NAK, INFO, PARAMS, STATUS, TELEMETRY, AUTH_INFO = 0x40, 0x41, 0x42, 0x43, 0x44, 0x45, 0x46
SP_FIRST, SP_MORE = 0x01, 0x02          # s.4.6 flags
PID_FRAME = 0xFF                        # s.4.9
R_BAD_LENGTH = 5                        # s.5
R_REPLAY = 9
MAX_BODY = 224                          # s.2
STATUS_PARAM_SEQ_OFFSET = 8             # s.4.7: state, swing, knee_l, knee_r u8; faults i32


def stuff(data):
    out = bytearray()
    for b in data:
        if b in (0x24, 0x25, 0x7D):
            out += bytes((0x7D, b ^ 0x20))
        else:
            out.append(b)
    return bytes(out)


def unstuff(data):
    out = bytearray()
    i = 0
    while i < len(data):
        if data[i] == 0x7D:
            out.append(data[i + 1] ^ 0x20)
            i += 2
        else:
            out.append(data[i])
            i += 1
    return bytes(out)


def raw_frame(msg_type, seq, body, key=None, counter=0):
    """VF | TYPE | SEQ | LEN | body | [COUNTER | TAG] | CRC16 big-endian (s.2, s.3.3)."""
    vf = 0x10 | (0x01 if key is not None else 0)
    f = bytes((vf, msg_type, seq & 0xFF, len(body))) + bytes(body)
    if key is not None:
        f += struct.pack("<I", counter)
        f += hmac.new(key, f, hashlib.sha256).digest()[:16]
    return f + struct.pack(">H", binascii.crc_hqx(f, 0xFFFF))


def wire(msg_type, seq, body=b"", key=None, counter=0):
    return stuff(cobs.encode(raw_frame(msg_type, seq, body, key, counter))) + b"\x00"


def frames(stream):
    """Device -> app bytes -> [(type, seq, body)] of every CRC-valid version-1 frame (status
    strings %...% removed first, s.2.2)."""
    data = bytearray()
    i = 0
    while i < len(stream):
        if stream[i] == 0x25:
            j = stream.find(b"%", i + 1)
            i = len(stream) if j < 0 else j + 1
            continue
        data.append(stream[i])
        i += 1
    out = []
    for seg in bytes(data).split(b"\x00"):
        if not seg:
            continue
        try:
            raw = cobs.decode(unstuff(seg))
        except (cobs.DecodeError, IndexError):
            continue
        if len(raw) < 6 or binascii.crc_hqx(raw, 0xFFFF) != 0 or raw[0] >> 4 != 1:
            continue
        out.append((raw[1], raw[2], raw[4:4 + raw[3]]))
    return out


def set_params_body(pairs, flags=SP_FIRST):
    """s.4.6: flags u8, n u8, n x (pid u8, value i32le)."""
    return bytes((flags, len(pairs))) + b"".join(struct.pack("<Bi", p, v) for p, v in pairs)


def parse_applied_ack(body):
    """s.4.6 success ACK: 22 seq | 00 | param_seq u16 | table_crc u32 | n u8 | n x (pid, value)."""
    assert body[2] == 0, body
    pseq, crc, n = struct.unpack_from("<HIB", body, 3)
    echo = [struct.unpack_from("<Bi", body, 10 + 5 * i) for i in range(n)]
    return pseq, crc, echo


def parse_nak(body):
    """s.4.9: acked TYPE, acked SEQ, n, n x (pid, reason)."""
    return body[0], body[1], [(body[3 + 2 * i], body[4 + 2 * i]) for i in range(body[2])]


def parse_params(body):
    """s.4.5: first u8, n u8, param_seq u16, n x value i32."""
    first, n, pseq = struct.unpack_from("<BBH", body, 0)
    return first, pseq, list(struct.unpack_from("<%di" % n, body, 4))


def table_crc(values):
    """s.4.6: CRC-32 (zlib) of all active values as int32le in pid order."""
    return binascii.crc32(struct.pack("<%di" % len(values), *values)) & 0xFFFFFFFF
