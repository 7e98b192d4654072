# Byte-level chip stubs and fake buses (MicroPython-compatible, allocation-free per transfer):
# what the drivers talk to in the firmware tests, `make alloc-check`, `make bench` and
# `make mcu-bench` (through hil_bench/stand_ins/stub_hw.py).  One packaged place, importable
# under CPython and on every MicroPython port, including the emulated Cortex-M (hil_bench/mcu).
