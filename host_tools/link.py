"""Host side of the BLE-UART app channel: a serial link, request/response with timeout and
retries, and the device operations `params push/pull` and `monitor` need.

Framing, message types and body layouts are firmware/protocol.py's (encode_frame, Deframer,
set_params_chunks, parse_*): the same code the firmware runs, no copy (docs/architecture.md,
"Bench and host").  The port is opened with pyserial's serial_for_url, so a USB-UART
(/dev/ttyUSB0), a bench TCP port (socket://127.0.0.1:7001), a pty path and loop:// all work.

Request/response rules (docs/protocol.md s.3.2, firmware/drivers/ble.py):
- Every request gets a fresh 8-bit seq (the first one of a Link is random: nothing on the device
  depends on it).  A retry resends the *same* bytes (same seq, same counter): the device answers
  a read afresh, and a byte-identical state-changing request from its reply cache instead of
  executing it again, so a retry after a lost reply is safe for every request, SET_PARAMS
  included.
- One request is outstanding at a time; replies received before it was sent are dropped
  (drain).  ACK/NAK name the request's type and seq; INFO/PARAMS/STATUS replies are matched by
  type (and, for PARAMS, by the first pid asked for).
- A session starts with GET_INFO: it checks that the device's parameter table is the one this
  host imports (TABLE_ID) before any parameter is read or written by pid.
- Time: `clock` (default time.monotonic) measures the reply timeouts.  The bench passes its
  virtual clock and a port whose blocking read hands control to the bench
  (hil_bench/app_client.py), so scenario pushes run this code in virtual time.
- A parameter set longer than one frame is sent as SET_PARAMS chunks (SP_FIRST ... SP_MORE ...
  last).  The device only stages chunks and applies the whole set atomically when the last one
  arrives and validates; a link that drops mid-transfer leaves the staged part to expire
  (SET_STAGE_TIMEOUT_MS) and the active set untouched.
- Authentication (docs/security.md): state-changing requests (protocol.AUTHENTICATED) carry the
  F_AUTH trailer - a counter and HMAC-SHA256(key, frame up to the counter)[0:16], computed here
  with Python's hmac module (host_tools/key_cmd.Signer), not with firmware/auth.py.  Before the
  first signed request of a session the host reads the device's GET_AUTH (key id, last accepted
  counter) and uses a counter above both that and its own state file.  A retry resends the same
  bytes (same counter): the device answers it from its reply cache.  A NAK R_REPLAY (another
  host used the key, or the device rebooted past its high-water mark) makes the host re-read
  GET_AUTH and send once more with a fresh counter.
"""
import random
import struct
import time

import serial

from firmware import params as PR
from firmware import protocol as P

from host_tools.errors import UsageError

BAUDRATE = 115200            # RN4871 / NINA-B1 UART default (shared/reference/ble_uart.md s.3)
DEFAULT_TIMEOUT_S = 0.5       # docs/protocol.md s.7: app request timeout 500 ms, then resend
DEFAULT_RETRIES = 2


class LinkError(UsageError):
    """The link failed: port cannot be opened, dropped, or the device does not answer."""


class LinkTimeout(LinkError):
    pass


class DeviceRefused(UsageError):
    """The device answered NAK.  .errors = [(pid, reason)] as sent (pid PID_FRAME = whole
    frame)."""

    def __init__(self, msg, errors=()):
        UsageError.__init__(self, msg)
        self.errors = list(errors)
        self.detail = ""


def reason_text(pid, reason):
    r = P.REASON_NAMES[reason] if 0 <= reason < len(P.REASON_NAMES) else "reason %d" % reason
    if pid == P.PID_FRAME:
        if reason in AUTH_HINTS:
            return "whole request: %s (%s)" % (r, AUTH_HINTS[reason])
        return "whole request: %s" % r
    if 0 <= pid < PR.N_PARAMS:
        return "%s: %s" % (PR.TABLE[pid][1], r)
    return "pid %d: %s" % (pid, r)


AUTH_HINTS = {
    P.R_AUTH: "no valid authentication tag: this host does not hold the device's key "
              "(give --key FILE)",
    P.R_REPLAY: "message counter already used (replay refused)",
    P.R_LOCKED: "the device is locked out after failed authentication attempts",
    P.R_NO_KEY: "the device has no key: provision one over its wired link (key provision)",
}


class Frame:
    """One decoded frame received from the device."""

    __slots__ = ("type", "seq", "flags", "body")

    def __init__(self, raw):
        self.flags = raw[0] & 0x0F
        self.type = raw[1]
        self.seq = raw[2]
        end = len(raw) - P.CRC_LEN
        if self.flags & P.F_AUTH:
            end -= P.AUTH_LEN
        self.body = bytes(raw[P.HDR_LEN:end])

    def __repr__(self):
        return "Frame(%s seq=%d %d bytes)" % (P.TYPE_NAMES.get(self.type, hex(self.type)),
                                              self.seq, len(self.body))


