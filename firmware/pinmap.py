# The PYBv1.1 pin map of firmware/board.py as data (no `machine` import, so host tests read it):
# tests/host/test_board_pins.py checks it against MicroPython's PYBV11/pins.csv and
# stm32f405_af.csv: no STM32 pin used twice, every bus signal on a pin that carries it.
ENC_CS = ("X1", "X2", "X3", "X4")    # hip L, hip R, knee L, knee R
IMU_CS = "X5"
KNEE_CS = ("Y5", "Y11")
BUZZER = "Y12"
LED = "LED_RED"
BLE_UART = 6
WIRED_UART = 3

# (peripheral, signal, pin): every pin the wiring uses.  Peripheral "GPIO" = a plain output;
# the others name the STM32 alternate function ("SPI1" + "SCK" -> SPI1_SCK) the pin must carry.
PIN_MAP = (
    ("SPI1", "SCK", "X6"), ("SPI1", "MISO", "X7"), ("SPI1", "MOSI", "X8"),
    ("GPIO", "enc_cs_hip_l", ENC_CS[0]), ("GPIO", "enc_cs_hip_r", ENC_CS[1]),
    ("GPIO", "enc_cs_knee_l", ENC_CS[2]), ("GPIO", "enc_cs_knee_r", ENC_CS[3]),
    ("GPIO", "imu_cs", IMU_CS),
    ("SPI2", "SCK", "Y6"), ("SPI2", "MISO", "Y7"), ("SPI2", "MOSI", "Y8"),
    ("GPIO", "knee_cs_l", KNEE_CS[0]), ("GPIO", "knee_cs_r", KNEE_CS[1]),
    ("CAN1", "RX", "Y3"), ("CAN1", "TX", "Y4"),
    ("USART6", "TX", "Y1"), ("USART6", "RX", "Y2"),
    ("USART3", "TX", "Y9"), ("USART3", "RX", "Y10"),
    ("I2C1", "SCL", "X9"), ("I2C1", "SDA", "X10"),
    ("TIM3", "CH4", BUZZER),
    ("GPIO", "led", LED),
    ("SDIO", "D0", "SD_D0"), ("SDIO", "D1", "SD_D1"), ("SDIO", "D2", "SD_D2"),
    ("SDIO", "D3", "SD_D3"), ("SDIO", "CMD", "SD_CMD"), ("SDIO", "CK", "SD_CK"),
    ("GPIO", "sd_detect", "SD_SW"),
)
