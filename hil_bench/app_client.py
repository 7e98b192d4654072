"""The bench's tablet: host_tools' own Link, run over the BLE twin's app side in virtual time.

Scenario pushes (`push = {...}` steps, `Bench.app_push`) go through exactly the code a user runs
(`host_tools/link.py`: get_info, get_params, set_params; signing by `host_tools/key_cmd.Signer`
with the bench device's key written to a key file), not through a client of the bench's own.

How blocking client code runs inside a virtual-time bench: the client runs in its own thread,
in lock step with the bench thread - exactly one of them runs at any moment, so a run stays
deterministic.  The client's port (`LockstepPort`) looks like a pyserial port.  Its write()
hands the bytes to the twin's app side at once.  Its read() returns buffered bytes if there are
any; otherwise, when the port has a timeout, it hands control back to the bench and sleeps
until the bench's per-tick `pump()` sees bytes from the device or the bench's clock passes the
timeout.  The Link measures its timeouts on the same clock (Link(clock=...)), so a 500 ms reply
timeout is 500 ticks of the bench, whatever the host's speed.

A push's record (`result`) is what the client saw: the device's answer (ACK / NAK with reasons /
timeout), the applied set's param_seq and table CRC, and every request's seq and reply seq.
"""
import os
import shutil
import tempfile
import threading

import serial

from firmware import params as P
from firmware import protocol as PR


class LockstepPort:
    """pyserial look-alike over the twin's app side, for a client thread in lock step with the
    bench (see the module docstring).  Attribute `timeout` (seconds) as in pyserial."""

    def __init__(self, twin, now_ms):
        self.twin = twin
        self.now_ms = now_ms                  # the bench's clock, integer ms
        self.timeout = 0
        self._tap = twin.app_tap()            # what reaches the app side from now on
        self._rx = bytearray()
        self._wait_until = None               # ms; set while the client sleeps in read()
        self._client_go = threading.Event()
        self._bench_go = threading.Event()
        self._thread = None
        self.closed = False
        self.lost = False                     # the client thread vanished (a fork): see pump

    # ---- client thread
    def read(self, size=1):
        if not self._rx and self.timeout and not self.closed:
            self._wait_until = self.now_ms() + max(1, int(round(self.timeout * 1000)))
            self._bench_go.set()              # the bench runs ...
            self._client_go.wait()            # ... until pump() wakes us
            self._client_go.clear()
        if self.closed:
            raise serial.SerialException("the bench stopped")
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def write(self, data):
        if self.closed:
            raise serial.SerialException("the bench stopped")
        self.twin.app_write(bytes(data))
        return len(data)

    def flush(self):
        pass

    def close(self):
        pass                                  # the client's Link closing: nothing to release

    # ---- bench thread
    def pump(self):
        """Once per bench tick: collect the device's bytes; wake a sleeping client when it has
        something to read or its timeout passed, and wait until it sleeps again or ends."""
        if self._tap:
            self._rx += self._tap
            del self._tap[:]
        w = self._wait_until
        if w is not None and (self._rx or self.now_ms() >= w):
            self._wait_until = None
            self._run_client()

    def _run_client(self):
        t = self._thread
        if t is None or not t.is_alive():
            # no client thread in this process: the bench was forked mid-push (the campaign's
            # shared prefixes), and threads do not survive a fork - the push is lost here
            self.lost = True
            return
        self._bench_go.clear()
        self._client_go.set()
        while not self._bench_go.wait(1.0):
            if not t.is_alive():
                self.lost = True
                return

    def start(self, fn):
        """Run fn() in the client thread until it first sleeps in read() or ends."""
        def body():
            try:
                fn()
            finally:
                self._wait_until = None
                self._bench_go.set()
        self._bench_go.clear()
        t = threading.Thread(target=body, name="bench-app-client", daemon=True)
        self._thread = t
        t.start()
        self._bench_go.wait()
        return t

    def stop(self):
        """The bench ends: a sleeping client wakes to a closed port and ends."""
        self.closed = True
        self.twin.app_untap(self._tap)
        if self._wait_until is not None:
            self._wait_until = None
            self._run_client()


