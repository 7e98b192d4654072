# Smart battery driver (seed Section 2.5, Batteries: "A BMS and battery combination is referred to
# as a 'smart' battery.  The smart battery monitors the temperature, cell balance, state of
# charge, state of health, etc.").  The seed names no part; this driver speaks the industry's
# standard for such packs: the Smart Battery Data Specification (SBS 1.1) over SMBus 2.0
# (I2C at 100 kHz, slave address 0x0B), with SMBus Packet Error Checking (PEC, CRC-8).
# Bus and command set are documented in docs/safety.md ("Smart battery").
#
#   bat = SmartBattery(machine.I2C(...))       # readfrom_mem_into(addr, cmd, buf) only
#   bat.background()   main loop: at most one SBS word read per call (~0.6 ms at 100 kHz, too
#                      slow for the 1 ms tick), round-robin over SoC, temperature, voltage,
#                      current and BatteryStatus, one full round every period_ms
#   bat.tick(ms)       tick side (every 10 ms, ms = 10): ages the readings; stale -> F_STALE
#
# Readings (ints): soc_pct (RelativeStateOfCharge 0x0D, %, -1 unknown), temp_dC (Temperature
# 0x08: 0.1 K on the wire -> 0.1 deg C), voltage_mV (0x09), current_mA (0x0A, signed, + =
# charging), status (BatteryStatus 0x16).  Errors are values: a NACK / bus error (OSError) or a
# bad PEC keeps the last good value, counts, and sets a flag; nothing raises.
from firmware.compat import const

SBS_ADDR = const(0x0B)          # SBS 1.1 / SMBus: the smart battery's fixed address
CMD_TEMPERATURE = const(0x08)   # 0.1 K
CMD_VOLTAGE = const(0x09)       # mV
CMD_CURRENT = const(0x0A)       # mA, signed
CMD_RSOC = const(0x0D)          # RelativeStateOfCharge, %
CMD_BATTERY_STATUS = const(0x16)

# BatteryStatus bits (SBS 1.1 Section 5.1.21)
BS_OVER_CHARGED_ALARM = const(0x8000)
BS_TERMINATE_CHARGE_ALARM = const(0x4000)
BS_OVER_TEMP_ALARM = const(0x1000)
BS_TERMINATE_DISCHARGE_ALARM = const(0x0800)
BS_REMAINING_CAPACITY_ALARM = const(0x0200)
BS_REMAINING_TIME_ALARM = const(0x0100)
BS_INITIALIZED = const(0x0080)
BS_DISCHARGING = const(0x0040)
BS_FULLY_CHARGED = const(0x0020)
BS_FULLY_DISCHARGED = const(0x0010)
# Alarms that stop the device (the pack will cut the discharge FET or is overheating); the
# capacity/time alarms are the pack's own low-battery warnings and only warn.
BS_STOP_ALARMS = const(0x1800)  # OVER_TEMP | TERMINATE_DISCHARGE

_KELVIN_DC = const(2731)        # 273.15 K in 0.1 K (rounded down: +-0.05 K)

# .flags
F_STALE = const(0x01)           # no good round for stale_ms (or none yet)
F_NACK = const(0x02)            # the last read was not acknowledged / bus error (OSError)
F_PEC = const(0x04)             # the last read failed its PEC
F_RANGE = const(0x08)           # a value outside what a pack can report (SoC > 100 %, T < -40 C)
F_ALARM = const(0x10)           # BatteryStatus carries a stop alarm (BS_STOP_ALARMS)
F_LINK_BAD = const(0x09)        # F_STALE | F_RANGE: readings not trustworthy (a single NACK or
#                                 PEC error only counts; 2 s of them make the readings stale)

_SEQ = (CMD_RSOC, CMD_TEMPERATURE, CMD_BATTERY_STATUS, CMD_VOLTAGE, CMD_CURRENT)
_N_SEQ = const(5)
_AGE_CAP = const(0x3FFFFFF)


