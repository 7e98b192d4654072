# Board wiring for a pyboard-class STM32F405 (PYBv1.1 pin names).  The only firmware module
# that touches `machine`/`pyb`: everything else is constructed from the objects built here.
#
#   SPI1 (X6 SCK, X7 MISO, X8 MOSI), mode 1, 1 MHz: the four AS5048A encoders (CS X1..X4) and
#        the MPU-9250 (CS X5).  AS5048A: CPOL=0, CPHA=1 (docs/drivers/as5048a.md).
#   SPI2 (Y6 SCK, Y7 MISO, Y8 MOSI), mode 3, 2 MHz: the two TMC5130A knee steppers (CS Y5, Y11).
#   CAN1 (Y3 RX, Y4 TX: the pyboard's CAN1 pins, to a transceiver), 1 Mbit/s: the two hip
#        drives (CiA 402 nodes 1 and 2).  See docs/drivers/can_drive.md for the bus load.
#   USART6 (Y1 TX, Y2 RX), 115200 8N1: the BLE-UART module.
#   USART3 (Y9 TX, Y10 RX), 115200 8N1: the wired provisioning link (docs/security.md).
#   SD card: the pyboard's own slot (pyb.SDCard, SDIO pins).
#   I2C1 (X9 SCL, X10 SDA), 100 kHz: the smart battery (SBS/SMBus, docs/safety.md).
#   LED: the red LED (A13) through machine.Pin; buzzer: PWM on Y12 (TIM3 CH4).
#
# firmware/pinmap.py holds the wiring as data (PIN_MAP): tests/host/test_board_pins.py checks it against the
# board's own tables (MicroPython's ports/stm32/boards/PYBV11/pins.csv and stm32f405_af.csv): no
# pin used twice, every bus signal on a pin whose alternate functions carry it.  (Issue 12 found
# the knee chip selects on Y3/Y4, CAN1's pins, and the wired UART on X9/X10, the battery I2C's.)
# The hardware team owns the final map.  On the emulated board (hil_bench/mcu) main.py ->
# build() -> bring-up runs with look-alike buses (hil_bench/stand_ins/lookalike.py).
import sys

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
from firmware import card as CARD
from firmware.compat import ticks_us
from firmware.hw import DriverHw

from firmware.pinmap import ENC_CS, IMU_CS, KNEE_CS, BUZZER, LED, BLE_UART, WIRED_UART

DRIVE_NODES = (1, 2)
# card regions and the log's RAM ring: firmware/card.py (docs/card-layout.md)
PARAM_FIRST_BLOCK = CARD.PARAM_FIRST_BLOCK
LOG_FIRST_BLOCK = CARD.LOG_FIRST_BLOCK
SD_RING_BLOCKS = CARD.LOG_RING_BLOCKS
# Where the ring lives (docs/performance.md §9.2): on a pyboard, in the STM32F405's 64 KiB CCM
# RAM (RM0090 §2.3.1: CPU-only, outside the 128 KiB SRAM that holds the GC heap), so its 48 KiB
# do not come out of the ~97 KiB heap.  The stock PYBV11 build uses CCM as the cache of the
# internal-flash filesystem; the Phoenix build disables that storage
# (MICROPY_HW_ENABLE_INTERNAL_FLASH_STORAGE=0, docs/deploy.md), the firmware being frozen into
# the image.  The SD DMA cannot read CCM: sdlog copies each block to a heap buffer first.
CCM_START = 0x10000000
CCM_BYTES = 0x10000
# The crutch's own BLE-UART module, if the board fits two (docs/protocol.md s.1): its UART id, or
# None for one module shared by crutch and tablet.  With two, pilot frames are accepted only from
# the crutch's module and PILOT_ACKs reach only the crutch (docs/security.md, residual risk R5).
PILOT_UART = None        # when set: add its TX/RX to firmware/pinmap.py PIN_MAP (checked there)


def log_ring():
    """The SD log's RAM ring outside the GC heap (CCM) on a pyboard, else None (a heap ring)."""
    if sys.platform != "pyboard" or SD_RING_BLOCKS * CARD.BLOCK_SIZE > CCM_BYTES:
        return None
    import uctypes

    return uctypes.bytearray_at(CCM_START, SD_RING_BLOCKS * CARD.BLOCK_SIZE)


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
    log = SdLog(sd, first_block=LOG_FIRST_BLOCK, ring_blocks=SD_RING_BLOCKS, ring=log_ring())
    led = machine.Pin(LED, machine.Pin.OUT, value=0)
    buzzer = machine.PWM(machine.Pin(BUZZER))
    battery = SmartBattery(machine.I2C(1, freq=100000))   # SBS smart battery (seed Sec. 2.5)
    hw = DriverHw(encoders, imu, knees, drives, log, link=None, cue=Feedback(led, buzzer),
                  store=store, ticks_us=ticks_us, battery=battery, deadline_ticks_us=ticks_us)
    # App-channel writes are authenticated (docs/security.md): the key lives in its own A/B
    # record outside the parameter slots; it is provisioned over the wired provisioning UART
    # (USART3, Y9/Y10) only.
    auth = Authenticator(KeyStore(sd, CARD.KEY_FIRST_BLOCK))
    uart = machine.UART(BLE_UART, 115200)
    pilot_uart = machine.UART(PILOT_UART, 115200) if PILOT_UART is not None else None
    link = BleLink(uart, hw, auth=auth, pilot_uart=pilot_uart)
    hw.set_link(link)
    wired = BleLink(machine.UART(WIRED_UART, 115200), hw, auth=auth, wired=True)
    return hw, store, wired
