"""BLE-UART module twin (Microchip RN4871-like transparent UART, fact sheet ble_uart.md).

One module on the main board; two peers reach it over the air: the crutch (pilot) and the
tablet app (seed Sections 2.6, 2.7).  The firmware sees only the module's UART (the firmware end
of ``hil_bench.buses.UARTPair()``); this twin holds the other end.

Behaviour modelled (fact sheet section 3 "byte-stream rule" and section 8 checklist):

* air -> UART: every peer write is cut into notifications/writes of 1 .. MTU-3 bytes (random
  sizes) and delivered to the UART after a random latency, in order, merged with whatever else
  is due - message boundaries do not survive;
* UART -> air: bytes the firmware writes are coalesced into notifications of <= MTU-3 bytes and
  reach every connected peer (the module does not parse our frames; peers filter by channel);
* status strings ``%CONNECT,0,<MAC>%`` + ``%STREAM_OPEN%`` on connect and ``%DISCONNECT%`` on
  disconnect are injected into the UART stream (a disconnect drops that peer's undelivered
  bytes: the firmware sees a truncated frame);
* ``$$$`` in the firmware's output puts an RN4871 into command mode: the twin answers ``CMD> ``
  and stops forwarding until ``---\\r`` (counted in ``cmd_mode_entries``);
* knobs: ``latency_ms``, ``drop_prob`` / ``dup_prob`` (whole chunks), ``bit_error_prob`` (per
  byte), ``garbage(n)`` bursts, ``connect()/disconnect()``.

Time is virtual: ``advance(ms)``.  The crutch model sends BUTTON frames on ``press()`` /
``release()``, resends an un-ACKed one every BUTTON_RETRY_MS (same seq) up to BUTTON_RETRIES
times, and a HEARTBEAT every HEARTBEAT_PERIOD_MS while connected (``auto_heartbeat``).  The app
side is a raw byte stream: ``app_write(bytes)`` / ``app_read()`` (the bench exposes it as a pty or
TCP port), with ``app_frames()`` as a decoded convenience.
"""

import random
from collections import deque

from firmware import protocol as P

PILOT = "pilot"
APP = "app"
MACS = {PILOT: "001EC0A1B2C3", APP: "F0D5BF112233"}


class _Crutch:
    """The crutch's BLE module + button firmware."""

    def __init__(self, twin):
        self.twin = twin
        self.seq = 0
        self.held = 0
        self.battery = 90
        self.pending = {}  # seq -> [wire, next_retry_ms, retries_left, button]
        self.acked = []
        self.sent = 0
        self.retransmits = 0
        self.last_hb = 0
        self.deframer = P.Deframer()

    def _next_seq(self):
        s = self.seq
        self.seq = (s + 1) & 0xFF
        return s

    def button(self, button, action):
        bit = P.HELD_FWD if button == P.BTN_FORWARD else P.HELD_BACK
        if action == P.ACT_PRESS:
            self.held |= bit
        else:
            self.held &= ~bit
        # a newer event for the same button supersedes an un-ACKed older one
        for s in [s for s, p in self.pending.items() if p[3] == button]:
            del self.pending[s]
        seq = self._next_seq()
        wire = P.encode_frame(P.T_BUTTON, seq, P.button_body(button, action, self.held))
        self.pending[seq] = [wire, self.twin.now_ms + P.BUTTON_RETRY_MS, P.BUTTON_RETRIES, button]
        self.sent += 1
        self.twin._from_peer(PILOT, wire)
        return seq

    def heartbeat(self):
        self.last_hb = self.twin.now_ms
        self.sent += 1
        wire = P.encode_frame(P.T_HEARTBEAT, self._next_seq(), P.heartbeat_body(self.held, self.battery))
        self.twin._from_peer(PILOT, wire)

    def receive(self, data):
        d = self.deframer
        i = 0
        while i < len(data):
            i = d.feed(data, i, len(data))
            if d.ready == P.READY_FRAME and d.frame[1] == P.T_PILOT_ACK and d.frame[3] == 2:
                seq = d.frame[P.HDR_LEN + 1]
                self.acked.append(seq)
                self.pending.pop(seq, None)

    def step(self, now):
        for seq, p in list(self.pending.items()):
            if now >= p[1]:
                if p[2] <= 0:
                    del self.pending[seq]
                    continue
                p[1] = now + P.BUTTON_RETRY_MS
                p[2] -= 1
                self.retransmits += 1
                self.twin._from_peer(PILOT, p[0])
        if self.twin.auto_heartbeat and now - self.last_hb >= P.HEARTBEAT_PERIOD_MS:
            self.heartbeat()