class AppClient:
    """Parameter pushes of a bench, one at a time, each through a fresh host_tools Link (as a
    user running `params push` per change would).  `push(settings)` returns the push's record
    at once; it is filled in as the client sees the device's answers."""

    def __init__(self, bench, key, seed):
        import random
        self.bench = bench
        self.rng = random.Random(seed)        # the Links' first seqs: deterministic per seed
        self.queue = []
        self.busy = None                      # the record being pushed
        self.port = None
        self._key = key
        self._key_dir = None
        self.key_path = None

    def _signer(self):
        from host_tools import key_cmd
        if self._key is None:
            return None
        if self.key_path is None:
            self._key_dir = tempfile.mkdtemp(prefix="phoenix-bench-key-")
            self.key_path = os.path.join(self._key_dir, "bench.key")
            key_cmd.write_key(self.key_path, self._key)
        return key_cmd.signer_for(self.key_path)

    def push(self, settings, sign=True):
        pairs = [(P.by_name(n), P.from_value(P.by_name(n), v)) for n, v in settings.items()]
        rec = {"pairs": pairs, "answer": "queued", "sent_at_s": None, "answered_at_s": None,
               "exchanges": []}
        self.queue.append((rec, sign))
        self._next()
        return rec

    def _next(self):
        if self.busy is not None or not self.queue:
            return
        rec, sign = self.queue.pop(0)
        self.busy = rec
        b = self.bench
        if self.port is None:
            self.port = LockstepPort(b.ble_twin, lambda: int(round(b.t * 1000)))
        rec["sent_at_s"] = round(b.t, 3)
        signer = self._signer() if sign else None
        self.port.start(lambda: self._run(rec, signer))

    def _run(self, rec, signer):
        from host_tools import link as L
        from host_tools.errors import UsageError
        b = self.bench
        rec["answer"] = "sending"
        link = L.Link("bench:ble-app", port=self.port, signer=signer,
                      clock=lambda: self.port.now_ms() / 1000.0,
                      first_seq=self.rng.randrange(256), trace=rec["exchanges"])
        try:
            L.get_info(link)
            _seq, base = L.get_params(link)
            values = list(base)
            for pid, v in rec["pairs"]:
                values[pid] = v
            ack = L.set_params(link, values)
            rec["answer"] = "ACK"
            rec["param_seq"] = ack["param_seq"]
            rec["table_crc"] = ack["table_crc"]
            rec["crc_matches_sent"] = ack["table_crc"] == PR.table_crc(values)
        except L.DeviceRefused as e:
            rec["answer"] = "NAK"
            rec["errors"] = [{"pid": P.TABLE[pid][1] if 0 <= pid < P.N_PARAMS else
                              ("frame" if pid == PR.PID_FRAME else pid),
                              "reason": PR.REASON_NAMES[r] if 0 <= r < len(PR.REASON_NAMES)
                              else r} for pid, r in e.errors]
            rec["error"] = str(e)
        except L.LinkTimeout as e:
            rec["answer"] = "timeout"
            rec["error"] = str(e)
        except UsageError as e:
            rec["answer"] = "unfinished" if self.port.closed else "error"
            rec["error"] = str(e)
        rec["answered_at_s"] = round(b.t, 3)
        self.busy = None

    def pump(self, _bench=None):
        """Bench tick listener."""
        if self.port is not None:
            self.port.pump()
            if self.port.lost and self.busy is not None:
                self.busy["answer"] = "unfinished"
                self.busy["error"] = "the bench process was forked during the push"
                self.busy = None
                self.port.lost = False
        if self.busy is None and self.queue:
            self._next()

    def close(self):
        if self.port is not None:
            self.port.stop()
        for rec, _sign in self.queue:
            rec["answer"] = "unfinished"
        self.queue = []
        if self._key_dir is not None:
            shutil.rmtree(self._key_dir, ignore_errors=True)
