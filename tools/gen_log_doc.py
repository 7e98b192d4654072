"""Generate the tables of docs/card-layout.md from the firmware's own definitions.

    .venv/bin/python tools/gen_log_doc.py          # rewrite the generated parts of the page
    .venv/bin/python tools/gen_log_doc.py --check  # exit 1 if the page is stale

The generated parts sit between `<!-- BEGIN generated: NAME -->` and `<!-- END generated -->`
markers; the prose around them is edited by hand.  Sources: firmware/card.py (regions),
firmware/drivers/sdlog.py (RECORD_FIELDS, block constants), firmware/control/fsm.py (state
names), firmware/drivers/stepper.py (clutch states), firmware/protocol.py (HELD_*, EV_*).
tests/host/test_card_layout_doc.py runs --check.
"""
import argparse
import pathlib
import re
import struct
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware import card as CARD  # noqa: E402
from firmware import params as P  # noqa: E402
from firmware import protocol as PR  # noqa: E402
from firmware.control import fsm as F  # noqa: E402
from firmware.drivers import sdlog as S  # noqa: E402
from firmware.drivers import stepper as STP  # noqa: E402

DOC = ROOT / "docs" / "card-layout.md"

_STATES = ", ".join("%d %s" % (i, n) for i, n in enumerate(F.STATE_NAMES))
_LOCKS = ", ".join("%d %s" % (getattr(STP, n), n.lower()) for n in
                   ("UNLOCKED", "LOCKING", "LOCKED", "UNLOCKING", "LOCK_FAULT"))
_EVENTS = ", ".join("%d %s" % (getattr(PR, n), n) for n in
                    ("EV_NONE", "EV_FWD_PRESS", "EV_FWD_RELEASE", "EV_BACK_PRESS",
                     "EV_BACK_RELEASE"))

# What each record field means (units are in the names: mdeg, mnm = mN*m, _s = per second).
# Every field of RECORD_FIELDS needs an entry, and no other: main() checks.
FIELD_DOC = {
    "tick": "control cycle since boot (1 kHz), 0 in a session's first record; the decoder's "
            "time base (`t_s` = tick / 1000, continued across sessions)",
    "time_ms": "ms since entry into the current FSM state (FSM `t_ms`); 0 while the FSM is "
               "not running (boot records)",
    "state": "FSM state: " + _STATES,
    "swing": "swing leg: 0 left, 1 right",
    "knee_lock_l": "left knee clutch `lock_state`: " + _LOCKS,
    "knee_lock_r": "right knee clutch `lock_state` (as left)",
    "hip_l_mdeg": "left hip angle, AS5048A, + flexion",
    "hip_r_mdeg": "right hip angle, AS5048A, + flexion",
    "knee_l_mdeg": "left knee angle, AS5048A",
    "knee_r_mdeg": "right knee angle, AS5048A",
    "pitch_mdeg": "torso pitch from the MPU-9250 DMP quaternion, + leaning forward",
    "hip_ref_l_mdeg": "commanded left hip angle (spline sample or set point); 0 in boot records",
    "hip_ref_r_mdeg": "commanded right hip angle; 0 in boot records",
    "torque_cmd_l_mnm": "commanded left hip torque",
    "torque_cmd_r_mnm": "commanded right hip torque",
    "drive_pos_l_mdeg": "left drive position feedback (TPDO)",
    "drive_pos_r_mdeg": "right drive position feedback (TPDO)",
    "drive_vel_l_mdeg_s": "left drive velocity feedback (TPDO)",
    "drive_vel_r_mdeg_s": "right drive velocity feedback (TPDO)",
    "drive_torque_l_mnm": "left drive torque feedback (TPDO)",
    "drive_torque_r_mnm": "right drive torque feedback (TPDO)",
    "tick_us": "duration of the previous tick's read()..log(), µs, saturated at 65535; the "
               "log's clock: `time.ticks_us` on a board, the **host's wall clock** on the bench",
    "buttons": "pilot buttons held: bit 0 (%d) forward, bit 1 (%d) backward "
               "(`firmware/protocol.py` HELD_FWD, HELD_BACK)" % (PR.HELD_FWD, PR.HELD_BACK),
    "event": "pilot event consumed this tick: " + _EVENTS,
    "faults": "supervisor log word, bits 0..29 (docs/safety.md §4)",
    "param_seq": "sequence number of the running parameter set (low 16 bits); the first record "
                 "with a new value is the tick that committed it; its values are in the "
                 "parameter dump with this param_seq",
}

_CODE_NAMES = {"i": "i32", "I": "u32", "h": "i16", "H": "u16", "b": "i8", "B": "u8"}


