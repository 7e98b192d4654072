"""firmware/main.py -> board.build() -> bring-up on the emulated Cortex-M (issue 12 item 7).

main.py runs unchanged from the ROMFS image on the PHOENIX_PYBV11 board (qemu), with the
`machine` / `pyb` look-alikes of hil_bench/stand_ins/lookalike.py behind board.py's pins and
buses (the qemu port has no SPI/CAN/UART/I2C).  Checked against the stubs' own state, not the
firmware's report: the drives were taken to NMT operational through the enable sequence, both
clutches ran their homing move, the SD log is being written, and every 1 kHz timer callback ran
with the heap locked (but the one look-alike setup tick, see lookalike.py)."""
import json
import os

import pytest

BOOT_MS = 1500


@pytest.fixture(scope="module")
def boot():
    from hil_bench.mcu import guest, toolchain

    try:
        toolchain.setup(["PYBV11-3M"])
    except toolchain.Missing as e:
        if os.environ.get("PHOENIX_REQUIRE_MCU"):
            pytest.fail(str(e))
        print("\n*** " + str(e) + " ***")
        pytest.skip(str(e))
    out, _ = guest.run_module("PYBV11-3M", "tests.firmware.board_boot", (str(BOOT_MS),),
                              timeout=300)
    line = [ln for ln in out.splitlines() if ln.startswith("BOOT ")]
    assert line, out
    return json.loads(line[-1][5:]), out


def test_main_builds_every_bus_of_the_pin_map(boot):
    b, out = boot
    assert b["error"] is None, out
    import firmware.pinmap as PM

    for pin in PM.ENC_CS + PM.KNEE_CS + (PM.IMU_CS, PM.LED, PM.BUZZER):
        assert "Pin(%s)" % pin in b["built"]
    for bus in ("SPI(1)", "SPI(2)", "CAN(1)", "SDCard", "I2C(1)", "UART(%d)" % PM.BLE_UART,
                "UART(%d)" % PM.WIRED_UART, "Timer(4, 1000 Hz)"):
        assert bus in b["built"], b["built"]
    assert "phoenix: parameters from" in out


def test_bring_up_reaches_the_drives_clutches_and_log(boot):
    b, _ = boot
    assert b["ms"] == BOOT_MS and b["ticks"] == BOOT_MS
    assert b["unlocked_ticks"] <= 1
    assert b["drives_nmt"] == [5, 5]                  # CiA 301 operational
    assert min(b["drives_controlwords"]) >= 3         # CiA 402 shutdown, switch on, enable
    assert min(b["clutch_homing_runs"]) >= 1
    assert b["sd_blocks_written"] > 0
    assert b["timer_stopped"]                         # main()'s finally ran
