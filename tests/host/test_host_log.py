"""host_tools log decode / summary / plot on SD images written by the UNCHANGED firmware logger.

The image is produced by firmware/drivers/sdlog.py (SdLog on a RAM block device) from a walking
sequence this test constructs, so the expected values are known by construction, not from
host_tools: the number of steps (swings begun: first step + each single stance, as the FSM
counts them), the hip tracking error (measured = commanded + 2 deg on the left and - 1 deg on the
right in active states, exact in static states, so the RMS over active states is 2 and 1 deg),
the tick times (1 in 100 ticks takes 1200 us, the others 400 us), the fault bit and when it
starts.  Then the image is damaged the three ways a card gets damaged - a corrupted block, a
missing block (sequence gap), a write torn by a power cut - and the report must name each while
everything intact is still decoded.
"""
import csv
import math
import pathlib
import sys
from array import array

import numpy as np
import pytest

from firmware.control import fsm as F
from firmware.drivers import sdlog as S
from host_tools import log_cmd
from host_tools.__main__ import main

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "firmware"))
from hil_bench.stand_ins.chips import ramdisk  # noqa: E402

# (state, duration ms, swing leg)
SEQUENCE = [
    (F.SEATED, 300, 0), (F.STANDING_UP, 600, 0), (F.STANDING, 300, 0),
    (F.FIRST_STEP, 700, 0), (F.DOUBLE_STANCE, 200, 0), (F.STATIC_SPLIT_STANCE, 300, 1),
    (F.SINGLE_STANCE, 700, 1), (F.DOUBLE_STANCE, 200, 1),
    (F.SINGLE_STANCE, 700, 0), (F.DOUBLE_STANCE, 200, 0), (F.STATIC_SPLIT_STANCE, 300, 1),
    (F.FAULT, 200, 1),
]
FAULT_BIT = 3
ERR_L = 2000   # mdeg, active states only
ERR_R = -1000


def walk():
    """The records in schema order and the facts the test expects."""
    idx = {n: i for i, n in enumerate(S.RECORD_NAMES)}
    recs = []
    tick = 1000
    for state, dur, swing in SEQUENCE:
        for t in range(dur):
            r = [0] * S.N_FIELDS
            r[idx["tick"]] = tick
            r[idx["time_ms"]] = t
            r[idx["state"]] = state
            r[idx["swing"]] = swing
            r[idx["knee_lock_l"]] = 2
            r[idx["knee_lock_r"]] = 2 if state != F.SINGLE_STANCE else 0
            ref_l = int(20000 * math.sin(tick / 300.0))
            ref_r = int(-15000 * math.sin(tick / 300.0))
            active = F.is_active(state)
            r[idx["hip_ref_l_mdeg"]] = ref_l
            r[idx["hip_ref_r_mdeg"]] = ref_r
            r[idx["hip_l_mdeg"]] = ref_l + (ERR_L if active else 0)
            r[idx["hip_r_mdeg"]] = ref_r + (ERR_R if active else 0)
            r[idx["knee_l_mdeg"]] = 5000 + t
            r[idx["knee_r_mdeg"]] = 3000
            r[idx["tick_us"]] = 1200 if tick % 100 == 0 else 400
            r[idx["faults"]] = (1 << FAULT_BIT) if state == F.FAULT else 0
            r[idx["param_seq"]] = 1
            recs.append(r)
            tick += 1
    return recs


def image_of(recs, blocks=2000):
    bdev = ramdisk.RamBlockDev(blocks)
    log = S.SdLog(bdev, 0, blocks, ring_blocks=8, max_writes=8, resume=False)
    rec = array("i", [0] * S.N_FIELDS)
    for i, r in enumerate(recs):
        for k in range(S.N_FIELDS):
            rec[k] = r[k]
        assert log.append(rec) == 1
        if i % 8 == 0:
            log.background()
    log.close()
    used = log.next_block
    return bytearray(bdev.data[:(used + 4) * S.BLOCK_SIZE]), used  # + 4 erased blocks