class BleModuleTwin:
    """uart: the module's end of the firmware's UART.  pilot_uart=None: ONE module shared by the
    crutch and the tablet (seed Section 2.6): both peers' bytes reach `uart` and everything the
    firmware writes reaches both peers - the tablet sees the crutch's PILOT_ACKs, the crutch sees
    replies and telemetry.  pilot_uart given: TWO modules (docs/protocol.md s.1), the crutch
    bonded to one on `pilot_uart`, the tablet to the other on `uart`; each peer reaches and
    hears only its own module's UART.  One object models both so the knobs, the latency draws
    and the crutch model stay the same; `$$$` command mode is modelled on `uart` only."""

    def __init__(self, uart, seed=0, mtu=23, latency_ms=(2, 12), connect=True,
                 auto_heartbeat=True, pilot_uart=None):
        self.uart = uart
        self.pilot_uart = pilot_uart
        self.rng = random.Random(seed)
        self.mtu = mtu
        self.latency_ms = latency_ms
        self.auto_heartbeat = auto_heartbeat
        self.drop_prob = 0.0
        self.dup_prob = 0.0
        self.bit_error_prob = 0.0
        self.now_ms = 0
        self.connected = {PILOT: False, APP: False}
        self._to_mcu = deque()          # (due_ms, peer or None, bytes, module peer)
        self._to_air = deque()          # (due_ms, bytes, module peer) notifications from the MCU
        self._last_mcu_due = 0
        self._last_air_due = 0
        self._app_rx = bytearray()
        self._app_taps = []             # more app-side readers (bytearrays), see app_tap()
        self._app_deframer = P.Deframer()
        self.crutch = _Crutch(self)
        self.cmd_mode = False
        self.cmd_mode_entries = 0
        self._tail = b""                # last bytes from the MCU, to find '$$$' across reads
        self._cmd_buf = b""
        self.chunks_to_mcu = 0
        self.dropped_chunks = 0
        if connect:
            self.connect(PILOT)
            self.connect(APP)

    # --- air side ---------------------------------------------------------------------------
    def _latency(self):
        lo, hi = self.latency_ms
        return self.rng.randint(lo, hi)

    def _queue_to_mcu(self, peer, data, module=None):
        # peer: whose bytes (None: the module's own); module: which module (PILOT or APP) they
        # pass through - only matters with two modules
        due = max(self._last_mcu_due, self.now_ms + self._latency())
        self._last_mcu_due = due
        self._to_mcu.append((due, peer, bytes(data), module or peer or APP))

    def _from_peer(self, peer, data):
        """A peer's GATT write(s): fragmented into 1..MTU-3 byte pieces."""
        if not self.connected[peer]:
            return
        i = 0
        n = self.mtu - 3
        while i < len(data):
            k = self.rng.randint(1, n)
            chunk = bytearray(data[i:i + k])
            i += k
            if self.drop_prob and self.rng.random() < self.drop_prob:
                self.dropped_chunks += 1
                continue
            if self.bit_error_prob:
                for j in range(len(chunk)):
                    if self.rng.random() < self.bit_error_prob:
                        chunk[j] ^= 1 << self.rng.randrange(8)
            self._queue_to_mcu(peer, chunk)
            if self.dup_prob and self.rng.random() < self.dup_prob:
                self._queue_to_mcu(peer, chunk)

    def _status(self, text, peer):
        # the module about `peer` reports it (with one module: the one module, which does not
        # say which peer it means)
        self._queue_to_mcu(None, ("%" + text + "%").encode(), peer)

    def connect(self, peer):
        if self.connected[peer]:
            return
        self.connected[peer] = True
        self._status("CONNECT,0,%s" % MACS[peer], peer)
        self._status("STREAM_OPEN", peer)
        if peer == PILOT:
            self.crutch.last_hb = self.now_ms - P.HEARTBEAT_PERIOD_MS  # heartbeat at once

    def disconnect(self, peer):
        if not self.connected[peer]:
            return
        self.connected[peer] = False
        # bytes of that peer still inside the module are lost mid-frame
        self._to_mcu = deque(c for c in self._to_mcu if c[1] != peer)
        self._status("DISCONNECT", peer)

    def garbage(self, n):
        """A burst of n random bytes toward the firmware (line noise, a confused peer); with two
        modules on the crutch's module's UART (the safety-relevant one)."""
        self._queue_to_mcu(None, bytes(self.rng.randrange(256) for _ in range(n)), PILOT)

    # --- pilot API ----------------------------------------------------------------------------
    def press(self, button):
        return self.crutch.button(button, P.ACT_PRESS)

    def release(self, button):
        return self.crutch.button(button, P.ACT_RELEASE)

    def heartbeat(self):
        self.crutch.heartbeat()

    # --- app API --------------------------------------------------------------------------------
    def app_write(self, data):
        """Bytes the app writes (a str is sent as its Latin-1 bytes: scenario files can write
        `call = "app_write", args = ["%DISCONNECT%"]`, a forged module status string)."""
        if isinstance(data, str):
            data = data.encode("latin-1")
        self._from_peer(APP, data)

    def app_read(self):
        out = bytes(self._app_rx)
        self._app_rx = bytearray()
        return out

    def app_tap(self):
        """Another reader of what reaches the app side: a bytearray that every later byte is
        appended to, besides app_read()'s buffer (the bench's scenario client reads it while a
        host on the pty/TCP port reads app_read(), as two apps would both receive the
        notifications).  The reader empties it; untap with app_untap()."""
        tap = bytearray()
        self._app_taps.append(tap)
        return tap

    def app_untap(self, tap):
        self._app_taps = [t for t in self._app_taps if t is not tap]

    def app_frames(self):
        """Frames received by the app since the last call: [(type, seq, body)] (app channel
        only; the crutch's PILOT_ACKs that the module also broadcasts are skipped)."""
        data = self.app_read()
        d = self._app_deframer
        out = []
        i = 0
        while i < len(data):
            i = d.feed(data, i, len(data))
            if d.ready == P.READY_FRAME and P.channel_of(d.frame[1]) == P.CH_APP:
                out.append((d.frame[1], d.frame[2],
                            bytes(d.frame[P.HDR_LEN:P.HDR_LEN + d.frame[3]])))
        return out

    # --- time -----------------------------------------------------------------------------------
    def advance(self, ms=1):
        for _ in range(ms):
            self.now_ms += 1
            self._step()

    def _step(self):
        now = self.now_ms
        split = self.pilot_uart is not None
        while self._to_mcu and self._to_mcu[0][0] <= now:
            _, _, data, module = self._to_mcu.popleft()
            (self.pilot_uart if split and module == PILOT else self.uart).write(data)
            self.chunks_to_mcu += 1
        self._read_mcu()
        if split:
            self._read_pilot_mcu()
        while self._to_air and self._to_air[0][0] <= now:
            _, data, module = self._to_air.popleft()
            if self.connected[APP] and module != PILOT:
                self._app_rx.extend(data)
                for tap in self._app_taps:
                    tap.extend(data)
            if self.connected[PILOT] and module != APP:
                self.crutch.receive(data)
        if self.connected[PILOT]:
            self.crutch.step(now)

    def _read_mcu(self):
        data = self.uart.read()
        if not data:
            return
        if self.cmd_mode:
            self._cmd_buf += data
            if b"---\r" in self._cmd_buf:
                self.cmd_mode = False
                rest = self._cmd_buf.split(b"---\r", 1)[1]
                self._cmd_buf = b""
                self.uart.write(b"END\r\n")
                data = rest
            else:
                return
        seen = self._tail + data
        k = seen.find(b"$$$")
        if k >= 0:
            self.cmd_mode = True
            self.cmd_mode_entries += 1
            self.uart.write(b"CMD> ")
            data = seen[:k][len(self._tail):] if k > len(self._tail) else b""
            self._cmd_buf = seen[k + 3:]
        self._tail = seen[-2:]
        self._notify(data, APP if self.pilot_uart is not None else None)

    def _read_pilot_mcu(self):
        data = self.pilot_uart.read()
        if data:
            self._notify(data, PILOT)

    def _notify(self, data, module):
        # MCU bytes -> notifications of <= MTU-3 bytes to the peer(s) of `module` (None: both)
        n = self.mtu - 3
        for i in range(0, len(data), n):
            due = max(self._last_air_due, self.now_ms + self._latency())
            self._last_air_due = due
            self._to_air.append((due, data[i:i + n], module))
