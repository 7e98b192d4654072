# BLE link driver: parses the byte stream of the main-board BLE-UART module (seed Section 2.6:
# "two Bluetooth modules, one on the crutch and one on the main control board"; the tablet app
# of Sections 2.7 / 4.7 reaches the same module) and carries two logical channels, told apart by
# the message type (firmware/protocol.py, docs/protocol.md):
#
#   pilot channel  crutch -> BUTTON press/release, HEARTBEAT; device -> PILOT_ACK.  Button events
#                  go into a preallocated ring that the tick drains with pop_event().
#   app channel    GET_INFO / GET_PARAMS / SET_PARAMS / GET_STATUS / SET_TELEMETRY requests,
#                  answered through `handler`; TELEMETRY stream.  Nothing on this channel can reach
#                  the event ring: no app message causes motion or a state transition (seed
#                  Section 4.2, "the therapist cannot command state transitions from the app").
#
# Contexts: poll(), send(), send_telemetry() run in background() (may allocate, bounded work).
# tick() and pop_event() run in the 1 kHz tick (allocation-free).  Shared state: the event ring
# (background writes slot then head, tick reads slot then tail), pilot_age_ms (background stores
# 0, the tick increments) and _release_due / held (tick only).
#
# Handler interface (the control loop implements it; docs/protocol.md "Handler"):
#   handler.on_get_params()      -> (param_seq, values)  active stored values, len N_PARAMS
#   handler.on_set_params(pairs) -> [(pid, reason), ...]  validate the active set with `pairs`
#                                   applied; apply all or nothing; [] = applied
#   handler.on_get_status()      -> dict: exactly the protocol.STATUS_FIELDS names -> int
#
# Authentication (docs/security.md, docs/protocol.md s.3.3): with an `auth` (firmware.auth
# Authenticator) attached, every state-changing request (protocol.AUTHENTICATED: SET_PARAMS,
# SET_TELEMETRY, PROVISION) must carry a valid counter + tag trailer; anything else is NAKed
# with R_AUTH / R_REPLAY / R_LOCKED / R_NO_KEY before the request is even parsed, so the handler
# never sees it.  GET_* stay open.  PROVISION is accepted only on a link built with wired=True
# (the USB/REPL UART: physical access), and once a key exists only when signed with that key.
# Without an `auth` the link behaves as protocol v1 did (trailer optional): that mode exists for
# framing/dispatch unit tests; firmware/board.py and the bench always attach an Authenticator.
from array import array
import struct

from firmware.compat import const
from firmware import protocol as P
from firmware import params
from firmware import auth as A
from firmware.drivers import sdlog

_EV_RING = const(16)
_EV_MASK = const(15)
_MS_MASK = const(0x3FFFFFFF)
PILOT_AGE_NEVER = const(1000000000)   # pilot_age_ms before the first pilot frame
_PILOT_TIMEOUT_MS = const(600)        # protocol.PILOT_TIMEOUT_MS (a const copy for tick(): a
                                      # module attribute is two lookups; checked below)
_RX_CHUNK = const(64)


def _ms_since(now, then):
    return (now - then) & _MS_MASK


def merge_pairs(values, pairs):
    """Helper for handlers: a copy of `values` (array('i')) with the (pid, value) pairs set."""
    out = array("i", values)
    for pid, v in pairs:
        out[pid] = v
    return out


if _PILOT_TIMEOUT_MS != P.PILOT_TIMEOUT_MS:
    raise ImportError("ble: _PILOT_TIMEOUT_MS is out of date")