@pytest.fixture(scope="module")
def walk_image(tmp_path_factory):
    recs = walk()
    img, used = image_of(recs)
    p = tmp_path_factory.mktemp("log") / "card.img"
    p.write_bytes(bytes(img))
    return recs, img, used, p


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_summary_of_an_intact_walk(walk_image, capsys):
    recs, _img, _used, path = walk_image
    rc, out, err = run(["log", "summary", path], capsys)
    assert rc == 0, err
    n = len(recs)
    n_active = sum(d for s, d, _ in SEQUENCE if F.is_active(s))
    assert "%d records" % n in out
    assert "steps: 3 " in out                              # first step + 2 single stances
    assert "first_step 0.700 s (1 entry)" in out and "single_stance 1.400 s (2 entries)" in out
    assert "double_stance 0.600 s (3 entries)" in out
    # RMS by construction: 2 / 1 deg over active states; over all states scaled by the share
    assert "active states L 2.000 R 1.000 deg" in out
    assert "all states L %.3f R %.3f deg" % (2 * math.sqrt(n_active / n),
                                             math.sqrt(n_active / n)) in out
    first_fault_tick = 1000 + sum(d for s, d, _ in SEQUENCE[:-1])
    assert "bit %d (0x%x) in 200 records, first at tick %d" % (FAULT_BIT, 1 << FAULT_BIT,
                                                                first_fault_tick) in out
    assert "FAULT state entered 1 time(s)" in out
    over = sum(1 for r in recs if r[S.RECORD_NAMES.index("tick_us")] > 1000)
    assert "p50 400 us" in out and "max 1200" in out
    assert "%d tick(s) over the 1000 us budget" % over in out
    assert "0 bad block(s), 0 sequence gap(s), torn final block: none" in out


def test_decode_csv_and_npz_hold_every_record(walk_image, tmp_path, capsys):
    recs, _img, _used, path = walk_image
    out_csv = tmp_path / "r.csv"
    out_npz = tmp_path / "r.npz"
    rc, _out, err = run(["log", "decode", path, "--csv", out_csv, "--npz", out_npz], capsys)
    assert rc == 0, err
    with open(out_csv) as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(S.RECORD_NAMES)
    assert [[int(v) for v in row] for row in rows[1:]] == recs
    z = np.load(out_npz)
    for k, name in enumerate(S.RECORD_NAMES):
        assert z[name].tolist() == [r[k] for r in recs], name
    assert z["t_s"][-1] == pytest.approx((len(recs) - 1) / 1000.0)
    assert z["bad_blocks"].size == 0 and int(z["torn_final"]) == -1


