# machine.I2C look-alike with one Smart Battery (SBS 1.1) at 0x0B answering SMBus Read Word
# with PEC: the battery for firmware/drivers/battery.py in the firmware tests and in the board
# look-alike (hil_bench/stand_ins/lookalike.py).  MicroPython-compatible.


def _crc8_table():
    # an independent, table-driven CRC-8 built from the polynomial (not the driver's loop)
    t = bytearray(256)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[i] = c
    return t


_T = _crc8_table()


def crc8_ref(data):
    c = 0
    for b in data:
        c = _T[c ^ b]
    return c


class FakeSmbusBattery:
    """machine.I2C look-alike with one SBS device at 0x0B answering Read Word + PEC."""

    def __init__(self):
        self.words = {0x0D: 80, 0x08: 2982, 0x09: 52500, 0x0A: 0xF830, 0x16: 0x00C0}
        self.nack = False
        self.bad_pec = False
        self.calls = 0

    def readfrom_mem_into(self, addr, cmd, buf):
        self.calls += 1
        if self.nack or addr != 0x0B or cmd not in self.words:
            raise OSError(19)
        w = self.words[cmd]
        buf[0] = w & 0xFF
        buf[1] = w >> 8
        pec = crc8_ref(bytes([0x16, cmd, 0x17, buf[0], buf[1]]))
        buf[2] = pec ^ (1 if self.bad_pec else 0)