class BleLink:
    def __init__(self, uart, handler, accept=P.CH_MASK_ALL, max_bytes=512, auth=None,
                 wired=False, pilot_uart=None):
        self.uart = uart
        # Two-module board (docs/protocol.md s.1): the crutch's module on its own UART.  Then
        # pilot frames are accepted only from pilot_uart and PILOT_ACKs go only there, app frames
        # only from `uart`: the tablet's module never carries (or receives) a pilot frame.
        self.pilot_uart = pilot_uart
        self.pilot_deframer = P.Deframer() if pilot_uart is not None else None
        self.handler = handler
        self.auth = auth              # firmware.auth.Authenticator, or None (unsecured link)
        self.wired = wired            # the wired provisioning link (USB/REPL UART), not BLE
        self.accept = accept          # channels this UART may carry (two-module boards: one each)
        if pilot_uart is not None:
            self.accept = accept & ~P.CH_MASK_PILOT
        self.max_bytes = max_bytes    # bytes parsed per poll()
        self._rx = bytearray(_RX_CHUNK)
        self.deframer = P.Deframer()
        # event ring (background -> tick)
        self._ev = bytearray(_EV_RING)
        self._ev_head = 0
        self._ev_tail = 0
        # tick-owned
        self.now_ms = 0
        self.pilot_age_ms = PILOT_AGE_NEVER
        self.pilot_ok = 0
        self.held = 0                 # buttons held, as seen by the tick (protocol HELD_*)
        self.last_event = 0           # the last event pop_event() returned (the log record's
                                      # event field: DriverHw.log reads and clears it)
        self._release_due = 0
        self.pilot_timeouts = 0
        # background-owned pilot state
        self._bg_held = 0
        self._bg_timeouts = 0         # pilot_timeouts when the background last looked
        self._pilot_seq = -1
        self._pilot_seq_ms = 0
        self.crutch_battery = P.BATTERY_UNKNOWN
        # app state.  Reply cache (docs/protocol.md s.3.2): only the last STATE-CHANGING request
        # (protocol.AUTHENTICATED) is remembered, as its whole frame (header, body, trailer, CRC),
        # with its reply, for REPLY_CACHE_MS: a byte-identical resend (the app's retry after a
        # lost reply) is answered from it and not acted on again.  Reads are always answered
        # fresh.  Module status strings do not touch it (they can be forged, s.2.2).
        self._app_req = None          # the cached request frame (bytes)
        self._app_reply = None        # its reply (wire bytes)
        self._app_req_ms = 0
        self._last_wire = None        # reply of the request being handled
        self._staged = None           # pairs of a chunked SET_PARAMS
        self._staged_ms = 0
        self.telemetry_period_ms = 0
        self._telem_ms = 0
        self._telem_buf = bytearray(1 + sdlog.RECORD_SIZE)
        self._tx_seq = bytearray(2)
        self.auth_verify = None       # optional extra hook: callable(signed_bytes, counter, tag) -> bool
        self.connected = 0
        # counters (parser-level ones live in self.deframer)
        self.unknown_types = 0
        self.wrong_channel = 0
        self.version_errors = 0
        self.length_errors = 0
        self.pilot_dups = 0
        self.app_dups = 0
        self.bad_button = 0
        self.event_overflows = 0
        self.auth_frames = 0
        self.auth_failures = 0
        self.handler_errors = 0
        self.auth_refused = [0] * len(P.REASONS)   # NAKs of the authentication gate, by reason
        self.provision_refused = 0
        self.provisions = 0
        self.connects = 0
        self.disconnects = 0
        self.stream_opens = 0
        self.status_other = 0
        self.tx_frames = 0
        self.tx_short = 0

    # ================================================================== tick side
    def tick(self):
        """Once per 1 ms tick: advance the link clock and the pilot watchdog.  When no pilot
        frame arrived for PILOT_TIMEOUT_MS every held button is released (pop_event delivers the
        releases), so a lost crutch never keeps "forward held" walking."""
        self.now_ms = (self.now_ms + 1) & _MS_MASK
        a = self.pilot_age_ms
        if a < PILOT_AGE_NEVER:
            a += 1
            self.pilot_age_ms = a
        if a >= _PILOT_TIMEOUT_MS:
            if self.pilot_ok:
                self.pilot_ok = 0
                self.pilot_timeouts += 1
                self._release_due |= self.held
        else:
            self.pilot_ok = 1

    def pop_event(self):
        """Tick: next pilot event code (protocol EV_*) or 0.  Updates .held."""
        r = self._release_due
        if r:
            if r & P.HELD_FWD:
                self._release_due = r & ~P.HELD_FWD
                self.held &= ~P.HELD_FWD
                self.last_event = P.EV_FWD_RELEASE
                return P.EV_FWD_RELEASE
            self._release_due = 0
            self.held &= ~P.HELD_BACK
            self.last_event = P.EV_BACK_RELEASE
            return P.EV_BACK_RELEASE
        t = self._ev_tail
        if t == self._ev_head:
            return 0
        e = self._ev[t]
        self._ev_tail = (t + 1) & _EV_MASK
        if e == P.EV_FWD_PRESS:
            self.held |= P.HELD_FWD
        elif e == P.EV_FWD_RELEASE:
            self.held &= ~P.HELD_FWD
        elif e == P.EV_BACK_PRESS:
            self.held |= P.HELD_BACK
        elif e == P.EV_BACK_RELEASE:
            self.held &= ~P.HELD_BACK
        if e:
            self.last_event = e
        return e

    # ================================================================== background side
    def _push(self, ev):
        h = self._ev_head
        nh = (h + 1) & _EV_MASK
        if nh == self._ev_tail:
            self.event_overflows += 1
            return 0
        self._ev[h] = ev
        self._ev_head = nh
        return 1

    def poll(self):
        """Background: read and parse up to max_bytes (per UART); dispatch complete frames and
        status strings.  Returns the number of frames handled."""
        frames = self._poll(self.uart, self.deframer, self.accept)
        if self.pilot_uart is not None:
            frames += self._poll(self.pilot_uart, self.pilot_deframer, P.CH_MASK_PILOT)
        return frames

    def _poll(self, uart, d, accept):
        rx = self._rx
        frames = 0
        budget = self.max_bytes
        while budget > 0:
            avail = uart.any()
            if not avail:
                break
            n = uart.readinto(rx, min(avail, len(rx), budget))
            if not n:
                break
            budget -= n
            i = 0
            while i < n:
                i = d.feed(rx, i, n)
                if d.ready == P.READY_FRAME:
                    frames += 1
                    self._dispatch(d.frame, d.length, accept)
                elif d.ready == P.READY_STATUS:
                    self._on_status(bytes(d.status[0:d.status_len]), d)
        return frames

    def _on_status(self, s, d):
        # RN4871 status strings (fact sheet section 3): %CONNECT,...%, %DISCONNECT%, %STREAM_OPEN%.
        # They arrive IN BAND: the remote peer of a transparent UART can send the same 12 bytes
        # "%DISCONNECT%" as the module (docs/security.md T10), so a status string must not be
        # able to do anything a forger gains from.  They are counted (diagnostics) and drop the
        # partial frame (a real disconnect truncates one; a forger can corrupt a frame in flight
        # with any garbage byte anyway).  They do NOT release held buttons (a real crutch loss
        # stops its heartbeats: the tick's PILOT_TIMEOUT_MS watchdog releases within 600 ms),
        # reset the pilot sequence state, clear the reply cache or staged chunks, or stop
        # telemetry (docs/protocol.md s.2.2).
        if s == b"DISCONNECT":
            self.disconnects += 1
            self.connected = 0
            d.reset()
        elif s == b"CONNECT" or s[:8] == b"CONNECT,":
            self.connects += 1
            self.connected = 1
            d.reset()
        elif s == b"STREAM_OPEN":
            self.stream_opens += 1
        else:
            self.status_other += 1

    def _dispatch(self, f, n, accept):
        vf = f[0]
        t = f[1]
        seq = f[2]
        ch = P.channel_of(t)
        if ch < 0:
            self.unknown_types += 1
            return
        if not (accept & (1 << ch)):
            self.wrong_channel += 1
            return
        end = P.HDR_LEN + f[3]  # the deframer checked LEN against the frame length
        flags = vf & 0x0F
        if (vf >> 4) != P.VERSION or (flags & ~P.FLAGS_KNOWN):
            self.version_errors += 1
            if ch == P.CH_APP:
                self._refuse(t, seq, params.R_BAD_VERSION)
            return
        if flags & P.F_AUTH:
            self.auth_frames += 1
            if self.auth_verify is not None:
                counter = struct.unpack_from("<I", f, end)[0]
                ok = self.auth_verify(bytes(f[0:end + P.CTR_LEN]), counter,
                                      bytes(f[end + P.CTR_LEN:end + P.AUTH_LEN]))
                if not ok:
                    self.auth_failures += 1
                    if ch == P.CH_APP:
                        self._refuse(t, seq, P.R_AUTH)
                    return
        if ch == P.CH_PILOT:
            # only BUTTON and HEARTBEAT are acted on (anything else: unknown_types)
            self._pilot(t, seq, f, P.HDR_LEN, end)
            return
        req = None
        if t == P.T_SET_PARAMS or t == P.T_SET_TELEMETRY or t == P.T_PROVISION:
            req = bytes(f[0:n])       # the whole frame: the reply cache's key (s.3.2)
            if not self._authorize(t, seq, f, end, flags, req):
                return
        self._app(t, seq, bytes(f[P.HDR_LEN:end]), req)

    def _refuse(self, t, seq, reason):
        # A NAK of the frame as a whole that is NOT stored as the cached reply: the cache must
        # keep answering the last request that was actually handled (docs/protocol.md s.3.2).
        self.send(P.T_NAK, P.nak_body(t, seq, ((P.PID_FRAME, reason),)))
        return 0

    def _cached(self, req):
        # the reply cache holds `req` (byte for byte) and is still fresh
        return (req is not None and self._app_reply is not None and req == self._app_req
                and _ms_since(self.now_ms, self._app_req_ms) < P.REPLY_CACHE_MS)

    def _authorize(self, t, seq, f, end, flags, req):
        """The authentication gate of a state-changing request: 1 = go on, 0 = NAKed."""
        a = self.auth
        if t == P.T_PROVISION:
            if not self.wired or a is None:
                self.provision_refused += 1
                self.auth_refused[P.R_AUTH] += 1
                return self._refuse(t, seq, P.R_AUTH)
            if not a.has_key():
                return 1      # first key: open on the wired link (physical access, see security.md)
        elif a is None:
            return 1          # unsecured link (no Authenticator): protocol v1 behaviour
        if flags & P.F_AUTH:
            r = a.verify(bytes(f[0:end + P.CTR_LEN]), struct.unpack_from("<I", f, end)[0],
                         bytes(f[end + P.CTR_LEN:end + P.AUTH_LEN]), self.now_ms)
        else:
            r = a.refuse_unsigned(self.now_ms)
        if r == A.A_OK:
            return 1
        if r == A.A_DUP:
            if self._cached(req):
                return 1          # the frame last accepted, resent: _app answers from the cache
            r = A.A_REPLAY
        if r == A.A_LOCKED:
            reason = P.R_LOCKED
        elif r == A.A_REPLAY:
            reason = P.R_REPLAY
        elif r == A.A_NO_KEY:
            reason = P.R_NO_KEY
        elif r == A.A_STORE:
            reason = params.R_INCONSISTENT
        else:
            reason = P.R_AUTH
        self.auth_failures += 1
        self.auth_refused[reason] += 1
        return self._refuse(t, seq, reason)

    # ------------------------------------------------------------------ pilot channel
    def _pilot_new(self, seq):
        # Duplicates (a BUTTON resent because its ACK was lost) and stale resends must not queue
        # a second press: accept only a seq newer than the last accepted one while that one is
        # recent; after DEDUP_WINDOW_MS of silence, or after a (re)connect, accept any.
        if self._pilot_seq >= 0 and _ms_since(self.now_ms, self._pilot_seq_ms) < P.DEDUP_WINDOW_MS:
            d = (seq - self._pilot_seq) & 0xFF
            if d == 0 or d > 127:
                return 0
        self._pilot_seq = seq
        self._pilot_seq_ms = self.now_ms
        return 1

    def _pilot(self, t, seq, f, b0, b1):
        blen = b1 - b0
        if self._bg_timeouts != self.pilot_timeouts:
            # the tick's watchdog fired since the last pilot frame and released every button
            self._bg_timeouts = self.pilot_timeouts
            self._bg_held = 0
        if t == P.T_BUTTON:
            if blen != P.BUTTON_LEN:
                self.length_errors += 1
                return
            button = f[b0]
            action = f[b0 + 1]
            if button == P.BTN_FORWARD:
                bit = P.HELD_FWD
                ev = P.EV_FWD_PRESS if action == P.ACT_PRESS else P.EV_FWD_RELEASE
            elif button == P.BTN_BACKWARD:
                bit = P.HELD_BACK
                ev = P.EV_BACK_PRESS if action == P.ACT_PRESS else P.EV_BACK_RELEASE
            else:
                self.bad_button += 1
                return
            if action != P.ACT_PRESS and action != P.ACT_RELEASE:
                self.bad_button += 1
                return
            if not self._pilot_new(seq):
                self.pilot_dups += 1
                self.pilot_age_ms = 0
                self.send(P.T_PILOT_ACK, bytes((t, seq)))
                return
            self.pilot_age_ms = 0
            if action == P.ACT_PRESS:
                self._push(ev)
                self._bg_held |= bit
            elif self._bg_held & bit:  # not already released by a heartbeat level
                self._push(ev)
                self._bg_held &= ~bit
            self.send(P.T_PILOT_ACK, bytes((t, seq)))
        elif t == P.T_HEARTBEAT:
            if blen != P.HEARTBEAT_LEN:
                self.length_errors += 1
                return
            if not self._pilot_new(seq):
                self.pilot_dups += 1
                return
            self.pilot_age_ms = 0
            held = f[b0]
            self.crutch_battery = f[b0 + 1]
            # A release whose frame was lost shows up as a held bit gone: release it.  A press
            # is never inferred from a level - motion needs an explicit BUTTON press.
            gone = self._bg_held & ~held
            if gone & P.HELD_FWD:
                self._push(P.EV_FWD_RELEASE)
            if gone & P.HELD_BACK:
                self._push(P.EV_BACK_RELEASE)
            self._bg_held &= held
        else:
            self.unknown_types += 1

    # ------------------------------------------------------------------ app channel
    def _app(self, t, seq, body, req):
        # req: the whole frame of a state-changing request (cached with its reply), else None:
        # reads are answered fresh every time, so a reply is never older than its request
        if self._cached(req):
            self.app_dups += 1  # the app resent a request whose reply it missed
            self._write(self._app_reply)
            return
        self._last_wire = None
        try:
            if t == P.T_GET_INFO:
                self._get_info(t, seq, body)
            elif t == P.T_GET_PARAMS:
                self._get_params(t, seq, body)
            elif t == P.T_SET_PARAMS:
                self._set_params(t, seq, body)
            elif t == P.T_GET_STATUS:
                self._get_status(t, seq, body)
            elif t == P.T_SET_TELEMETRY:
                self._set_telemetry(t, seq, body)
            elif t == P.T_GET_AUTH:
                self._get_auth(t, seq, body)
            elif t == P.T_PROVISION:
                self._provision(t, seq, body)
            else:
                self.unknown_types += 1
                self._nak(t, seq, ((P.PID_FRAME, params.R_UNKNOWN),))
        except Exception:  # a handler bug must not stop the link (background context)
            self.handler_errors += 1
            self._nak(t, seq, ((P.PID_FRAME, params.R_INCONSISTENT),))
        if req is not None:
            self._app_req = req
            self._app_reply = self._last_wire
            self._app_req_ms = self.now_ms

    def _bad_length(self, t, seq):
        self.length_errors += 1
        self._nak(t, seq, ((P.PID_FRAME, params.R_BAD_LENGTH),))

    def _get_info(self, t, seq, body):
        if len(body) != 0:
            return self._bad_length(t, seq)
        self._reply(P.T_INFO, struct.pack(P.INFO_FMT, P.VERSION, params.N_PARAMS,
                                          params.TABLE_ID, params.FORMAT_VERSION,
                                          sdlog.SCHEMA_VERSION, sdlog.RECORD_SIZE, P.MAX_BODY,
                                          P.TAG_LEN))

    def _get_params(self, t, seq, body):
        if len(body) != 2:
            return self._bad_length(t, seq)
        first = body[0]
        count = body[1]
        if first >= params.N_PARAMS:
            return self._nak(t, seq, ((first, params.R_UNKNOWN),))
        if count == 0 or count > P.MAX_GET_COUNT:
            count = P.MAX_GET_COUNT
        if first + count > params.N_PARAMS:
            count = params.N_PARAMS - first
        pseq, values = self.handler.on_get_params()
        self._reply(P.T_PARAMS, P.params_body(first, pseq,
                                              [values[i] for i in range(first, first + count)]))

    def _set_params(self, t, seq, body):
        parsed = P.parse_set_params(body)
        if parsed is None or len(parsed[1]) > P.MAX_SET_PAIRS:
            self._staged = None
            return self._bad_length(t, seq)
        flags, pairs = parsed
        if len(P.ack_body(t, seq, P.applied_ack_extra(0, 0, pairs))) > P.MAX_BODY:
            # the applied ACK echoes this frame's pairs: refuse, before anything is staged or
            # applied, a frame whose success answer could not be sent (a NAK always means
            # "nothing applied", s.4.6); MAX_SET_PAIRS keeps every conforming frame below this
            self._staged = None
            return self._bad_length(t, seq)
        if flags & ~(P.SP_FIRST | P.SP_MORE):
            self._staged = None
            return self._nak(t, seq, ((P.PID_FRAME, params.R_BAD_VERSION),))
        if flags & P.SP_FIRST:
            self._staged = []
        elif self._staged is None or _ms_since(self.now_ms, self._staged_ms) > P.SET_STAGE_TIMEOUT_MS:
            self._staged = None  # a continuation without its first chunk, or too late
            return self._nak(t, seq, ((P.PID_FRAME, params.R_INCONSISTENT),))
        self._staged.extend(pairs)
        self._staged_ms = self.now_ms
        if len(self._staged) > P.MAX_STAGED_PAIRS:
            self._staged = None
            return self._bad_length(t, seq)
        if flags & P.SP_MORE:
            return self._ack(t, seq, bytes((P.ACK_STAGED, len(self._staged))))
        allp = self._staged
        self._staged = None
        # protocol-level checks first: the handler only ever sees known, distinct pids
        errs = []
        seen = bytearray(params.N_PARAMS)
        for pid, _v in allp:
            if pid >= params.N_PARAMS:
                errs.append((pid, params.R_UNKNOWN))
            elif seen[pid]:
                errs.append((pid, params.R_INCONSISTENT))
            else:
                seen[pid] = 1
        if not errs:
            errs = self.handler.on_set_params(allp)
        if errs:
            return self._nak(t, seq, errs)
        pseq, values = self.handler.on_get_params()
        echo = [(pid, values[pid]) for pid, _v in pairs]
        self._ack(t, seq, P.applied_ack_extra(pseq, P.table_crc(values), echo))

    def _get_status(self, t, seq, body):
        if len(body) != 0:
            return self._bad_length(t, seq)
        self._reply(P.T_STATUS, P.pack_status(self.handler.on_get_status()))

    def _set_telemetry(self, t, seq, body):
        if len(body) != 2:
            return self._bad_length(t, seq)
        period = body[0] | (body[1] << 8)
        if period and period < P.TELEMETRY_MIN_PERIOD_MS:
            period = P.TELEMETRY_MIN_PERIOD_MS
        self.telemetry_period_ms = period
        self._telem_ms = self.now_ms
        self._ack(t, seq, struct.pack("<H", period))

    def _get_auth(self, t, seq, body):
        if len(body) != 0:
            return self._bad_length(t, seq)
        a = self.auth
        fl = P.AI_WIRED if self.wired else 0
        kid = 0
        ctr = 0
        left = 0
        fails = 0
        if a is not None:
            fl |= P.AI_ENFORCED
            if a.has_key():
                fl |= P.AI_KEY
                kid = a.key_id
                ctr = a.counter
            left = a.lockout_left_ms(self.now_ms)
            fails = a.failures if a.failures < 65535 else 65535
        self._reply(P.T_AUTH_INFO, struct.pack(P.AUTH_INFO_FMT, fl, kid, ctr, left, fails))

    def _provision(self, t, seq, body):
        # reached only on the wired link, with no key yet or signed by the current key
        if len(body) != 1 + A.KEY_LEN or body[0] != A.KEY_LEN:
            return self._bad_length(t, seq)
        try:
            self.auth.provision(body[1:])
        except (OSError, ValueError):
            return self._nak(t, seq, ((P.PID_FRAME, params.R_INCONSISTENT),))
        self.provisions += 1
        self._ack(t, seq, struct.pack("<I", self.auth.key_id))

    def _reply(self, msg_type, body):
        self._last_wire = self.send(msg_type, body)

    def _ack(self, t, seq, extra):
        self._last_wire = self.send(P.T_ACK, P.ack_body(t, seq, extra))

    def _nak(self, t, seq, errs):
        self._last_wire = self.send(P.T_NAK, P.nak_body(t, seq, errs))

    # ------------------------------------------------------------------ transmit
    def _write(self, wire, uart=None):
        if uart is None:
            uart = self.uart
        n = uart.write(wire)
        if n is None or n < len(wire):
            self.tx_short += 1
        self.tx_frames += 1

    def send(self, msg_type, body=b"", flags=0, counter=0, tag=None):
        """Background: frame and write one message on its type's channel.  Returns the wire
        bytes written."""
        ch = P.channel_of(msg_type)
        seq = self._tx_seq[ch]
        self._tx_seq[ch] = (seq + 1) & 0xFF
        wire = P.encode_frame(msg_type, seq, body, flags, counter, tag)
        self._write(wire, self.pilot_uart if ch == P.CH_PILOT else None)
        return wire

    def telemetry_due(self):
        p = self.telemetry_period_ms
        return p != 0 and _ms_since(self.now_ms, self._telem_ms) >= p

    def send_telemetry(self, rec):
        """Background: one TELEMETRY frame = log schema version + one log record (the SD record
        layout, firmware/drivers/sdlog.py)."""
        self._telem_ms = self.now_ms
        buf = self._telem_buf
        buf[0] = sdlog.SCHEMA_VERSION
        sdlog.pack_record(buf, 1, rec)
        return self.send(P.T_TELEMETRY, buf)
