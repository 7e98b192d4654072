"""machine.Pin / machine.SPI / machine.UART / pyb.CAN look-alikes that route bytes to device twins.

The firmware drivers are constructed with these objects exactly as they would be with the
`machine` objects of a board.  Only the calls DESIGN.md allows are provided:
``SPI.write_readinto``, ``SPI.write``, ``SPI.readinto``, ``Pin.value``, ``UART.read/readinto/
write/any`` and a ``pyb.CAN``-style ``send/recv/any``.

Device twins plug in behind them:

* SPI devices implement ``on_select()``, ``exchange(data: bytes) -> bytes`` (full duplex, called
  once per bus call while the chip select is low) and ``on_deselect()``.  A bus call with no chip
  selected reads back 0xFF (pulled-up MISO); with more than one selected it is a wiring fault and
  counted in ``SPI.contention``.
* A UART is one end of a pair of byte FIFOs; the twin holds the other end (``UARTPair``).
* CAN frames go through a ``CanAdapter`` that a CAN network object (python-can bus or an
  in-process hub) feeds; see ``hil_bench/links.py``.

Twin time: every object has a ``clock`` (a scheduler.TwinClock, set by the bench).  Time spent
inside a bus call that reaches twin code is added to it, so the scheduler can subtract it from
the firmware's tick time.  A bus call made while the clock already runs (a chip-select edge
inside an SPI call, frames delivered inside a CAN send) is not timed again.  Only the calls that
run twin code are timed: SPI transfers, chip-select edges, CAN sends (and I2C transfers).  The
look-alikes' own FIFO and mailbox bookkeeping (UART any/read/readinto/write, CAN any/recv/state,
like Pin levels) stands for the board's peripheral driver, costs less than timing it would, and
counts as the firmware's time (issue 13: 15 of the 28 timed calls per tick were these).
"""

from collections import deque


class _Untimed:
    """The default ``clock``: times nothing (``depth`` stays >= 1, so no wrapper starts a timer;
    ``with`` works too)."""

    depth = 1
    ns = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


_NO_CLOCK = _Untimed()


def _peripheral(fn):
    """A bus call is the simulated peripheral's time, not the firmware's: add its duration to the
    object's `clock` (nested calls count once).  The accounting is written out here instead of
    `with self.clock:` because it runs tens of times per tick and a context manager costs more
    than most of the calls it wraps (issue 7)."""
    def call(self, *args, **kwargs):
        clock = self.clock
        if clock.depth:
            return fn(self, *args, **kwargs)
        clock.depth = 1
        now = clock.now      # the scheduler's firmware clock: one clock for both (issue 12)
        t0 = now()
        try:
            return fn(self, *args, **kwargs)
        finally:
            clock.ns += now() - t0
            clock.depth = 0
    call.__name__ = fn.__name__
    call.__doc__ = fn.__doc__
    return call


class Pin:
    """machine.Pin look-alike.  Listeners get (pin, old, new) on every level change; they are
    twin code (chip-select edges) and run on the pin's `clock`.  Reading or writing the level
    itself is the look-alike's own trivial cost and is not timed."""

    IN = 0
    OUT = 1

    def __init__(self, name="", mode=OUT, value=1):
        self.name = name
        self.mode = mode
        self._v = 1 if value else 0
        self.listeners = []
        self.clock = _NO_CLOCK

    def value(self, v=None):
        if v is None:
            return self._v
        v = 1 if v else 0
        if v == self._v:
            return None
        old, self._v = self._v, v
        if self.listeners:
            self._edge(old, v)
        return None

    @_peripheral
    def _edge(self, old, new):
        for fn in self.listeners:
            fn(self, old, new)

    def on(self):
        self.value(1)

    def off(self):
        self.value(0)

    def __call__(self, v=None):
        return self.value(v)