def regions():
    rows = [
        (CARD.PARAM_FIRST_BLOCK, CARD.PARAM_FIRST_BLOCK + CARD.PARAM_BLOCKS - 1,
         "parameter set: slot A (blocks %d-%d), slot B (blocks %d-%d)" % (
             CARD.PARAM_FIRST_BLOCK, CARD.PARAM_FIRST_BLOCK + P.SLOT_BLOCKS - 1,
             CARD.PARAM_FIRST_BLOCK + P.SLOT_BLOCKS,
             CARD.PARAM_FIRST_BLOCK + 2 * P.SLOT_BLOCKS - 1),
         "`params.ParamStore`"),
        (CARD.PARAM_FIRST_BLOCK + CARD.PARAM_BLOCKS, CARD.KEY_FIRST_BLOCK - 1, "unused", ""),
        (CARD.KEY_FIRST_BLOCK, CARD.KEY_FIRST_BLOCK + CARD.KEY_BLOCKS - 1,
         "key record: copy A, copy B", "`auth.KeyStore`"),
        (CARD.KEY_FIRST_BLOCK + CARD.KEY_BLOCKS, CARD.LOG_FIRST_BLOCK - 1, "unused", ""),
        (CARD.LOG_FIRST_BLOCK, None, "the log, to the end of the card", "`sdlog.SdLog`"),
    ]
    out = ["| blocks | bytes from | region | written by |", "|---|---:|---|---|"]
    for a, b, what, who in rows:
        span = "%d–%d" % (a, b) if b is not None else "%d–end" % a
        out.append("| %s | %d | %s | %s |" % (span, a * CARD.BLOCK_SIZE, what, who))
    return "\n".join(out)


def records():
    out = ["Schema version %d, %d bytes, struct format `%s`, %d records per block." % (
        S.SCHEMA_VERSION, S.RECORD_SIZE, S.RECORD_FORMAT, S.RECORDS_PER_BLOCK), "",
        "| # | offset | field | type | meaning |", "|---:|---:|---|---|---|"]
    off = 0
    for k, (name, code) in enumerate(S.RECORD_FIELDS):
        out.append("| %d | %d | `%s` | %s | %s |" % (k, off, name, _CODE_NAMES[code],
                                                     FIELD_DOC[name]))
        off += struct.calcsize("<" + code)
    return "\n".join(out)


def header():
    rows = [(0, 2, "magic 0x%04X (bytes `PL`)" % S.MAGIC),
            (2, 1, "schema version (%d)" % S.SCHEMA_VERSION),
            (3, 1, "record size (%d)" % S.RECORD_SIZE),
            (4, 4, "block sequence number: %d at the region's first block, +1 per block, "
                   "continued across boots" % 0),
            (8, 4, "records the firmware dropped in this session before this block's first "
                   "record (cumulative)"),
            (12, 1, "record count, 0..%d" % S.RECORDS_PER_BLOCK),
            (13, 1, "flags: %d partial, %d session start, %d after loss, %d end of session"
                    % (S.BF_PARTIAL, S.BF_SESSION_START, S.BF_AFTER_LOSS, S.BF_END)),
            (14, 1, "kind: %d records, %d parameter dump" % (S.KIND_RECORDS, S.KIND_PARAMS)),
            (15, 1, "0"),
            (S.HEADER_SIZE, S.CRC_OFFSET - S.HEADER_SIZE,
             "payload: `count` records, or the parameter dump; zero-filled after it"),
            (S.CRC_OFFSET, 4, "CRC-32 of bytes 0..%d" % (S.CRC_OFFSET - 1))]
    out = ["| offset | size | field |", "|---:|---:|---|"]
    out += ["| %d | %d | %s |" % r for r in rows]
    return "\n".join(out)


def params_dump():
    return "\n".join([
        "| offset | size | field |", "|---:|---:|---|",
        "| %d | 2 | param_seq (u16, as in the records) |" % S.HEADER_SIZE,
        "| %d | 4 | table CRC (u32, `protocol.table_crc`, the ACK's `table_crc`) |"
        % (S.HEADER_SIZE + 2),
        "| %d | 4 | tick at which the dump was queued (i32) |" % (S.HEADER_SIZE + 6),
        "| %d | 2 | n, the number of values (u16; %d today, at most %d) |"
        % (S.HEADER_SIZE + 10, P.N_PARAMS, S.PARAMS_MAX),
        "| %d | 4·n | the values (i32, stored ints in pid order, docs/parameters.md) |"
        % (S.HEADER_SIZE + S.PARAMS_SIZE)])


PARTS = {"regions": regions, "header": header, "records": records, "params": params_dump}


def render(text):
    for name, fn in PARTS.items():
        pat = re.compile(r"(<!-- BEGIN generated: %s -->\n).*?(<!-- END generated -->)" % name,
                         re.S)
        if not pat.search(text):
            raise SystemExit("%s: no generated block %r" % (DOC, name))
        text = pat.sub(lambda m: m.group(1) + fn() + "\n" + m.group(2), text)
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the page is stale")
    args = ap.parse_args(argv)
    if set(FIELD_DOC) != set(S.RECORD_NAMES):
        print("FIELD_DOC and RECORD_FIELDS differ: %s"
              % sorted(set(FIELD_DOC) ^ set(S.RECORD_NAMES)), file=sys.stderr)
        return 1
    text = DOC.read_text(encoding="utf-8")
    new = render(text)
    if args.check:
        if new != text:
            print("%s is stale: run tools/gen_log_doc.py" % DOC, file=sys.stderr)
            return 1
        return 0
    DOC.write_text(new, encoding="utf-8")
    print("wrote %s" % DOC)
    return 0


if __name__ == "__main__":
    sys.exit(main())