class Link:
    """A request/response connection to the device's app channel."""

    def __init__(self, url, timeout=DEFAULT_TIMEOUT_S, retries=DEFAULT_RETRIES,
                 baudrate=BAUDRATE, port=None, signer="default", clock=time.monotonic,
                 first_seq=None, trace=None):
        """signer: a host_tools.key_cmd.Signer, None (never sign), or "default" (the default
        key file, ~/.config/phoenix/device.key or $PHOENIX_KEY, if it exists - loaded when the
        first state-changing request needs it).  clock: seconds, for the reply timeouts.
        first_seq: the seq before the first request (default random).  trace: a list that gets
        one dict per request answered (what, seq, tries, reply type and seq, time)."""
        self.url = url
        self.clock = clock
        self.trace = trace
        self.signer = signer
        self.auth_info = None    # the device's GET_AUTH answer, read once per session
        self.timeout = float(timeout)
        self.retries = int(retries)
        if port is None:
            try:
                port = serial.serial_for_url(url, baudrate=baudrate, timeout=0.05)
            except (serial.SerialException, ValueError, OSError) as e:
                raise LinkError("cannot open %s: %s" % (url, e))
        self.port = port
        self.deframer = P.Deframer()
        self._buf = b""
        self._pos = 0
        self._seq = random.randrange(256) if first_seq is None else first_seq & 0xFF
        self.telemetry = []      # TELEMETRY frames seen while waiting for replies (monitor)
        self.status_strings = []  # module status strings (%...%) seen on the link

    # --- context manager ---------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self):
        try:
            self.port.close()
        except Exception:
            pass

    # --- bytes ---------------------------------------------------------------------------------
    def _lost(self, e):
        return LinkError("link to %s lost: %s" % (self.url, e))

    def write(self, data):
        try:
            self.port.write(data)
            self.port.flush()
        except (serial.SerialException, OSError) as e:
            raise self._lost(e)

    def _fill(self, wait_s):
        try:
            self.port.timeout = max(0.0, wait_s)
            data = self.port.read(1)
            if data:
                self.port.timeout = 0
                data += self.port.read(4096)
        except (serial.SerialException, OSError) as e:
            raise self._lost(e)
        self._buf = data
        self._pos = 0
        return len(data)

    def read_frame(self, deadline):
        """Next CRC-checked frame before self.clock() reaches deadline, else None."""
        d = self.deframer
        while True:
            while self._pos < len(self._buf):
                self._pos = d.feed(self._buf, self._pos, len(self._buf))
                if d.ready == P.READY_FRAME:
                    return Frame(bytes(d.frame[0:d.length]))
                if d.ready == P.READY_STATUS:
                    self.status_strings.append(bytes(d.status[0:d.status_len]))
            left = deadline - self.clock()
            if left <= 0:
                return None
            self._fill(min(left, 0.05))

    def drain(self):
        """Drop replies already received (stale answers to an earlier request); TELEMETRY
        frames among them are kept for the monitor."""
        try:
            self.port.timeout = 0
            pending = self._buf[self._pos:] + self.port.read(65536)
        except (serial.SerialException, OSError) as e:
            raise self._lost(e)
        self._buf = pending
        self._pos = 0
        d = self.deframer
        while self._pos < len(self._buf):
            self._pos = d.feed(self._buf, self._pos, len(self._buf))
            if d.ready == P.READY_FRAME and d.frame[1] == P.T_TELEMETRY:
                self.telemetry.append(Frame(bytes(d.frame[0:d.length])))
        self._buf = b""
        self._pos = 0

    # --- requests ------------------------------------------------------------------------------
    def next_seq(self):
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def request(self, msg_type, body=b"", reply_type=None, match=None, what=None, sign=None):
        """Send one request and return the device's answer Frame.

        reply_type: the expected non-ACK reply type (T_INFO, T_PARAMS, T_STATUS), or None when
        an ACK is expected.  match(frame) -> bool narrows which reply counts.  sign: None = sign
        the state-changing types (protocol.AUTHENTICATED) when the device enforces
        authentication, False = never, True = always.  A NAK naming this request raises
        DeviceRefused; no answer after 1 + retries tries raises LinkTimeout."""
        what = what or P.TYPE_NAMES.get(msg_type, hex(msg_type))
        try:
            signer = self._signer_for(msg_type, sign)
            try:
                return self._request(msg_type, body, reply_type, match, what, signer)
            except DeviceRefused as e:
                if signer is None or e.errors != [(P.PID_FRAME, P.R_REPLAY)]:
                    raise self._explained(e)
                # another host used the key, or the device rebooted past its high-water mark:
                # resync the counter from GET_AUTH and send once more with a fresh one
                self.auth_info = get_auth(self)
                try:
                    return self._request(msg_type, body, reply_type, match, what, signer)
                except DeviceRefused as e2:
                    raise self._explained(e2)
        except LinkTimeout:
            raise
        except LinkError as e:
            raise LinkError("%s (during %s)" % (e, what))

    def _explained(self, e):
        if (P.PID_FRAME, P.R_LOCKED) in e.errors:
            try:
                left = get_auth(self)["lockout_ms"]
                e2 = DeviceRefused("%s; locked for another %.1f s" % (e, left / 1000.0),
                                   e.errors)
                e2.detail = "locked for another %.1f s" % (left / 1000.0)
                return e2
            except UsageError:
                pass
        return e

    def _signer_for(self, msg_type, sign):
        if sign is False or (sign is None and msg_type not in P.AUTHENTICATED):
            return None
        if self.auth_info is None:
            self.auth_info = get_auth(self)
        info = self.auth_info
        if not info["flags"] & P.AI_ENFORCED and not sign:
            return None       # an unsecured device (or protocol-v1 firmware): trailer not needed
        if self.signer == "default":
            from host_tools import key_cmd
            self.signer = key_cmd.signer_for(None)
        signer = self.signer
        if signer is None:
            return None       # sent unsigned: the device answers R_AUTH / R_NO_KEY
        if info["flags"] & P.AI_KEY and info["key_id"] != signer.key_id:
            raise UsageError("the device holds key 0x%08x, this host's key is 0x%08x (%s): "
                             "nothing sent" % (info["key_id"], signer.key_id, signer.path))
        return signer

    def _request(self, msg_type, body, reply_type, match, what, signer=None):
        seq = self.next_seq()
        if signer is None:
            wire = P.encode_frame(msg_type, seq, body)
        else:
            counter = signer.next_counter(self.auth_info["counter"] if self.auth_info else 0)
            tag = signer.tag(P.signing_bytes(msg_type, seq, body, counter))
            wire = P.encode_frame(msg_type, seq, body, P.F_AUTH, counter, tag)
        self.drain()
        for attempt in range(1 + self.retries):
            self.write(wire)
            deadline = self.clock() + self.timeout
            while True:
                f = self.read_frame(deadline)
                if f is None:
                    break
                if f.type == P.T_TELEMETRY:
                    self.telemetry.append(f)
                    continue
                if f.type in (P.T_ACK, P.T_NAK):
                    if len(f.body) < 2 or f.body[0] != msg_type or f.body[1] != seq:
                        continue  # answers an earlier request
                    self._note(what, seq, attempt, f)
                    if f.type == P.T_NAK:
                        parsed = P.parse_nak(f.body)
                        errs = parsed[2] if parsed else []
                        raise DeviceRefused(
                            "device refused %s: %s" % (what, "; ".join(
                                [reason_text(p, r) for p, r in errs]) or "no reason given"),
                            errs)
                    if reply_type is None and (match is None or match(f)):
                        return f
                    continue
                if reply_type is not None and f.type == reply_type and (match is None or match(f)):
                    self._note(what, seq, attempt, f)
                    return f
        self._note(what, seq, self.retries, None)
        raise LinkTimeout("no answer to %s from %s within %g s (%d tries)"
                          % (what, self.url, self.timeout, 1 + self.retries))


    def _note(self, what, seq, attempt, f):
        if self.trace is not None:
            self.trace.append({"request": what, "seq": seq, "tries": attempt + 1,
                               "reply": P.TYPE_NAMES.get(f.type, hex(f.type)) if f else None,
                               "reply_seq": f.seq if f else None,
                               "t_s": round(self.clock(), 3)})