def test_damaged_image_reports_each_defect_and_decodes_the_rest(walk_image, tmp_path, capsys):
    recs, img, used, _path = walk_image
    per = S.RECORDS_PER_BLOCK
    bad = bytearray(img)
    B = S.BLOCK_SIZE
    # 1. a corrupted block in the middle (one bit flipped inside a record)
    bad[100 * B + 40] ^= 0x10
    # 2. a block missing: block 200's content is gone, the later ones moved up one
    bad[200 * B:] = bad[201 * B:] + bytes([0xFF]) * B
    last = used - 2          # the last written block after the shift
    # 3. a torn final write: its second half still the erased 0xFF
    bad[last * B + B // 2:(last + 1) * B] = bytes([0xFF]) * (B // 2)
    p = tmp_path / "bad.img"
    p.write_bytes(bytes(bad))
    out_csv = tmp_path / "bad.csv"
    rc, out, err = run(["log", "decode", p, "--csv", out_csv], capsys)
    assert rc == 4 and "the log is damaged: 3 defect(s)" in err and not out_csv.exists()
    rc, out, err = run(["log", "decode", p, "--csv", out_csv, "--lenient"], capsys)
    assert rc == 4, err
    assert "block 100: bad_block: header or CRC-32 check fails (6 record(s) lost)" in err
    assert ("block 200: missing: 1 block(s) with seq between 200 and 200 absent from the "
            "image before this one (6 record(s) lost)") in err
    assert "block %d: torn_final:" % last in err
    with open(out_csv) as f:
        got = [[int(v) for v in row] for row in list(csv.reader(f))[1:]]
    # everything intact is decoded: all records except those of blocks 100, 200 and the torn one
    lost_ranges = [(100 * per, 101 * per), (200 * per, 201 * per)]
    n_last = len(recs) - (used - 1) * per      # records in the (partial) final block
    want = [r for i, r in enumerate(recs)
            if not any(a <= i < b for a, b in lost_ranges) and i < len(recs) - n_last]
    assert got == want
    rc, out, _err = run(["log", "summary", p, "--lenient"], capsys)
    assert rc == 4 and "1 bad block(s), 1 sequence gap(s), torn final block: %d" % last in out


def test_plot_writes_the_figures(walk_image, tmp_path, capsys):
    _recs, _img, _used, path = walk_image
    rc, out, err = run(["log", "plot", path, "--out", tmp_path / "plots"], capsys)
    assert rc == 0, err
    names = sorted(pathlib.Path(p).name for p in out.split())
    assert names == ["fsm.png", "steps_hip.png", "steps_knee.png", "tracking.png"]
    for n in names:
        data = (tmp_path / "plots" / n).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000


def test_step_windows_follow_the_state_sequence(walk_image):
    recs, _img, _used, path = walk_image
    arr, _rep = log_cmd.read_image(path)
    st = log_cmd.steps(arr)
    starts = []
    t = 0
    for i, (s, d, swing) in enumerate(SEQUENCE):
        if s in (F.FIRST_STEP, F.SINGLE_STANCE):
            starts.append((t, t + d, t + d + SEQUENCE[i + 1][1], swing))
        t += d
    assert st == starts


def test_not_a_log_and_missing_output_are_one_line_errors(tmp_path, capsys):
    p = tmp_path / "zero.img"
    p.write_bytes(bytes(4096))
    rc, _o, err = run(["log", "summary", p], capsys)
    assert rc == 2 and "no intact log block" in err and len(err.strip().splitlines()) == 1
    rc, _o, err = run(["log", "decode", p], capsys)
    assert rc == 2 and "--csv OUT and/or --npz OUT" in err
    rc, _o, err = run(["log", "summary", tmp_path / "nope.img"], capsys)
    assert rc == 2 and "cannot read" in err


def test_each_session_shows_its_own_boot_set(tmp_path, capsys):
    """param_seq restarts at 0 on every boot: two sessions on one card, each with another boot
    set, must each be shown with their own dump (firmware SdLog.log_params + resume)."""
    from firmware import params as P
    from firmware import protocol as PR

    bdev = ramdisk.RamBlockDev(400)
    sets = [list(P.defaults()), list(P.defaults())]
    sets[1][P.by_name("step_time_s")] += 100
    rec = array("i", [0] * S.N_FIELDS)
    for session, values in enumerate(sets):
        log = S.SdLog(bdev, 0, 400, ring_blocks=8, max_writes=8, resume=True)
        assert log.log_params(0, PR.table_crc(values), values, 0) == 1
        for tick in range(300):
            rec[0] = tick
            rec[1] = tick + 1              # FSM running: no boot records
            log.append(rec)
            log.background()
        assert log.close() == 0
    p = tmp_path / "two.img"
    p.write_bytes(bytes(bdev.data[:log.next_block * S.BLOCK_SIZE + 2048]))
    rc, out, err = run(["log", "summary", p], capsys)
    assert rc == 0, err
    lines = [ln for ln in out.splitlines() if ln.startswith("parameters ")]
    assert len(lines) == 2 and "2 session(s)" in out
    assert "table CRC 0x%08x" % PR.table_crc(sets[0]) in lines[0]
    assert "table CRC 0x%08x" % PR.table_crc(sets[1]) in lines[1]
    assert "changed: step_time_s 1.2 -> 1.3" in lines[1]
