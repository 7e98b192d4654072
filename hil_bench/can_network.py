"""In-process CAN hub for the bench, with a bridge to python-can and .asc/.blf recording.

``CanNetwork`` is the network object ``hil_bench.buses.CanAdapter`` expects: it implements
``transmit(id, data, sender)`` and calls ``deliver(id, data)`` on every other endpoint.  It is
deterministic: frames sent while another frame is being delivered (a drive answering SYNC with
its TPDOs) are queued and delivered in FIFO order after it, never recursively, so a run is the
same every time.  Time is whatever the scheduler puts in ``time_s`` (virtual by default); it
only stamps recorded frames.

* ``network.adapter()`` - a CanAdapter (the firmware's pyb.CAN) attached to the hub.
* ``network.attach(twin)`` - any object with ``deliver(id, data)`` (e.g. the CiA 402 drive twin).
* ``network.record(path)`` - record every frame with ``can.Logger`` (``.asc``, ``.blf``, ...).
* ``network.bridge(interface="virtual", channel="phoenix")`` - mirror the hub onto a python-can
  bus (any interface python-can knows, by name) and inject frames from it with ``pump()``, so
  external tools (``python -m can.viewer``, cantools monitor, a real adapter) see the bench.
* Fault knobs: ``set_bus_fault(True)`` (the whole bus is dead: every adapter goes bus-off and
  frames are lost), ``set_bus_off(adapter, True)`` (one controller off the bus).
"""
from collections import deque

from hil_bench.buses import CanAdapter


class CanNetwork:
    def __init__(self, name="hip_can"):
        self.name = name
        self.endpoints = []
        self.listeners = []      # callables (time_s, can_id, data, sender) - recorders, bridges
        self.time_s = 0.0
        self.bus_fault = False
        self.frames = 0
        self.dropped = 0
        self._queue = deque()
        self._busy = False

    # ------------------------------------------------------------------ topology
    def attach(self, endpoint):
        self.endpoints.append(endpoint)
        return endpoint

    def adapter(self, rx_depth=64):
        """A pyb.CAN-style controller for the firmware, attached to this hub."""
        return self.attach(CanAdapter(self, rx_depth))

    # ------------------------------------------------------------------ traffic
    def transmit(self, can_id, data, sender=None):
        if self.bus_fault:
            self.dropped += 1
            return
        queue = self._queue
        queue.append((can_id, bytes(data), sender))
        if self._busy:
            return
        self._busy = True
        try:
            while queue:
                cid, d, src = queue.popleft()
                self.frames += 1
                for fn in self.listeners:
                    fn(self.time_s, cid, d, src)
                for ep in self.endpoints:
                    # a bus-off controller neither sends nor receives
                    if ep is not src and not getattr(ep, "bus_off", False):
                        ep.deliver(cid, d)
        finally:
            self._busy = False

    def advance(self, dt_s):
        self.time_s += dt_s

    # ------------------------------------------------------------------ knobs
    def set_bus_fault(self, on):
        """Dead bus (e.g. CAN_H shorted): no frame gets through and every controller attached
        through an adapter reports bus-off until the fault is removed."""
        self.bus_fault = bool(on)
        for ep in self.endpoints:
            if isinstance(ep, CanAdapter):
                ep.bus_off = self.bus_fault

    @staticmethod
    def set_bus_off(adapter, on):
        adapter.bus_off = bool(on)

    # ------------------------------------------------------------------ tools
    def record(self, path):
        """Record all frames to `path` (format from the suffix, via can.Logger)."""
        rec = CanRecorder(self, path)
        self.listeners.append(rec)
        return rec

    def bridge(self, interface="virtual", channel="phoenix", **kwargs):
        return PythonCanBridge(self, interface, channel, **kwargs)


