"""The firmware in a PYBv1.1's heap (issue 13): on the emulated board, frozen as deployed, with
the SD ring outside the heap as firmware/board.py places it, the stand-ins counted apart
(PYBV11-FROZEN-SI: the board's heap plus their allowance), the firmware leaves >= 30 % of the
board's 97 KiB heap free at its high-water, and the boot still succeeds with 24 KiB of ballast
(docs/performance.md §9.2, §10.8).  2000 session ticks (the fast path; `make mcu-bench` runs the whole
session).  Checked against the heap the guest's own gc reports, not against the firmware."""
import json
import os

import pytest

VARIANT = "PYBV11-FROZEN-SI"
RING_AT = "ring_at=0x21400000"
PYBV11_HEAP = 97024        # gc.mem_alloc() + gc.mem_free() on the PHOENIX_PYBV11 board


def _run(*args):
    from hil_bench.mcu import guest, toolchain

    try:
        toolchain.setup([VARIANT])
    except toolchain.Missing as e:
        if os.environ.get("PHOENIX_REQUIRE_MCU"):
            pytest.fail(str(e))
        pytest.skip(str(e))
    argv = ("ticks=2000", RING_AT, "allowance=%d" % toolchain.STAND_IN_ALLOWANCE) + args
    out, _ = guest.run_module(VARIANT, "tests.firmware.heap_session", argv, timeout=600)
    line = [ln for ln in out.splitlines() if ln.startswith("HEAP ")]
    assert line, out
    return json.loads(line[-1][5:])


@pytest.fixture(scope="module")
def heap():
    return _run()


def test_firmware_leaves_30_percent_of_the_board_heap(heap):
    h = heap
    assert h["fits"], h
    # the larger heap also carries the GC's tables for the allowance, so its board-equivalent
    # (heap - allowance) is a little smaller than the real board's: the verdict is conservative
    board = h["heap_total_bytes"] - h["stand_in_allowance_bytes"]
    assert PYBV11_HEAP - 2048 <= board <= PYBV11_HEAP
    # the stand-ins' share is taken out whole: their allowance, or what they used if that is
    # more (issue 13's kernels: 32 960 B against 32 768 B), so the firmware gets no more than a
    # board's heap
    stand_ins = max(h["stand_ins_bytes"], h["stand_in_allowance_bytes"])
    assert h["sd_ring_blocks"] == 96 and h["sd_ring_outside_heap_at"] == 0x21400000
    free = h["heap_free_at_start_bytes"] - stand_ins - h["firmware_high_water_bytes"]
    assert 100 * free >= 30 * board, h
    assert h["firmware_fits_30pct"] is True


def test_boot_with_24_kib_of_ballast():
    # 28 KiB before issue 13's viper kernels; with the kernels compiled into the heap at import
    # it fell to 16 KiB (the CAN and supervisor kernels, §10.5-10.6).  Frozen as native code
    # (firmware.kernels_native, §10.8) they are in flash: 28 KiB fits again, 32 KiB does not
    h = _run("ballast=24576")
    assert h["fits"], h
    assert h["ballast_bytes"] == 24576
    # the kernels came frozen (native code in flash), not compiled into the heap by exec
    assert h["firmware_imports_by_module_bytes"]["kernels"] < 2048, h
