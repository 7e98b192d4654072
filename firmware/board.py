# Board wiring for a pyboard-class STM32F405 (PYBv1.1 pin names).  The only firmware module
# that touches `machine`/`pyb`: everything else is constructed from the objects built here.
#
#   SPI1 (X6 SCK, X7 MISO, X8 MOSI), mode 1, 1 MHz: the four AS5048A encoders (CS X1..X4) and
#        the MPU-9250 (CS X5).  AS5048A: CPOL=0, CPHA=1 (docs/drivers/as5048a.md).
#   SPI2 (Y6 SCK, Y7 MISO, Y8 MOSI), mode 3, 2 MHz: the two TMC5130A knee steppers (CS Y3, Y4).
#   CAN1 (Y3/Y4 alt on PYBv1.1 is X9/X10 for CAN1 via the transceiver header), 1 Mbit/s: the
#        two hip drives (CiA 402 nodes 1 and 2).  See docs/drivers/can_drive.md for the bus load.
#   UART4 (X1/X2 alt -> we use UART6 Y1 TX, Y2 RX), 115200 8N1: the BLE-UART module.
#   SD card: the pyboard's own slot (pyb.SDCard, block-device protocol).
#   I2C1 (X9 SCL, X10 SDA), 100 kHz: the smart battery (SBS/SMBus, docs/safety.md).
#   LED: pyb LED 1 through machine.Pin; buzzer: PWM on Y12.
#
# Pin choices are a suggestion for a bench board; the hardware team owns the final map.  This
# file is compiled by mpy-cross in CI but, having no board here, it is not executed by tests.
import machine

try:
    import pyb
except ImportError:  # a port without pyb (RP2, ESP32): CAN needs an external controller there
    pyb = None

from firmware.drivers.as5048a import AS5048A
from firmware.drivers.mpu9250 import MPU9250
from firmware.drivers.stepper import TMC5130
from firmware.drivers.can_drive import CanMaster
from firmware.drivers.sdlog import SdLog
from firmware.drivers.ble import BleLink
from firmware.drivers.feedback import Feedback
from firmware.auth import Authenticator, KeyStore
from firmware.drivers.battery import SmartBattery
from firmware import params as P
from firmware.compat import ticks_us
from firmware.hw import DriverHw

ENC_CS = ("X1", "X2", "X3", "X4")    # hip L, hip R, knee L, knee R
IMU_CS = "X5"
KNEE_CS = ("Y3", "Y4")
DRIVE_NODES = (1, 2)
PARAM_FIRST_BLOCK = 0
LOG_FIRST_BLOCK = 64
SD_RING_BLOCKS = 96     # 48 KiB: two back-to-back card stalls of 250 ms (docs/drivers/sdlog.md)
# The crutch's own BLE-UART module, if the board fits two (docs/protocol.md s.1): its UART id, or
# None for one module shared by crutch and tablet.  With two, pilot frames are accepted only from
# the crutch's module and PILOT_ACKs reach only the crutch (docs/security.md, residual risk R5).
PILOT_UART = None


def _cs(name):
    return machine.Pin(name, machine.Pin.OUT, value=1)


def build():
    """Construct every driver on the board's buses and return (hw, store)."""
    spi1 = machine.SPI(1, baudrate=1000000, polarity=0, phase=1)
    spi2 = machine.SPI(2, baudrate=2000000, polarity=1, phase=1)
    encoders = [AS5048A(spi1, _cs(n)) for n in ENC_CS]
    imu = MPU9250(spi1, _cs(IMU_CS))
    knees = [TMC5130(spi2, _cs(n)) for n in KNEE_CS]
    can = pyb.CAN(1, pyb.CAN.NORMAL, baudrate=1000000)
    can.setfilter(0, pyb.CAN.MASK16, 0, (0, 0, 0, 0))   # accept everything into FIFO 0
    drives = CanMaster(can, DRIVE_NODES)
    sd = pyb.SDCard()
    store = P.ParamStore(sd, PARAM_FIRST_BLOCK)
    log = SdLog(sd, first_block=LOG_FIRST_BLOCK, ring_blocks=SD_RING_BLOCKS)
    led = machine.Pin("LED_RED", machine.Pin.OUT, value=0)
    buzzer = machine.PWM(machine.Pin("Y12"))
    battery = SmartBattery(machine.I2C(1, freq=100000))   # SBS smart battery (seed Sec. 2.5)
    hw = DriverHw(encoders, imu, knees, drives, log, link=None, cue=Feedback(led, buzzer),
                  store=store, ticks_us=ticks_us, battery=battery, deadline_ticks_us=ticks_us)
    # App-channel writes are authenticated (docs/security.md): the key lives in its own A/B
    # record outside the parameter slots; it is provisioned over the wired USB/REPL UART only.
    auth = Authenticator(KeyStore(sd))
    uart = machine.UART(6, 115200)
    pilot_uart = machine.UART(PILOT_UART, 115200) if PILOT_UART is not None else None
    link = BleLink(uart, hw, auth=auth, pilot_uart=pilot_uart)
    hw.link = link
    hw._pop = link.pop_event
    hw._link_tick = link.tick
    wired = BleLink(machine.UART(1, 115200), hw, auth=auth, wired=True)
    return hw, store, wired