class CanRecorder:
    """A hub listener writing every frame with can.Logger; timestamps = the hub's time_s.

    Frames are kept as (t, id, data) and handed to can.Logger by drain() (the bench drains a
    few per tick, outside the firmware's tick), at FLUSH_EVERY if nobody drains, and at close:
    python-can still writes every line, so the file is exactly what it writes frame by frame,
    while the CAN send path inside the tick only appends a tuple (issue 7: ~7 frames per
    tick)."""

    FLUSH_EVERY = 4096

    def __init__(self, network, path):
        import can

        self._can = can
        self.network = network
        self.path = str(path)
        self.logger = can.Logger(self.path)
        self.count = 0
        self._pending = []
        self._asc_line = None

    def __call__(self, t, can_id, data, sender):
        self._pending.append((t, can_id, data))
        self.count += 1
        if len(self._pending) >= self.FLUSH_EVERY:
            self.flush()

    def flush(self):
        """Write the buffered frames now."""
        self.drain(len(self._pending))

    def drain(self, max_frames):
        """Write up to max_frames of the oldest buffered frames.  The bench calls this once per
        tick outside the firmware's tick, so the file is written a few frames at a time and no
        single tick carries a 4096-frame batch (a 16 ms stall, issue 7 real-time jitter)."""
        pending = self._pending
        n = min(max_frames, len(pending))
        if n <= 0:
            return 0
        i = 0
        asc = self._asc_writer()
        if asc is not None:
            # python-can's ASCWriter line for a classic 11-bit data frame, written out: the
            # Message object, the channel regex and two str.format calls per frame were ~13 %
            # of a bench run (issue 13).  tests/host/test_can_recorder.py checks the file is
            # the one python-can writes frame by frame.
            started, line = asc.started, self._asc_line
            asc.file.write("".join([line % (t - started if t >= started else t, can_id,
                                            len(data), data.hex(" ").upper())
                                    for t, can_id, data in pending[:n]]))
            i = n
        message, channel = self._can.Message, self.network.name
        write = self.logger.on_message_received
        while i < n:
            t, can_id, data = pending[i]
            write(message(timestamp=t, arbitration_id=can_id, is_extended_id=False, data=data,
                          dlc=len(data), channel=channel))
            i += 1
        del pending[:n]
        return n

    def _asc_writer(self):
        """The logger when the fast path of drain() writes what it would (an .asc file whose
        header is out: python-can writes that with the first frame), else None."""
        w = self.logger
        if type(w) is not self._can.ASCWriter or not w.header_written:
            return None
        if self._asc_line is None:
            ch = self._can.util.channel2int(self.network.name)
            ch = w.channel if ch is None else ch + 1
            # ASCWriter: FORMAT_EVENT "{timestamp: 9.6f} {message}\n" around FORMAT_MESSAGE
            # "{channel}  {id:<15} {dir:<4} {dtype} {data}", id "%X", dir "Rx", dtype "d %x"
            self._asc_line = "%% 9.6f %s  %%-15X Rx   d %%x %%s\n" % ch
        return w

    def close(self):
        if self in self.network.listeners:
            self.network.listeners.remove(self)
        self.flush()
        self.logger.stop()


class PythonCanBridge:
    """Mirror the hub onto a python-can bus and inject what other bus users send.

    interface: any python-can interface name ('virtual' by default, 'socketcan', 'pcan', ...).
    Frames coming from the python-can side enter the hub in ``pump()`` (call it once per tick
    from the scheduler) so the bench stays single-threaded and deterministic for its own
    traffic.
    """

    def __init__(self, network, interface="virtual", channel="phoenix", **kwargs):
        import can

        self._can = can
        self.network = network
        self.bus = can.Bus(interface=interface, channel=channel, **kwargs)
        self.sent = 0
        self.received = 0
        network.listeners.append(self._out)

    def _out(self, t, can_id, data, sender):
        if sender is self:
            return
        self.bus.send(self._can.Message(arbitration_id=can_id, is_extended_id=False, data=data,
                                        dlc=len(data)))
        self.sent += 1

    def pump(self, max_frames=64):
        n = 0
        while n < max_frames:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                break
            if not msg.is_error_frame and not msg.is_remote_frame:
                self.received += 1
                self.network.transmit(msg.arbitration_id, bytes(msg.data), self)
            n += 1
        return n

    def close(self):
        if self._out in self.network.listeners:
            self.network.listeners.remove(self._out)
        self.bus.shutdown()
