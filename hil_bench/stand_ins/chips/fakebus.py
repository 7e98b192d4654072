# Minimal machine.SPI / machine.Pin fakes for firmware tests (CPython and MicroPython).
#
# Shared by every SPI driver's firmware tests.  Allocation-free on the hot path, so drivers can be
# exercised under micropython.heap_lock().
#
#   bus = FakeSPI()
#   cs = FakePin(1)
#   dev = bus.attach(cs, SomeStub())
#   drv = Driver(bus, cs)
#
# Device contract (a "stub"):
#   on_select()                 CS went low (start of a transaction / frame)
#   exchange_into(wbuf, rbuf)   full-duplex transfer while selected; len(rbuf) == len(wbuf)
#                               bytes.  wbuf is None for FakeSPI.readinto() (MOSI = 0x00 bytes),
#                               rbuf is None for FakeSPI.write() (MISO discarded).  Must not
#                               allocate.
#   on_deselect()               CS went high (end of the transaction)
# The bus-level twins in hil_bench/devices use the same select/deselect contract with an
# allocating exchange(data) -> bytes instead; these stubs are their MicroPython-friendly cousins.
#
# FakeSPI supports exactly the calls the firmware may use: write_readinto(wbuf, rbuf),
# write(buf), readinto(buf[, write]) (only write=0x00 is modelled).  With no device selected
# MISO reads 0xFF (pull-up); two devices selected at once counts in .contention and reads 0xFF.


class FakePin:
    """machine.Pin look-alike (output).  Notifies the attached device of CS edges."""

    def __init__(self, value=1):
        self._v = 1 if value else 0
        self._bus = None
        self._dev = None

    def value(self, v=None):
        if v is None:
            return self._v
        v = 1 if v else 0
        if v == self._v:
            return None
        self._v = v
        if self._bus is not None:
            self._bus._edge(self, v)
        return None

    def on(self):
        self.value(1)

    def off(self):
        self.value(0)


class FakeSPI:
    """machine.SPI look-alike that routes transfers to the selected device."""

    def __init__(self):
        self.selected = None
        self._nsel = 0
        self.contention = 0
        self.transfers = 0
        self.bytes = 0

    def attach(self, cs, dev):
        cs._bus = self
        cs._dev = dev
        return dev

    def _edge(self, pin, v):
        dev = pin._dev
        if v == 0:
            self._nsel += 1
            if self._nsel > 1:
                self.contention += 1
            self.selected = dev
            dev.on_select()
        else:
            self._nsel -= 1
            if self.selected is dev:
                self.selected = None
            dev.on_deselect()

    def _route(self, wbuf, rbuf, n):
        self.transfers += 1
        self.bytes += n
        dev = self.selected
        if dev is None or self._nsel > 1:
            if rbuf is not None:
                i = 0
                while i < n:
                    rbuf[i] = 0xFF
                    i += 1
            return
        dev.exchange_into(wbuf, rbuf)

    def write_readinto(self, wbuf, rbuf):
        self._route(wbuf, rbuf, len(wbuf))

    def write(self, buf):
        self._route(buf, None, len(buf))

    def readinto(self, buf, write=0):
        self._route(None, buf, len(buf))


class FakeUart:
    """machine.UART look-alike for link tests: `feed()` queues bytes for the firmware to read,
    `tx` collects what it writes."""

    def __init__(self):
        self.rx = bytearray()
        self.tx = bytearray()

    def any(self):
        return len(self.rx)

    def readinto(self, buf, nbytes=None):
        n = len(buf) if nbytes is None else min(nbytes, len(buf))
        n = min(n, len(self.rx))
        if n == 0:
            return None
        for i in range(n):
            buf[i] = self.rx[i]
        self.rx = self.rx[n:]
        return n

    def write(self, b):
        self.tx.extend(b)
        return len(b)

    def feed(self, b):
        self.rx.extend(b)