class SPI:
    """machine.SPI look-alike shared by several chips, each behind its own chip-select Pin."""

    def __init__(self, bus_id=1, baudrate=1_000_000, polarity=0, phase=1):
        self.bus_id = bus_id
        self.baudrate = baudrate
        self.polarity = polarity
        self.phase = phase
        self.devices = []  # (cs_pin, device)
        self._low = []     # the (cs_pin, device) entries whose chip select is low now
        self.contention = 0
        self.transactions = 0
        self.recorders = []  # callables (cs_name, mosi_bytes, miso_bytes) e.g. a VCD writer
        self.clock = _NO_CLOCK  # a scheduler.TwinClock: time inside twins is not firmware time

    def attach(self, cs, device):
        """Wire `device` behind chip-select `cs` (active low).

        The edge listener runs on the pin's clock (twin code: not firmware time); a pin without
        one gets the bus's clock here, so set the bus's clock first (the bench does)."""
        entry = (cs, device)
        self.devices.append(entry)
        if cs.clock is _NO_CLOCK:
            cs.clock = self.clock
        low = self._low
        if cs.value() == 0:
            low.append(entry)

        def edge(pin, old, new):
            # `_low` follows the edges, so a transfer finds the selected chip without polling
            # every chip-select pin
            if new == 0:
                low.append(entry)
                device.on_select()
            else:
                low.remove(entry)
                device.on_deselect()

        cs.listeners.append(edge)
        return device

    @_peripheral
    def write_readinto(self, wbuf, rbuf):
        n = len(wbuf)
        mosi = bytes(wbuf)
        low = self._low
        if len(low) == 1:
            sel = low[0]
            out = sel[1].exchange(mosi)
            if len(out) != n:
                raise RuntimeError("twin returned %d bytes for a %d-byte transfer" % (len(out), n))
        else:
            if low:
                self.contention += 1    # more than one chip selected: a wiring fault
            sel = None
            out = b"\xff" * n          # nobody drives MISO: pulled up
        rbuf[:n] = out
        self.transactions += 1
        if self.recorders:
            out = bytes(out)
            for rec in self.recorders:
                rec(sel[0].name if sel else "", mosi, out)

    def write(self, buf):
        scratch = bytearray(len(buf))
        self.write_readinto(buf, scratch)

    def readinto(self, buf, write=0x00):
        self.write_readinto(bytes([write]) * len(buf), buf)

    def read(self, n, write=0x00):
        buf = bytearray(n)
        self.readinto(buf, write)
        return bytes(buf)


class UART:
    """One end of a byte pipe (machine.UART look-alike).  `peer` is the other end."""

    def __init__(self, name=""):
        self.name = name
        self.rx = deque()  # bytes waiting to be read by the owner of this end
        self.peer = None
        self.connected = True
        self.tx_bytes = 0
        self.rx_bytes = 0
        self.clock = _NO_CLOCK

    def any(self):
        return len(self.rx)

    def read(self, n=-1):
        if not self.rx:
            return None
        if n is None or n < 0:
            n = len(self.rx)
        n = min(n, len(self.rx))
        out = bytes(self.rx.popleft() for _ in range(n))
        self.rx_bytes += n
        return out

    def readinto(self, buf, nbytes=None):
        n = len(buf) if nbytes is None else min(nbytes, len(buf))
        n = min(n, len(self.rx))
        if n == 0:
            return None
        for i in range(n):
            buf[i] = self.rx.popleft()
        self.rx_bytes += n
        return n

    def write(self, buf):
        data = bytes(buf)
        self.tx_bytes += len(data)
        if self.peer is not None and self.connected:
            self.peer._deliver(data)
        return len(data)

    def _deliver(self, data):
        self.rx.extend(data)


def UARTPair(name_a="mcu", name_b="module"):
    """Two connected UART ends: (firmware side, twin side)."""
    a, b = UART(name_a), UART(name_b)
    a.peer, b.peer = b, a
    return a, b


