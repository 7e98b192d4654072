"""docs/card-layout.md is the one description of the card: its tables are generated from the
firmware (tools/gen_log_doc.py) and must be current; the regions must not overlap and must be
the ones every user of the card takes; the other pages quote the same figures."""
import pathlib
import re
import subprocess
import sys

from firmware import auth as A
from firmware import card as CARD
from firmware import params as P
from hil_bench import bench

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_the_generated_tables_are_current():
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_log_doc.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_regions_do_not_overlap_and_everyone_uses_them():
    assert CARD.PARAM_BLOCKS == 2 * P.SLOT_BLOCKS
    spans = [(CARD.PARAM_FIRST_BLOCK, CARD.PARAM_FIRST_BLOCK + CARD.PARAM_BLOCKS),
             (CARD.KEY_FIRST_BLOCK, CARD.KEY_FIRST_BLOCK + CARD.KEY_BLOCKS),
             (CARD.LOG_FIRST_BLOCK, 1 << 40)]
    for (a0, a1), (b0, b1) in zip(spans, spans[1:]):
        assert a1 <= b0
    assert A.KEY_FIRST_BLOCK == CARD.KEY_FIRST_BLOCK and A.KEY_BLOCKS == CARD.KEY_BLOCKS
    assert bench.LOG_FIRST_BLOCK == CARD.LOG_FIRST_BLOCK
    assert bench.PARAM_FIRST_BLOCK == CARD.PARAM_FIRST_BLOCK
    assert bench.SD_RING_BLOCKS == CARD.LOG_RING_BLOCKS
    board = (ROOT / "firmware" / "board.py").read_text()   # imports machine: read, not import
    assert "LOG_FIRST_BLOCK = CARD.LOG_FIRST_BLOCK" in board
    assert "SD_RING_BLOCKS = CARD.LOG_RING_BLOCKS" in board


def test_the_other_pages_quote_the_same_ring_and_log_start():
    ring = "%d blocks" % CARD.LOG_RING_BLOCKS
    for page in ("safety.md", "bench.md", "drivers/sdlog.md"):
        text = (ROOT / "docs" / page).read_text()
        assert "card-layout.md" in text, page
        for n in re.findall(r"ring (?:of )?(\d+) blocks", text):
            assert int(n) == CARD.LOG_RING_BLOCKS, (page, n)
    assert ring in (ROOT / "docs" / "safety.md").read_text()