# --- device operations -------------------------------------------------------------------------


def open_from_args(args):
    """The Link of a device command: --port, --timeout, --retries and, where the command has it,
    --key.  Signed requests use --key FILE, else the default key file if it exists
    (docs/security.md); a key file that group/others can read is refused."""
    signer = "default"
    if getattr(args, "key", None):
        from host_tools import key_cmd
        signer = key_cmd.signer_for(args.key)
    return Link(args.port, timeout=args.timeout, retries=args.retries, signer=signer)

def get_info(link):
    """GET_INFO -> dict; refuses (UsageError) a device whose protocol or parameter table differs
    from the firmware package this host imports."""
    f = link.request(P.T_GET_INFO, b"", reply_type=P.T_INFO)
    if len(f.body) != struct.calcsize(P.INFO_FMT):
        raise LinkError("device sent a malformed INFO (%d bytes)" % len(f.body))
    (proto, n_params, table_id, fmt, log_schema, log_rec, max_body,
     tag_len) = struct.unpack(P.INFO_FMT, f.body)
    info = {"proto_version": proto, "n_params": n_params, "table_id": table_id,
            "params_format": fmt, "log_schema": log_schema, "log_record_size": log_rec,
            "max_body": max_body, "tag_len": tag_len}
    if proto != P.VERSION:
        raise UsageError("device speaks protocol version %d, this host %d" % (proto, P.VERSION))
    if n_params != PR.N_PARAMS or table_id != PR.TABLE_ID:
        raise UsageError("device parameter table differs from this host's (device %d params, "
                         "table id 0x%08x; host %d, 0x%08x): use host tools from the same "
                         "firmware release" % (n_params, table_id, PR.N_PARAMS, PR.TABLE_ID))
    return info


