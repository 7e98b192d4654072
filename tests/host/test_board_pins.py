"""firmware/board.py's pin map against the PYBv1.1's own tables (issue 12 deliverable 7).

The tables are MicroPython's: ports/stm32/boards/PYBV11/pins.csv (board pin names -> STM32
pins) and ports/stm32/boards/stm32f405_af.csv (each STM32 pin's alternate functions), from the
pinned MicroPython source (hil_bench/mcu/toolchain.py: the vendored tarball, MICROPY_SRC or a
clone).  Checked: every name exists on the board, no STM32 pin is used twice (aliases such as
X9/SCL resolve to the same pin), every bus signal sits on a pin that carries it."""
import csv
import os

import pytest

import firmware.pinmap as B


@pytest.fixture(scope="module")
def tables():
    from hil_bench.mcu import toolchain

    try:
        src = toolchain.source_dir()
    except toolchain.Missing as e:
        if os.environ.get("PHOENIX_REQUIRE_MCU"):
            pytest.fail(str(e))
        pytest.skip(str(e))
    boards = src / "ports" / "stm32" / "boards"
    names = {}
    with open(boards / "PYBV11" / "pins.csv") as f:
        for row in csv.reader(f):
            if row and not row[0].startswith("#"):
                names[row[0].strip()] = row[1].strip()
    af = {}
    with open(boards / "stm32f405_af.csv") as f:
        rows = list(csv.reader(f))
    for row in rows[2:]:
        if len(row) > 1 and row[1].strip():
            funcs = set()
            for cell in row[2:]:
                for fn in cell.strip().split("/"):
                    if fn:
                        funcs.add(fn.strip())
            af[row[1].strip()] = funcs
    return names, af


def test_every_pin_exists_on_the_board(tables):
    names, _ = tables
    missing = [(p, s, pin) for p, s, pin in B.PIN_MAP if pin not in names]
    assert not missing, missing


def test_no_pin_is_used_twice(tables):
    names, _ = tables
    seen = {}
    clashes = []
    for periph, signal, pin in B.PIN_MAP:
        cpu = names[pin]
        if cpu in seen:
            clashes.append("%s (%s) used by %s and %s_%s" % (pin, cpu, seen[cpu], periph, signal))
        seen[cpu] = "%s_%s" % (periph, signal)
    assert not clashes, clashes


def test_every_bus_signal_on_a_pin_that_carries_it(tables):
    names, af = tables
    wrong = []
    for periph, signal, pin in B.PIN_MAP:
        if periph == "GPIO":
            continue
        fn = "%s_%s" % (periph, signal)
        if fn not in af.get(names[pin], ()):
            wrong.append("%s on %s (%s): that pin carries %s" % (fn, pin, names[pin],
                                                                sorted(af.get(names[pin], ()))))
    assert not wrong, wrong


def test_the_pin_map_is_what_build_uses():
    """The constants build() passes to machine/pyb are the ones in PIN_MAP."""
    pins = {pin for _, _, pin in B.PIN_MAP}
    for pin in B.ENC_CS + B.KNEE_CS + (B.IMU_CS, B.BUZZER, B.LED):
        assert pin in pins
    periphs = {p for p, _, _ in B.PIN_MAP}
    assert "USART%d" % B.BLE_UART in periphs and "USART%d" % B.WIRED_UART in periphs


def test_the_issue_12_clashes_would_be_caught(tables):
    """The checks are not vacuous: the old map (knee chip selects on Y3/Y4, the wired UART on
    USART1 = X9/X10) fails them."""
    names, af = tables
    old = [r for r in B.PIN_MAP if r[1] not in ("knee_cs_l", "knee_cs_r")
           and r[0] != "USART3"]
    old += [("GPIO", "knee_cs_l", "Y3"), ("GPIO", "knee_cs_r", "Y4"),
            ("USART1", "TX", "X9"), ("USART1", "RX", "X10")]
    cpus = [names[pin] for _, _, pin in old]
    dup = {c for c in cpus if cpus.count(c) > 1}
    assert {"PB8", "PB9", "PB6", "PB7"} <= dup
    assert "USART1_TX" in af["PB6"]      # the AF table itself is read right
