# The boot path of a board, as far as a port without pyb/machine buses allows (issue 12 item 7):
# firmware/main.py unchanged -> board.build() -> ParamStore.load() -> DriverHw.start() -> Loop ->
# the 1 kHz timer -> the background loop, on the look-alike `machine` / `pyb` of
# hil_bench/stand_ins/lookalike.py (the bench's chip stubs behind board.py's pins and buses).
#
#   micropython tests/firmware/board_boot.py [MS]     -> the firmware's own prints, then
#   BOOT {json}: ms of board time, timer ticks (each with the heap locked), what build() asked
#   for, the drives' NMT states, the clutches' homing runs, SD blocks written, BLE bytes sent
# On the emulated Cortex-M: python -m hil_bench.mcu run PYBV11-3M tests.firmware.board_boot
import sys

if "." not in sys.path:
    sys.path.insert(0, ".")
try:
    import json
except ImportError:  # pragma: no cover
    import ujson as json

from hil_bench.stand_ins import lookalike as LA


def main(argv):
    ms = int(argv[1]) if len(argv) > 1 else 3000
    b = LA.install(ms)
    err = None
    try:
        import firmware.main   # noqa: F401  (runs main(): it only returns through BootDone)
    except LA.BootDone:
        pass
    except Exception as e:   # reported, not hidden: the boot path failed on this board
        err = "%s: %s" % (type(e).__name__, e)
        if hasattr(sys, "print_exception"):
            sys.print_exception(e)
    st = b.stubs
    out = {"ms": b.ms, "ticks": b.ticks, "unlocked_ticks": b.unlocked_ticks, "error": err,
           "built": b.built,
           "drives_nmt": [d.nmt for d in st.drives],
           "drives_controlwords": [d.cw_seen_n for d in st.drives],
           "clutch_homing_runs": [s.homing_runs for s in st.stp],
           "sd_blocks_written": getattr(b.sd, "writes", -1),
           "ble_tx_bytes": st.uart.tx_bytes, "crutch_frames": st.crutch.sent,
           "encoder_transfers": b.spi[1].transfers, "timer_stopped": b.timer_cb is None}
    print("BOOT " + json.dumps(out))
    return 0 if err is None else 1


sys.exit(main(sys.argv))
