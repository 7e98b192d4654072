# The whole default session on the drivers stack in a board-sized heap (`make mcu-bench`, the
# PHOENIX_PYBV11 board: the 97 KiB a PYBv1.1 leaves for the GC heap), bring-up included:
#
#   micropython tests/firmware/heap_session.py [ticks=N] [ring=BLOCKS] [ring_at=ADDR]
#       -> one line "HEAP {json}"
#   python -m hil_bench.mcu run PYBV11-FROZEN tests.firmware.heap_session ticks=2000 \
#       ring_at=0x21400000                                       (the fast path, ~30 s)
#
# ticks=N stops the session after N ticks (default: the whole scripted session); ring= sets the
# SD ring (default: the board's, firmware/card.py LOG_RING_BLOCKS: the real buffers); ring_at=
# puts it at that address outside the GC heap (uctypes.bytearray_at), as firmware/board.py
# does with the CCM RAM of a pyboard (on the emulated board: PSRAM past the ROMFS partition,
# hil_bench/mcu/boards/PHOENIX_PYBV11).
# Records, with scalars only (a per-call sample array would not fit in 97 KiB):
#   the firmware's imports, module by module (module objects; the bytecode stays in ROMFS or
#   in flash when frozen), the stand-ins' imports and the stub board (not on a real board:
#   counted apart), the firmware objects (drivers, DriverHw, Loop), the live high-water (after a
#   collection every 1024 ticks, in background time), the lowest free heap seen at any sample
#   and at the end; bring-up: DriverHw.start() and the boot ticks until the stack is up, in us
#   of the guest clock (x1000 = instructions under qemu -icount shift=0), worst boot
#   background() call; the session: worst background() call and where, worst Loop.tick(),
#   ticks, states visited.
# The verdict (issue 13): the firmware's high-water (imports + objects + session growth, the
# stand-ins left out) against the whole heap: "firmware_free_pct" = what a board would have
# free at the firmware's high-water, and "firmware_fits_30pct" = at least 30 % of it.
# A MemoryError anywhere is reported as "fits": false with the phase it happened in.
import sys
import gc

if "." not in sys.path:
    sys.path.insert(0, ".")
try:
    import json
except ImportError:  # pragma: no cover
    import ujson as json

from firmware.compat import ticks_us, ticks_diff, heap_lock, heap_unlock, IS_MICROPYTHON

MAX_TICKS = 120000
MIN_TICKS = 20000
REQUIRED_FREE_PCT = 30
BOARD_HEAP_MAX = 131072     # a heap larger than a PYBv1.1's whole SRAM is a test heap
# the firmware's modules in dependency order (each one's import measured alone; a module's
# figure includes the packages it is the first to import)
MODULES = ("firmware.compat", "firmware.fixed", "firmware.kernels", "firmware.card",
           "firmware.params", "firmware.protocol", "firmware.auth", "firmware.pinmap",
           "firmware.drivers.as5048a", "firmware.drivers.mpu9250", "firmware.drivers.stepper",
           "firmware.drivers.can_drive", "firmware.drivers.sdlog", "firmware.drivers.ble",
           "firmware.drivers.feedback", "firmware.drivers.battery", "firmware.control.fsm",
           "firmware.control.spline", "firmware.control.gait", "firmware.control.controller",
           "firmware.control.knee_gate", "firmware.control.supervisor",
           "firmware.control.loop", "firmware.hw")


def options(argv):
    opt = {"ticks": MAX_TICKS, "ring": -1, "ring_at": 0, "allowance": 0, "ballast": 0}
    for a in argv:
        k, _, v = a.partition("=")
        if k not in opt or not v:
            print("heap_session: unknown argument %r (ticks=N, ring=BLOCKS, ring_at=ADDR, "
                  "allowance=BYTES, ballast=BYTES)" % a)
            raise SystemExit(2)
        try:
            opt[k] = int(v, 0)
        except ValueError:
            print("heap_session: %s=%r is not an integer" % (k, v))
            raise SystemExit(2)
    return opt


def used():
    return gc.mem_alloc() if IS_MICROPYTHON else 0


def free():
    return gc.mem_free() if IS_MICROPYTHON else 0