def crc8_smbus(data, crc=0):
    """SMBus PEC: CRC-8, polynomial x^8 + x^2 + x + 1 (0x07), init 0, no reflection
    (SMBus 2.0 Section 5.4.1.4; catalogue check value for b"123456789" = 0xF4)."""
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


class SmartBattery:
    def __init__(self, i2c, addr=SBS_ADDR, pec=True, period_ms=250, stale_ms=2000):
        self.i2c = i2c
        self.addr = addr
        self.pec = pec
        self.period_ms = period_ms
        self.stale_ms = stale_ms
        self._buf = bytearray(3 if pec else 2)
        self._hdr = bytearray(3)
        self._hdr[0] = (addr << 1) & 0xFF
        self._hdr[2] = ((addr << 1) | 1) & 0xFF
        self.soc_pct = -1
        self.temp_dC = 0
        self.voltage_mV = 0
        self.current_mA = 0
        self.status = 0
        self.age_ms = _AGE_CAP          # ms since the last complete good round
        self.flags = F_STALE
        self.reads = 0
        self.nacks = 0
        self.pec_errors = 0
        self.range_errors = 0
        self.rounds = 0
        self._i = 0
        self._round_ok = 1
        self._since = period_ms         # ms since the round started (the first starts at once)

    # ------------------------------------------------------------------ tick
    def tick(self, ms=1):
        """Age the readings by `ms` (allocation-free): the hardware layer calls it in its slow
        slot, every 10 ms with ms = 10 (firmware/hw.py slot table)."""
        if self.age_ms < _AGE_CAP:
            self.age_ms += ms
        if self._since < _AGE_CAP:
            self._since += ms
        if self.age_ms > self.stale_ms:
            self.flags |= F_STALE

    # ------------------------------------------------------------------ background
    def read_word(self, cmd):
        """One SMBus Read Word (with PEC when enabled): value 0..65535, or -1 (NACK), -2 (PEC)."""
        buf = self._buf
        self.reads += 1
        try:
            self.i2c.readfrom_mem_into(self.addr, cmd, buf)
        except OSError:
            self.nacks += 1
            self.flags |= F_NACK
            return -1
        if self.pec:
            h = self._hdr
            h[1] = cmd
            crc = crc8_smbus(h)
            crc = crc8_smbus(memoryview(buf)[0:2], crc)
            if crc != buf[2]:
                self.pec_errors += 1
                self.flags |= F_PEC
                return -2
        return buf[0] | (buf[1] << 8)

    def background(self):
        """At most one word per call; a round starts every period_ms.  Returns 1 if it read."""
        if self._i == 0 and self._since < self.period_ms:
            return 0
        if self._i == 0:
            self._since = 0
            self._round_ok = 1
        cmd = _SEQ[self._i]
        v = self.read_word(cmd)
        if v < 0:
            self._round_ok = 0
        else:
            self.flags &= ~(F_NACK | F_PEC)
            self._store(cmd, v)
        self._i += 1
        if self._i >= _N_SEQ:
            self._i = 0
            self.rounds += 1
            if self._round_ok:
                self.age_ms = 0
                self.flags &= ~F_STALE
        return 1

    def _store(self, cmd, v):
        if cmd == CMD_RSOC:
            if v > 100:
                self.range_errors += 1
                self.flags |= F_RANGE
                self._round_ok = 0
                return
            self.flags &= ~F_RANGE
            self.soc_pct = v
        elif cmd == CMD_TEMPERATURE:
            t = v - _KELVIN_DC
            if t < -400 or t > 1500:            # -40 .. +150 deg C: beyond that a sensor fault
                self.range_errors += 1
                self.flags |= F_RANGE
                self._round_ok = 0
                return
            self.temp_dC = t
        elif cmd == CMD_VOLTAGE:
            self.voltage_mV = v
        elif cmd == CMD_CURRENT:
            self.current_mA = v - 0x10000 if v & 0x8000 else v
        elif cmd == CMD_BATTERY_STATUS:
            self.status = v
            if v & BS_STOP_ALARMS:
                self.flags |= F_ALARM
            else:
                self.flags &= ~F_ALARM
