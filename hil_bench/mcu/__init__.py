# The firmware on an emulated Cortex-M (docs/performance.md §9, docs/deploy.md §6): the
# MicroPython qemu port built for the boards in boards/, the firmware deployed as .mpy bytecode
# in a ROMFS image, run under `qemu-system-arm -icount shift=0` (1 guest us = 1000 executed
# instructions, deterministic).
#
#   toolchain.py   Debian packages, MicroPython source, mpy-cross and firmware images (.tools/mcu)
#   image.py       the ROMFS image: firmware + stand-ins compiled by that mpy-cross
#   guest.py       one guest: boot, raw REPL, run a module, collect its output
#   bench.py       `make mcu-bench`: instructions per tick, profile, heap, calibration, estimates
