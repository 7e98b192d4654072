# Tests of firmware/drivers/battery.py (smart battery over SMBus, seed Section 2.5 "Batteries")
# against the public specifications it follows: the SMBus 2.0 PEC (CRC-8, polynomial
# x^8 + x^2 + x + 1; the CRC catalogue's check value of CRC-8/SMBUS for b"123456789" is 0xF4)
# and the Smart Battery Data Specification 1.1 units (Temperature in 0.1 K, Voltage mV,
# Current mA signed, RelativeStateOfCharge %, BatteryStatus alarm bits).
# Plain asserts, zero-argument tests: pytest, MicroPython unix and WebAssembly ports.
from firmware.drivers import battery as B


from hil_bench.stand_ins.chips.stub_sbs_battery import FakeSmbusBattery, crc8_ref


def full_round(bat):
    for _ in range(5):
        bat.background()


def test_pec_is_crc8_smbus():
    assert B.crc8_smbus(b"123456789") == 0xF4
    assert crc8_ref(b"123456789") == 0xF4
    msg = bytes([0x16, 0x0D, 0x17, 0x50, 0x00])
    c = B.crc8_smbus(msg)
    assert c == crc8_ref(msg)
    assert B.crc8_smbus(msg + bytes([c])) == 0   # a message followed by its CRC checks to 0


def test_readings_in_sbs_units():
    i2c = FakeSmbusBattery()
    bat = B.SmartBattery(i2c)
    assert bat.soc_pct == -1 and bat.flags & B.F_STALE
    full_round(bat)
    assert bat.soc_pct == 80
    assert bat.temp_dC == 2982 - 2731          # 298.2 K = 25.1 deg C (+-0.05)
    assert bat.voltage_mV == 52500
    assert bat.current_mA == 0xF830 - 0x10000  # -2000 mA: discharging
    assert bat.status == 0x00C0
    assert not bat.flags & B.F_STALE and bat.rounds == 1


def test_one_read_per_background_call_and_period():
    i2c = FakeSmbusBattery()
    bat = B.SmartBattery(i2c, period_ms=250)
    full_round(bat)
    assert i2c.calls == 5
    bat.background()
    assert i2c.calls == 5, "the next round waits for period_ms"
    for _ in range(250):
        bat.tick()
    bat.background()
    assert i2c.calls == 6


def test_nack_and_bad_pec_keep_the_last_good_value_and_go_stale():
    i2c = FakeSmbusBattery()
    bat = B.SmartBattery(i2c, stale_ms=2000)
    full_round(bat)
    i2c.words[0x0D] = 10
    i2c.bad_pec = True
    for _ in range(300):
        bat.tick()
    full_round(bat)
    assert bat.soc_pct == 80 and bat.pec_errors == 5 and bat.flags & B.F_PEC
    assert not bat.flags & B.F_LINK_BAD, "a single bad read only counts"
    i2c.bad_pec = False
    i2c.nack = True
    for _ in range(2000):
        bat.tick()
        bat.background()
    assert bat.nacks > 0 and bat.flags & B.F_STALE and bat.flags & B.F_LINK_BAD
    i2c.nack = False
    for _ in range(300):
        bat.tick()
        bat.background()
    assert bat.soc_pct == 10 and not bat.flags & B.F_LINK_BAD


def test_stop_alarms_and_range_checks():
    i2c = FakeSmbusBattery()
    bat = B.SmartBattery(i2c)
    i2c.words[0x16] = B.BS_OVER_TEMP_ALARM | B.BS_INITIALIZED
    full_round(bat)
    assert bat.flags & B.F_ALARM
    i2c.words[0x16] = B.BS_REMAINING_CAPACITY_ALARM   # the pack's own low warning: no stop
    for _ in range(300):
        bat.tick()
    full_round(bat)
    assert not bat.flags & B.F_ALARM
    i2c.words[0x0D] = 180                              # > 100 %: not a state of charge
    for _ in range(300):
        bat.tick()
    full_round(bat)
    assert bat.flags & B.F_RANGE and bat.soc_pct == 80 and bat.range_errors == 1


def test_tick_is_allocation_free():
    from firmware.compat import heap_lock, heap_unlock

    bat = B.SmartBattery(FakeSmbusBattery())
    heap_lock()
    try:
        for _ in range(3000):
            bat.tick()
    finally:
        heap_unlock()
    assert bat.flags & B.F_STALE
