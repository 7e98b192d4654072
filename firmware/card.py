# The SD card layout: where each region starts, in 512-byte blocks (docs/card-layout.md).
#
# One module so that the board (firmware/board.py), the bench (hil_bench/bench.py), the key
# store (firmware/auth.py) and the host decoder (host_tools/logfmt.py) all read the same numbers.
#
#   blocks  0..3    parameter set, two A/B slots of params.SLOT_BLOCKS (2) blocks each
#   blocks  4..7    unused (room for the parameter table to grow)
#   blocks  8..9    key record, copies A/B (firmware/auth.py KeyStore)
#   blocks 10..63   unused
#   blocks 64..end  the log (firmware/drivers/sdlog.py): block k of the region has seq seq0 + k
from firmware.compat import const

BLOCK_SIZE = const(512)
PARAM_FIRST_BLOCK = const(0)
PARAM_BLOCKS = const(4)          # 2 slots x params.SLOT_BLOCKS
KEY_FIRST_BLOCK = const(8)
KEY_BLOCKS = const(2)            # copy A, copy B (one block each)
LOG_FIRST_BLOCK = const(64)      # to the end of the card

# The log's RAM ring on the board and on the bench (not a card region, but the one figure of
# the log's configuration that both must share): 96 blocks = 576 records = 576 ms at 1 kHz,
# 48 KiB; rides out two back-to-back card stalls of 250 ms (docs/drivers/sdlog.md "Sizing").
LOG_RING_BLOCKS = const(96)
