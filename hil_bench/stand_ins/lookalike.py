# `machine` and `pyb` look-alikes for firmware/main.py -> board.build() -> bring-up on a board
# whose port has no such buses (the MicroPython qemu port: hil_bench/mcu), wired to the same
# chip stubs the bench and `make alloc-check` use (hil_bench/stand_ins/stub_hw.py, chips/).
#
#   board = install(ms_limit)   # sys.modules["machine"] / ["pyb"] = the look-alikes
#   import firmware.main        # runs main(): build, load params, start, timer, background loop
#
# What the look-alikes do, by pin and bus number of firmware/pinmap.py: SPI(1) carries the four
# encoder stubs and the MPU-9250 stub on their chip selects, SPI(2) the two clutch steppers,
# pyb.CAN(1) the two CiA 402 drive stubs, UART(6) the BLE module (the crutch sends its
# heartbeat), UART(3) the wired link, I2C(1) a smart battery, pyb.SDCard() a RAM card.
# Time: main.py's background loop polls the wired UART once per pass; each poll is one
# millisecond of board time here: device time, then the 1 kHz timer "interrupt" (the tick, run
# with the heap locked, as MicroPython runs a hard IRQ callback), then the plant.  After
# ms_limit milliseconds the poll raises BootDone, which ends main() (its finally: deinit).
# (One tick runs unlocked: the one with the first CAN frame, see millisecond().)
# The hips hold still (no plant following the drives): this exercises bring-up, not walking.
import sys

from firmware import pinmap as PM
from hil_bench.stand_ins import stub_hw as SH
from hil_bench.stand_ins.chips.fakebus import FakePin, FakeSPI
from hil_bench.stand_ins.chips.ramdisk import RamBlockDev
from hil_bench.stand_ins.chips.stub_sbs_battery import FakeSmbusBattery

try:
    from micropython import heap_lock, heap_unlock
except ImportError:  # CPython
    def heap_lock():
        return 0

    def heap_unlock():
        return 0

SD_BLOCKS = 256          # parameter slots, key store, log ring (firmware/board.py) fit below
_state = None            # the Board of the current install()


class BootDone(Exception):
    """Raised by the look-alike clock after the requested milliseconds of board time."""


class Board:
    def __init__(self, ms_limit):
        self.stubs = SH.StubBoard(0)
        st = self.stubs
        self.pins = {}
        self.spi = {1: FakeSPI(), 2: FakeSPI()}
        for i in range(4):
            self._cs(PM.ENC_CS[i], 1, st.enc_cs[i], st.enc[i])
        self._cs(PM.IMU_CS, 1, st.imu_cs, st.imu)
        for i in range(2):
            self._cs(PM.KNEE_CS[i], 2, st.stp_cs[i], st.stp[i])
        self.pins[PM.LED] = st.led
        self.wired = WiredUart(self)
        self.uarts = {PM.BLE_UART: st.uart, PM.WIRED_UART: self.wired}
        self.battery = FakeSmbusBattery()
        self.sd = RamBlockDev(SD_BLOCKS)
        self.timer_cb = None
        self.timer = None
        self.ms = 0
        self.ms_limit = ms_limit
        self.ticks = 0
        self.unlocked_ticks = 0
        self.hb_ms = 0
        self.built = []          # what board.build() asked for, in order

    def _cs(self, name, bus, pin, dev):
        self.pins[name] = pin
        self.spi[bus].attach(pin, dev)

    def millisecond(self):
        """One ms of board time: devices, the timer IRQ (the tick, heap locked), the plant."""
        st = self.stubs
        st.step_devices()
        if self.hb_ms == 0:
            st.crutch.send_heartbeat()
        self.hb_ms = (self.hb_ms + 1) % SH.HEARTBEAT_MS
        if self.timer_cb is not None:
            can = st.can
            if can._base is None and can.count:
                # the stub CAN makes its per-length views of the firmware's receive buffer on
                # the first recv() (the real pyb.CAN resizes the memoryview in place): that
                # one tick runs unlocked, for the look-alike's own one-time setup
                self.unlocked_ticks += 1
                self.timer_cb(self.timer)
            else:
                heap_lock()
                try:
                    self.timer_cb(self.timer)
                finally:
                    heap_unlock()
            self.ticks += 1
        st.sync_plant()
        self.ms += 1
        if self.ms >= self.ms_limit:
            raise BootDone()


class WiredUart(SH.FakeUART):
    """The wired provisioning UART: nothing arrives; its poll is the look-alike's clock."""

    def __init__(self, board):
        SH.FakeUART.__init__(self, 64)
        self.board = board

    def any(self):
        self.board.millisecond()
        return 0


# ----------------------------------------------------------------------- machine look-alike
class Pin:
    OUT = 1
    IN = 0

    def __new__(cls, name, mode=None, value=None):
        b = _state
        p = b.pins.get(name)
        if p is None:
            p = FakePin(1)
            b.pins[name] = p
        if value is not None:
            p.value(value)
        b.built.append("Pin(%s)" % name)
        return p


def SPI(n, baudrate=0, polarity=0, phase=0, **kw):
    _state.built.append("SPI(%d)" % n)
    return _state.spi[n]


def UART(n, baudrate=9600, **kw):
    _state.built.append("UART(%d)" % n)
    return _state.uarts[n]


def I2C(n, freq=100000, **kw):
    _state.built.append("I2C(%d)" % n)
    return _state.battery


def PWM(pin, **kw):
    _state.built.append("PWM")
    return _state.stubs.buzzer


class _Machine:
    """What `import machine` gives the firmware while installed."""
    Pin = Pin
    SPI = staticmethod(SPI)
    UART = staticmethod(UART)
    I2C = staticmethod(I2C)
    PWM = staticmethod(PWM)


# --------------------------------------------------------------------------- pyb look-alike
class _Can:
    NORMAL = 0
    MASK16 = 0

    def __new__(cls, n, mode=0, baudrate=0, **kw):
        _state.built.append("CAN(%d)" % n)
        return _CanPort(_state.stubs.can)


class _CanPort:
    """pyb.CAN over the stub bus: setfilter() accepted, the rest passed through."""

    def __init__(self, can):
        self.can = can
        self.send = can.send
        self.recv = can.recv
        self.any = can.any
        self.state = can.state

    def setfilter(self, *args):
        return None

    def _make_views(self, mv):   # CanMaster's receive buffer views (stub side)
        self.can._make_views(mv)


class _Timer:
    def __init__(self, n, freq=0):
        self.n = n
        _state.timer = self
        _state.built.append("Timer(%d, %d Hz)" % (n, freq))

    def callback(self, fn):
        _state.timer_cb = fn

    def deinit(self):
        _state.timer_cb = None


def _sdcard():
    _state.built.append("SDCard")
    return _state.sd


class _Pyb:
    CAN = _Can
    Timer = _Timer
    SDCard = staticmethod(_sdcard)


def install(ms_limit):
    """Put the look-alikes in sys.modules and return the Board that drives them."""
    global _state
    _state = Board(ms_limit)
    sys.modules["machine"] = _Machine
    sys.modules["pyb"] = _Pyb
    return _state