def main(argv):
    opt = options(argv)
    max_ticks = opt["ticks"]
    min_ticks = MIN_TICKS if max_ticks >= MIN_TICKS else max_ticks
    gc.collect()
    out = {"heap_total_bytes": used() + free(), "heap_free_at_start_bytes": free()}
    phase = "firmware imports"
    locked = 0
    try:
        base = used()
        # what main.py / board.py import: the firmware's own RAM (module dicts, function and
        # class objects, tables); with .mpy in ROMFS the bytecode itself is not in the heap
        by_module = {}
        for name in MODULES:
            gc.collect()
            b0 = used()
            __import__(name)
            gc.collect()
            by_module[name[9:]] = used() - b0
        out["firmware_imports_by_module_bytes"] = by_module
        from firmware import card as CARD
        ring = opt["ring"] if opt["ring"] >= 0 else CARD.LOG_RING_BLOCKS
        out["sd_ring_blocks"] = ring
        out["sd_ring_outside_heap_at"] = opt["ring_at"]
        ring_mem = None
        if opt["ring_at"]:
            import uctypes

            ring_mem = uctypes.bytearray_at(opt["ring_at"], ring * CARD.BLOCK_SIZE)
        gc.collect()
        out["firmware_imports_bytes"] = used() - base
        phase = "stand-in imports"
        base = used()
        from hil_bench.stand_ins import stub_hw as SH
        gc.collect()
        out["stand_in_imports_bytes"] = used() - base
        out["after_imports_bytes"] = used()
        phase = "stub board"
        board = SH.StubBoard(0)        # measured alone, then dropped: the session builds its own
        gc.collect()
        out["stub_board_bytes"] = used() - out["after_imports_bytes"]
        board = None
        gc.collect()
        # ballast=: heap taken away (1 KiB pieces, kept to the end) before the session is built,
        # to find how much headroom the boot (the plan's construction: floats, scratch banks)
        # and the session leave on this heap
        ballast = [bytearray(1024) for _ in range(opt["ballast"] // 1024)]
        out["ballast_bytes"] = 1024 * len(ballast)
        gc.collect()
        phase = "session objects"
        a0 = used()
        s = SH.StubSession(boot=False, start=False, ring_blocks=ring, ring=ring_mem)
        loop = s.loop
        gc.collect()
        out["session_objects_bytes"] = used() - a0
        out["firmware_objects_bytes"] = out["session_objects_bytes"] - out["stub_board_bytes"]
        phase = "bring-up"
        t0 = ticks_us()
        problems = s.start()
        out["start_us"] = ticks_diff(ticks_us(), t0)
        out["start_problems"] = len(problems)
        gc.collect()
        live_peak = used()
        out["after_bring_up_start_bytes"] = live_peak
        min_free = free()
        n = 0
        worst_tick = 0
        worst_bg = 0
        t_boot = ticks_us()
        while n < 5000 and not s.is_up():
            s.pre_tick()
            t0 = ticks_us()
            loop.tick()
            d = ticks_diff(ticks_us(), t0)
            if d > worst_tick:
                worst_tick = d
            s.post_tick()
            t0 = ticks_us()
            loop.background()
            d = ticks_diff(ticks_us(), t0)
            if d > worst_bg:
                worst_bg = d
            n += 1
        out["boot_ticks"] = n
        out["boot_us"] = ticks_diff(ticks_us(), t_boot)
        out["worst_boot_background_us"] = worst_bg
        out["worst_boot_tick_us"] = worst_tick
        out["up"] = s.is_up()
        s.start_pilot(n)
        phase = "session"
        pilot = s.pilot
        n = 0
        worst_tick = 0
        worst_bg = 0
        worst_bg_at = 0
        while n < max_ticks and not (pilot.done and n >= min_ticks):
            s.pre_tick()
            heap_lock()
            locked = 1
            t0 = ticks_us()
            loop.tick()
            d = ticks_diff(ticks_us(), t0)
            heap_unlock()
            locked = 0
            if d > worst_tick:
                worst_tick = d
            s.post_tick()
            t0 = ticks_us()
            loop.background()
            d = ticks_diff(ticks_us(), t0)
            if d > worst_bg:
                worst_bg = d
                worst_bg_at = n
            n += 1
            if (n & 63) == 0:
                f = free()
                if f < min_free:
                    min_free = f
            if (n & 1023) == 0:
                gc.collect()
                u = used()
                if u > live_peak:
                    live_peak = u
        gc.collect()
        out["session_ticks"] = n
        out["all_states_visited"] = s.all_states_visited()
        out["steps"] = loop.fsm.steps
        out["worst_background_us"] = worst_bg
        out["worst_background_at_session_tick"] = worst_bg_at
        out["worst_tick_us"] = worst_tick
        out["heap_live_peak_bytes"] = live_peak
        out["heap_min_free_bytes"] = min_free
        out["heap_live_after_session_bytes"] = used()
        out["heap_free_after_session_bytes"] = free()
        # the firmware's own high-water: its imports and objects plus what the session adds
        # on top of the state after bring-up started (the stand-ins do not grow)
        out["firmware_high_water_bytes"] = (out["firmware_imports_bytes"]
                                            + out["firmware_objects_bytes"]
                                            + live_peak - out["after_bring_up_start_bytes"])
        # allowance=: the heap was built that much larger than the board's for the stand-ins
        # (toolchain.py PYBV11-FROZEN-SI): the board's figures are the heap's minus it
        total = out["heap_total_bytes"] - opt["allowance"]
        out["stand_in_allowance_bytes"] = opt["allowance"]
        left = out["heap_free_at_start_bytes"] - opt["allowance"] - out["firmware_high_water_bytes"]
        out["firmware_free_at_high_water_bytes"] = left
        if 0 < total <= BOARD_HEAP_MAX:
            out["firmware_free_pct"] = (100 * left) // total
            out["firmware_fits_30pct"] = 100 * left >= REQUIRED_FREE_PCT * total
        else:   # a large test heap (the -3M variants, the unix port): no board verdict
            out["firmware_free_pct"] = None
            out["firmware_fits_30pct"] = None
        out["stand_ins_bytes"] = out["stand_in_imports_bytes"] + out["stub_board_bytes"]
        out["fits"] = True
    except MemoryError as e:
        if locked:
            heap_unlock()   # (an unmatched heap_unlock() would lock the heap: depth -1)
        out["heap_used_at_error_bytes"] = used()
        out["memory_error"] = str(e)       # e.g. "memory allocation failed, allocating 1056 bytes"
        e = None                           # its traceback holds the session's frames
        # drop everything of the session so the report itself can be allocated
        s = loop = board = SH = ballast = None
        for k in list(sys.modules):
            if k.startswith("firmware") or k.startswith("hil_bench"):
                del sys.modules[k]
        gc.collect()
        out["fits"] = False
        out["memory_error_in"] = phase
    print("HEAP " + json.dumps(out))


main(sys.argv[1:])