def get_params(link):
    """GET_PARAMS in MAX_GET_COUNT pieces -> (param_seq, [N_PARAMS stored ints]).  If the set
    changes between pieces (param_seq differs) the pull is repeated once."""
    for _attempt in range(2):
        values = []
        seqs = set()
        while len(values) < PR.N_PARAMS:
            first = len(values)
            count = min(P.MAX_GET_COUNT, PR.N_PARAMS - first)
            f = link.request(P.T_GET_PARAMS, P.get_params_body(first, count),
                             reply_type=P.T_PARAMS,
                             match=lambda fr, first=first: len(fr.body) >= 1 and fr.body[0] == first,
                             what="GET_PARAMS %d..%d" % (first, first + count - 1))
            parsed = P.parse_params(f.body)
            if parsed is None or not parsed[2]:
                raise LinkError("device sent a malformed PARAMS reply")
            values.extend(parsed[2][:PR.N_PARAMS - first])
            seqs.add(parsed[1])
        if len(seqs) == 1:
            return seqs.pop(), values
    raise LinkError("device parameter set kept changing during the pull")


def get_auth(link):
    """GET_AUTH -> dict(flags, key_id, counter, lockout_ms, failures).  A device that does not
    know the request (protocol v1 firmware) reports flags 0: nothing enforced."""
    try:
        f = link.request(P.T_GET_AUTH, b"", reply_type=P.T_AUTH_INFO, sign=False)
    except DeviceRefused as e:
        if e.errors == [(P.PID_FRAME, PR.R_UNKNOWN)]:
            return {"flags": 0, "key_id": 0, "counter": 0, "lockout_ms": 0, "failures": 0}
        raise
    if len(f.body) != struct.calcsize(P.AUTH_INFO_FMT):
        raise LinkError("device sent a malformed AUTH_INFO (%d bytes)" % len(f.body))
    fl, kid, ctr, left, fails = struct.unpack(P.AUTH_INFO_FMT, f.body)
    return {"flags": fl, "key_id": kid, "counter": ctr, "lockout_ms": left, "failures": fails}


def get_status(link):
    f = link.request(P.T_GET_STATUS, b"", reply_type=P.T_STATUS)
    if len(f.body) != P.STATUS_LEN:
        raise LinkError("device sent a malformed STATUS (%d bytes)" % len(f.body))
    return P.parse_status(f.body)


def set_telemetry(link, period_ms):
    """Start (period_ms > 0) or stop (0) the TELEMETRY stream; returns the period granted."""
    f = link.request(P.T_SET_TELEMETRY, struct.pack("<H", int(period_ms) & 0xFFFF))
    return struct.unpack_from("<H", f.body, 2)[0] if len(f.body) >= 4 else period_ms


def set_params(link, values, on_chunk=None):
    """Send a complete set (N_PARAMS stored ints) so that the device applies it atomically.

    All pairs go in SET_PARAMS chunks; only the last one makes the device validate and apply
    the staged whole.  Returns the applied ACK as parsed by protocol.parse_set_ack.  Raises
    DeviceRefused (NAK: nothing applied), LinkTimeout / LinkError (see push_params for what the
    device then holds)."""
    pairs = [(pid, int(values[pid])) for pid in range(PR.N_PARAMS)]
    chunks = P.set_params_chunks(pairs)
    sent = 0
    for i, body in enumerate(chunks):
        last = i == len(chunks) - 1
        flags, part = P.parse_set_params(body)
        f = link.request(P.T_SET_PARAMS, body,
                         what="SET_PARAMS chunk %d/%d" % (i + 1, len(chunks)))
        ack = P.parse_set_ack(f.body)
        sent += len(part)
        if not last:
            if ack["result"] != P.ACK_STAGED or ack.get("staged") != sent:
                raise LinkError("device did not stage chunk %d/%d (result %d, staged %s)"
                                % (i + 1, len(chunks), ack["result"], ack.get("staged")))
        elif ack["result"] != P.ACK_APPLIED:
            raise LinkError("device did not apply the set (result %d)" % ack["result"])
        if on_chunk is not None:
            on_chunk(i + 1, len(chunks))
    ack["last_pairs"] = part
    return ack