class CanAdapter:
    """pyb.CAN-style controller seen by the firmware.

    ``send(data, id)`` hands a frame to the network (``self.network.transmit(id, data, self)``);
    the network calls ``deliver(id, data)`` for frames seen on the bus.  ``recv(fifo, list)``
    fills a caller-provided list ``[id, rtr, fmi, memoryview(buf)]`` like pyb.CAN so the
    firmware can receive without allocating.  ``state()`` mimics pyb.CAN's error states.
    """

    ERROR_ACTIVE = 1
    BUS_OFF = 4

    def __init__(self, network=None, rx_depth=64):
        self.network = network
        self.rxq = deque()
        self.rx_depth = rx_depth
        self.overruns = 0
        self.bus_off = False
        self.sent = 0
        self.clock = _NO_CLOCK

    @_peripheral
    def send(self, data, id, timeout=0, rtr=False):
        # timed as a whole: the network delivers the frame (and the drives' answers) right here
        if self.bus_off:
            raise OSError(5, "bus off")
        self.sent += 1
        if self.network is not None:
            self.network.transmit(id, bytes(data), self)

    def deliver(self, can_id, data):
        if len(self.rxq) >= self.rx_depth:
            self.overruns += 1
            return
        self.rxq.append((can_id, bytes(data)))

    def any(self, fifo=0):
        return len(self.rxq)

    def recv(self, fifo=0, list=None, timeout=0):
        if not self.rxq:
            raise OSError(110, "timeout")
        can_id, data = self.rxq.popleft()
        if list is None:
            return (can_id, False, 0, data)
        list[0] = can_id
        list[1] = False
        list[2] = 0
        # pyb.CAN resizes the memoryview to the frame length; write into the whole underlying
        # buffer (an earlier short frame may have left a shortened view in the list)
        mv = list[3]
        base = mv.obj if isinstance(mv, memoryview) else mv
        n = len(data)
        base[:n] = data
        list[3] = memoryview(base)[:n]
        return list

    def state(self):
        return self.BUS_OFF if self.bus_off else self.ERROR_ACTIVE


class I2C:
    """machine.I2C look-alike (controller side) for SMBus-style devices such as the smart battery.

    Devices attach at a 7-bit address and implement ``read_mem(memaddr, n) -> bytes`` (a write of
    the command byte, a repeated start, then an n-byte read: SMBus Read Word / Block Read) and
    ``write_mem(memaddr, data)``.  Either may return None for a NACK.  As on a board, a NACK or
    an absent device raises OSError(ENODEV = 19), a stuck bus OSError(ETIMEDOUT = 110)
    (``stuck = True``)."""

    ENODEV = 19
    ETIMEDOUT = 110

    def __init__(self, bus_id=1, freq=100_000):
        self.bus_id = bus_id
        self.freq = freq
        self.devices = {}
        self.stuck = False
        self.transactions = 0
        self.nacks = 0
        self.clock = _NO_CLOCK

    def attach(self, addr, device):
        self.devices[addr & 0x7F] = device
        return device

    def scan(self):
        return sorted(self.devices)

    def _dev(self, addr):
        self.transactions += 1
        if self.stuck:
            raise OSError(self.ETIMEDOUT, "I2C bus stuck")
        dev = self.devices.get(addr & 0x7F)
        if dev is None:
            self.nacks += 1
            raise OSError(self.ENODEV, "no ACK from 0x%02x" % addr)
        return dev

    def readfrom_mem_into(self, addr, memaddr, buf, addrsize=8):
        dev = self._dev(addr)
        with self.clock:
            data = dev.read_mem(memaddr, len(buf))
        if data is None:
            self.nacks += 1
            raise OSError(self.ENODEV, "NACK from 0x%02x" % addr)
        buf[: len(buf)] = bytes(data)[: len(buf)]

    def readfrom_mem(self, addr, memaddr, nbytes, addrsize=8):
        buf = bytearray(nbytes)
        self.readfrom_mem_into(addr, memaddr, buf)
        return bytes(buf)

    def writeto_mem(self, addr, memaddr, buf, addrsize=8):
        dev = self._dev(addr)
        with self.clock:
            ok = dev.write_mem(memaddr, bytes(buf))
        if ok is None or ok is False:
            self.nacks += 1
            raise OSError(self.ENODEV, "NACK from 0x%02x" % addr)
