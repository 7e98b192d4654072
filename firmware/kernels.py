# Integer kernels of the 1 kHz tick in viper, each beside the plain Python twin it replaces.
#
# Runtimes whose compiler has the native emitter (the MicroPython unix port, the boards) get the
# viper version; the others (the WebAssembly port rejects the decorator at compile time, CPython
# has no such thing) keep the plain twin that the calling module defines.  tests/firmware/
# test_kernels.py proves the two agree bit for bit wherever both exist.
#
# The viper source is compiled here with exec() instead of living in a .py file of its own: a
# file with @micropython.viper only compiles with `mpy-cross -march=...`, so the firmware would
# stop being one architecture-independent bytecode image.  This way the image is plain bytecode
# and each board compiles its kernels for its own CPU once, at import (background context).
#
# Why these two (docs/performance.md §6): they are the tick's byte loops.  parity_even runs on
# every AS5048A frame (4-8 per tick); pack_record packs the 82-byte SD record every tick, where
# the plain twin's struct.pack_into call with 29 arguments is the dearest single statement of
# the log path.
from firmware.compat import HAVE_VIPER

# Record layout written by pack_record: it must equal firmware/drivers/sdlog.py RECORD_FORMAT
# "<iiBBBBiiiiiiiiiiiiiiiHBBiH" (sdlog checks that at import, test_kernels checks the bytes).
_VIPER_SOURCE = """
@micropython.viper
def parity_even(w: int) -> bool:
    w ^= w >> 8
    w ^= w >> 4
    w ^= w >> 2
    w ^= w >> 1
    return (w & 1) == 0

@micropython.viper
def pack_record(buf: ptr8, off: int, rec: ptr32):
    # fields 0, 1: int32
    v = rec[0]
    buf[off] = v
    buf[off + 1] = v >> 8
    buf[off + 2] = v >> 16
    buf[off + 3] = v >> 24
    v = rec[1]
    buf[off + 4] = v
    buf[off + 5] = v >> 8
    buf[off + 6] = v >> 16
    buf[off + 7] = v >> 24
    # fields 2..5: one byte each (the low byte, as & 0xFF in the plain twin)
    buf[off + 8] = rec[2]
    buf[off + 9] = rec[3]
    buf[off + 10] = rec[4]
    buf[off + 11] = rec[5]
    # fields 6..20: int32
    i = 6
    o = off + 12
    while i <= 20:
        v = rec[i]
        buf[o] = v
        buf[o + 1] = v >> 8
        buf[o + 2] = v >> 16
        buf[o + 3] = v >> 24
        o += 4
        i += 1
    # field 21: uint16 saturated to 0..65535.  Bit 31 tests the sign, because a ptr32 load is
    # zero-extended on 64-bit machine words and sign-extended on 32-bit ones (and a literal
    # 0x80000000 is no machine int on a 32-bit board).
    v = rec[21]
    if (v >> 31) & 1:
        v = 0
    elif v > 65535:
        v = 65535
    buf[off + 72] = v
    buf[off + 73] = v >> 8
    # fields 22, 23: one byte each
    buf[off + 74] = rec[22]
    buf[off + 75] = rec[23]
    # field 24: int32
    v = rec[24]
    buf[off + 76] = v
    buf[off + 77] = v >> 8
    buf[off + 78] = v >> 16
    buf[off + 79] = v >> 24
    # field 25: low 16 bits
    v = rec[25]
    buf[off + 80] = v
    buf[off + 81] = v >> 8
"""

parity_even = None    # viper kernels, or None where the runtime has no native emitter
pack_record = None

if HAVE_VIPER:
    _ns = {}
    exec(_VIPER_SOURCE, _ns)
    parity_even = _ns["parity_even"]
    pack_record = _ns["pack_record"]
    _ns = None
