"""Decode an SD-card image written by firmware/drivers/sdlog.py, accounting for every record.

The format is imported from the firmware (RECORD_FIELDS / block layout in sdlog.py, the card's
regions in firmware/card.py), so there is no second copy; docs/card-layout.md describes it.

``decode_card(image)`` takes a whole card (as the bench writes out/sd.img, or `dd` of the card)
or the log region alone, and ``decode(region, first_block)`` the log region.  Both return the
records in card order, each (session, tick) once, plus a LogReport that names every defect:

  truncated    the image ends inside a block (its records are lost)
  torn_final   the last written block fails its CRC (a write cut by a power loss)
  bad_block    a block inside the log fails its header check or CRC (bit flips, garbage)
  hole         a zeroed or erased block inside the log
  missing      block sequence numbers absent from the image (a block removed, or overwritten
               by a copy of another one)
  duplicate    a block whose sequence number was already decoded (a copy): not output again
  tick_gap     records missing between two intact blocks that the firmware did not count
  overlap      records whose tick was already output in this session: not output again
  seq_restart  the sequence number goes back (a stale block, or a log restarted over an old one)
  tick_restart the tick counter restarts without a session-start block (that block is lost)
  no_end       the log runs to the image's end without the end block close() writes

For each, the card block number and the number of records affected (exact when the blocks
around it are intact: tick counter and loss counts in the headers; else an upper bound).
"""

import argparse
import struct
import sys
from dataclasses import dataclass, field

from firmware import card as CARD
from firmware.drivers import sdlog as S

_NP_CODES = {"i": "<i4", "I": "<u4", "h": "<i2", "H": "<u2", "b": "i1", "B": "u1"}
BS = S.BLOCK_SIZE
_HDR = "<HBBIIBBBB"
_TICK = S.RECORD_NAMES.index("tick")
_PSEQ = S.RECORD_NAMES.index("param_seq")


@dataclass
class Defect:
    kind: str               # see the module docstring
    block: int              # card block number of the (first) block concerned
    blocks: int             # blocks concerned
    records: int | None     # records lost / not output again; None = unknown
    exact: bool             # records is exact (False: an upper bound, `records` or fewer)
    text: str = ""

    def line(self):
        if self.records is None:
            n = "records lost: unknown"
        elif self.kind in ("duplicate", "overlap"):
            n = "%d record(s) not output again" % self.records
        else:
            n = "%s%d record(s) lost" % ("" if self.exact else "up to ", self.records)
        return "block %d: %s: %s (%s)" % (self.block, self.kind, self.text, n)


@dataclass
class ParamDump:
    seq: int                # param_seq of the set (u16, as in the records' param_seq field)
    crc: int                # the set's table CRC (protocol.table_crc) as the firmware gave it
    tick: int               # loop tick at which the dump was queued
    values: list
    block: int
    crc_ok: bool            # protocol.table_crc(values) == crc


@dataclass
class LogReport:
    region: str = "log"             # "log" (the image is the log region) or "card"
    first_block: int = 0            # card block number of the log region's first block
    blocks: int = 0                 # log blocks examined (whole 512-byte blocks)
    valid: int = 0
    empty: int = 0                  # erased / zeroed blocks (free space and holes)
    bad: list = field(default_factory=list)        # bad header/CRC blocks (not the torn final)
    torn_final: int | None = None
    seq_gaps: list = field(default_factory=list)   # (block, expected seq, found seq)
    sessions: list = field(default_factory=list)   # block numbers where a session starts
    lost: int = 0                   # records the firmware counted as dropped (all sessions)
    records: int = 0                # records output
    defects: list = field(default_factory=list)    # Defect, in card order
    params: dict = field(default_factory=dict)     # param_seq -> its first ParamDump
    dumps: list = field(default_factory=list)      # every ParamDump, in card order
    record_blocks: list = field(default_factory=list)  # card block of each record output
    notes: list = field(default_factory=list)      # facts that are not damage
    card: list = field(default_factory=list)       # the other regions of a whole-card image

    def damaged(self):
        return bool(self.defects)

    def ok(self):
        return not self.defects

    def records_lost_to_damage(self):
        """(sum of the lost-record counts, True if every count is exact)."""
        n = 0
        exact = True
        for d in self.defects:
            if d.kind in ("duplicate", "overlap", "seq_restart", "tick_restart"):
                continue
            if d.records is None:
                exact = False
                continue
            n += d.records
            exact = exact and d.exact
        return n, exact

    def summary(self):
        n, exact = self.records_lost_to_damage()
        return ("%d blocks: %d valid, %d empty, %d bad, torn final block: %s, %d seq gaps, "
                "%d sessions, %d records, %d lost by the firmware, %d defect(s)%s" %
                (self.blocks, self.valid, self.empty, len(self.bad),
                 "none" if self.torn_final is None else self.torn_final, len(self.seq_gaps),
                 len(self.sessions), self.records, self.lost, len(self.defects),
                 "" if not self.defects else " (%s lost to damage)" % lost_text(n, exact)))


def lost_text(n, exact):
    """'12 record(s)', 'at least 12 record(s)', or 'an unknown number of records'."""
    if exact:
        return "%d record(s)" % n
    return "at least %d record(s)" % n if n else "an unknown number of records"


def _blank(blk):
    return blk.count(0xFF) == len(blk) or blk.count(0) == len(blk)


def _header(blk):
    """Parsed header of a block that passes sdlog.block_valid, else None."""
    if len(blk) < BS or not S.block_valid(blk):
        return None
    magic, schema, rsize, seq, lost, count, flags, kind, _z = struct.unpack_from(_HDR, blk, 0)
    return {"seq": seq, "lost": lost, "count": count, "flags": flags, "kind": kind}


def _claimed_count(blk):
    # record count from a header that fails the CRC: plausible only if the magic is right
    if len(blk) >= S.HEADER_SIZE and struct.unpack_from("<H", blk, 0)[0] == S.MAGIC:
        c = blk[12]
        if c <= S.RECORDS_PER_BLOCK:
            return c
    return S.RECORDS_PER_BLOCK


def _param_dump(blk, bno):
    from firmware import protocol as PR

    pseq, crc, tick, n = struct.unpack_from(S.PARAMS_FORMAT, blk, S.HEADER_SIZE)
    n = min(n, S.PARAMS_MAX)
    values = [struct.unpack_from("<i", blk, S.HEADER_SIZE + S.PARAMS_SIZE + 4 * i)[0]
              for i in range(n)]
    return ParamDump(pseq, crc, tick, values, bno, PR.table_crc(values) == crc)


class _Decoder:
    def __init__(self, image, first_block):
        self.img = image
        self.fb = first_block
        self.rep = LogReport(first_block=first_block)
        self.out = []
        self.seen_seq = {}           # seq -> region index of the block decoded with it
        self.prev_seq = None         # seq of the last accepted block
        self.stretch = []            # region indices of bad / blank blocks since then
        self.open = []               # defects since the last block with records (tick anchor)
        self.last_tick = None        # tick of the last record output in this session
        self.last_lost = 0           # loss count of the block holding last_tick
        self.session_lost = 0
        self.ended = False           # the last accepted record block carried BF_END

    def blk(self, k):
        return self.img[k * BS:(k + 1) * BS]

    def defect(self, kind, k, blocks, records, exact, text, anchor=True):
        d = Defect(kind, self.fb + k, blocks, records, exact, text)
        self.rep.defects.append(d)
        if anchor:
            self.open.append(d)
        return d

    def run(self):
        rep = self.rep
        n = len(self.img) // BS
        tail = len(self.img) % BS
        rep.blocks = n
        heads = []
        last_nonblank = -1
        for k in range(n):
            b = self.blk(k)
            if _blank(b):
                heads.append("blank")
                rep.empty += 1
                continue
            last_nonblank = k
            h = _header(b)
            heads.append(h if h is not None else "bad")
        valid_idx = [k for k in range(n) if isinstance(heads[k], dict)]
        last_valid = valid_idx[-1] if valid_idx else -1
        for k in range(n):
            h = heads[k]
            if k > last_valid:
                break
            if h == "blank" or h == "bad":
                self.stretch.append((k, h))
                continue
            self.accept(k, h)
        rep.lost += self.session_lost
        self.finish(n, tail, heads, last_valid, last_nonblank)
        rep.records = len(self.out)
        rep.valid = len(valid_idx)
        return self.out, rep

    # ---------------------------------------------------------------- one intact block
    def accept(self, k, h):
        rep = self.rep
        seq = h["seq"]
        bno = self.fb + k
        if seq in self.seen_seq:
            j = self.seen_seq[seq]
            same = self.blk(j) == self.blk(k)
            self.defect("duplicate", k, 1, h["count"], True,
                        "%s block %d (seq %d)" % ("a copy of" if same else "differs from, but has "
                                                  "the sequence number of,", self.fb + j, seq),
                        anchor=False)
            return
        self.seen_seq[seq] = k
        session_start = bool(h["flags"] & S.BF_SESSION_START) and h["kind"] == S.KIND_RECORDS
        # --- block accounting by sequence number
        if self.prev_seq is None:
            # the region's first block carries seq 0 (SdLog.resume), block i seq i
            self.report_stretch(seq, k, seq)
        else:
            exp = self.prev_seq + 1
            if seq < exp:
                rep.seq_gaps.append((bno, exp, seq))
                self.report_stretch(0, k, seq)
                self.defect("seq_restart", k, 1, None, False,
                            "seq %d after seq %d: the sequence goes back (a stale block, or a "
                            "log started over an older one)" % (seq, self.prev_seq),
                            anchor=False)
            else:
                self.report_stretch(seq - exp, k, seq)
        self.prev_seq = seq
        if h["kind"] == S.KIND_PARAMS:
            d = _param_dump(self.blk(k), bno)
            rep.params.setdefault(d.seq, d)
            rep.dumps.append(d)
            if not d.crc_ok:
                rep.notes.append("block %d: the parameter dump for param_seq %d has table CRC "
                                 "0x%08x but its values give another" % (bno, d.seq, d.crc))
            return
        # --- record accounting by tick
        if session_start:
            self.end_session()
            rep.sessions.append(bno)
        elif not rep.sessions:
            rep.sessions.append(bno)     # the session's start block is damaged or absent
        self.session_lost = max(self.session_lost, h["lost"])
        self.ended = bool(h["flags"] & S.BF_END)
        count = h["count"]
        if count == 0:
            return
        recs = [struct.unpack_from(S.RECORD_FORMAT, self.blk(k), S.HEADER_SIZE + r * S.RECORD_SIZE)
                for r in range(count)]
        first = recs[0][_TICK]
        last = recs[-1][_TICK]
        if self.last_tick is not None and last <= self.last_tick:
            # genuine data (valid CRC, a new higher seq) from the past of this tick counter:
            # the counter restarted, i.e. a boot whose session-start block is lost
            text = ("the tick counter restarts (%d after %d) without a session-start block: "
                    "a new session whose first block is lost" % (first, self.last_tick))
            if self.open:
                self.rep.notes.append("block %d: %s (see the defect before it)" % (bno, text))
            else:
                self.defect("tick_restart", k, 1, None, False, text)
            self.end_session()
            rep.sessions.append(bno)
            self.session_lost = h["lost"]
        elif self.last_tick is not None:
            missing = first - self.last_tick - 1 - (h["lost"] - self.last_lost)
            self.account(k, missing)
            if first <= self.last_tick:
                keep = [r for r in recs if r[_TICK] > self.last_tick]
                self.defect("overlap", k, 1, len(recs) - len(keep), True,
                            "ticks %d..%d were already output" % (first, self.last_tick),
                            anchor=False)
                recs = keep
        else:
            self.close_open(None)
        self.out.extend(recs)
        rep.record_blocks.extend([bno] * len(recs))
        self.last_tick = recs[-1][_TICK] if recs else self.last_tick
        self.last_lost = h["lost"]
        self.open = []

    def report_stretch(self, missing_blocks, k, seq):
        """Defects for the bad / blank blocks between the last accepted block and block k (seq
        `seq`), and for sequence numbers with no block in the image at all."""
        for j, what in self.stretch:
            if what == "blank":
                self.defect("hole", j, 1, S.RECORDS_PER_BLOCK, False,
                            "a %s block inside the log" %
                            ("zeroed" if self.blk(j).count(0) == BS else "blank (erased)"))
            else:
                self.rep.bad.append(self.fb + j)
                self.defect("bad_block", j, 1, _claimed_count(self.blk(j)), False,
                            "header or CRC-32 check fails")
        absent = missing_blocks - len(self.stretch)
        if absent > 0:
            lo = seq - missing_blocks
            self.rep.seq_gaps.append((self.fb + k, lo, seq))
            self.defect("missing", k, absent, absent * S.RECORDS_PER_BLOCK, False,
                        "%d block(s) with seq between %d and %d absent from the image before "
                        "this one" % (absent, lo, seq - 1))
        self.stretch = []

    def account(self, k, missing):
        """`missing` records between the last output record and block k's first, beyond what
        the firmware counted as lost: attribute them to the open defects."""
        if missing <= 0 and not self.open:
            return
        if not self.open:
            self.defect("tick_gap", k, 1, missing, True,
                        "%d record(s) missing before this block that no header counts as lost"
                        % missing)
            return
        self.close_open(missing)

    def close_open(self, missing):
        if not self.open:
            return
        if missing is None:
            return
        if len(self.open) == 1:
            self.open[0].records = max(0, missing)
            self.open[0].exact = True
        else:
            self.open[-1].text += "; %d record(s) lost in all over blocks %d..%d" % (
                max(0, missing), self.open[0].block, self.open[-1].block)
            for d in self.open:
                d.exact = False
        self.open = []

    def end_session(self):
        # defects left open at a session's end: their record counts stay upper bounds
        self.rep.lost += self.session_lost
        self.session_lost = 0
        self.last_tick = None
        self.last_lost = 0
        self.open = []

    # ---------------------------------------------------------------- the end of the log
    def finish(self, n, tail, heads, last_valid, last_nonblank):
        rep = self.rep
        trailing_bad = [k for k in range(last_valid + 1, n) if heads[k] == "bad"]
        for k in trailing_bad:
            if k == last_nonblank and k == last_valid + 1 and not tail:
                rep.torn_final = self.fb + k
                self.defect("torn_final", k, 1, _claimed_count(self.blk(k)), False,
                            "the last written block fails its CRC (a write cut by a power loss)")
            else:
                rep.bad.append(self.fb + k)
                self.defect("bad_block", k, 1, _claimed_count(self.blk(k)), False,
                            "header or CRC-32 check fails (after the last intact block)")
        if tail:
            part = self.img[n * BS:]
            self.defect("truncated", n, 1, _claimed_count(part), False,
                        "the image ends %d bytes into this block (%d bytes missing)"
                        % (tail, BS - tail))
        if last_valid < 0:
            return
        runs_to_end = last_valid == n - 1 and not tail
        if not self.ended and runs_to_end:
            self.defect("no_end", last_valid, 0, None, False,
                        "the log runs to the end of the image without the end block close() "
                        "writes: the image may be cut short at a block boundary (or the card "
                        "filled up)")
        elif not self.ended and not trailing_bad and not tail:
            rep.notes.append("the last session has no end block: the device was switched off "
                             "or reset without closing the log (no damage)")


def decode(image, first_block=0):
    """-> (records: list of tuples in RECORD_FIELDS order, LogReport).  ``image`` is the log
    region; ``first_block`` is its card block number (for the report)."""
    return _Decoder(image, first_block).run()


# ------------------------------------------------------------------------------ whole card
class _RamDev:
    """The first blocks of an image as a MicroPython block device (for the firmware's own
    ParamStore / KeyStore readers)."""

    def __init__(self, data):
        self.data = data

    def readblocks(self, n, buf, offset=0):
        chunk = self.data[n * BS:n * BS + len(buf)]
        buf[:len(chunk)] = chunk
        for i in range(len(chunk), len(buf)):
            buf[i] = 0xFF

    def ioctl(self, op, arg):
        return CARD.LOG_FIRST_BLOCK if op == 4 else BS if op == 5 else 0


def looks_like_card(image):
    """True if the image is a whole card: no intact log block before the log region's start
    (a log-region image has its log from its block 0), and either something beyond that start
    or a parameter slot / key record where the card layout puts them."""
    from firmware import auth as A
    from firmware import params as P

    n = min(len(image) // BS, CARD.LOG_FIRST_BLOCK)
    for k in range(n):
        if _header(image[k * BS:(k + 1) * BS]) is not None:
            return False
    pb = CARD.PARAM_FIRST_BLOCK * BS
    kb = CARD.KEY_FIRST_BLOCK * BS
    return (len(image) > CARD.LOG_FIRST_BLOCK * BS or image[pb:pb + 4] == P.SLOT_MAGIC
            or image[kb:kb + 4] == A._MAGIC)


def card_regions(image):
    """Lines describing the parameter slots and the key record of a whole-card image."""
    from firmware import auth as A
    from firmware import params as P

    dev = _RamDev(bytes(image[:CARD.LOG_FIRST_BLOCK * BS]))
    lines = []
    store = P.ParamStore(dev, CARD.PARAM_FIRST_BLOCK)
    for slot in (0, 1):
        first = CARD.PARAM_FIRST_BLOCK + slot * P.SLOT_BLOCKS
        blk = image[first * BS:(first + P.SLOT_BLOCKS) * BS]
        if _blank(blk):
            state = "blank"
        else:
            _values, seq, reason = store._read_slot(slot)
            state = ("valid, slot sequence %d" % seq if reason == P.R_OK
                     else "not valid (%s)" % P.REASON_NAMES[reason]
                     if hasattr(P, "REASON_NAMES") else "not valid (reason %d)" % reason)
        lines.append("parameter slot %s (blocks %d-%d): %s"
                     % ("AB"[slot], first, first + P.SLOT_BLOCKS - 1, state))
    ks = A.KeyStore(dev, CARD.KEY_FIRST_BLOCK)
    key, _mark = ks.load()
    kb = image[CARD.KEY_FIRST_BLOCK * BS:(CARD.KEY_FIRST_BLOCK + CARD.KEY_BLOCKS) * BS]
    lines.append("key record (blocks %d-%d): %s" % (
        CARD.KEY_FIRST_BLOCK, CARD.KEY_FIRST_BLOCK + CARD.KEY_BLOCKS - 1,
        "present, generation %d" % ks.gen if key is not None
        else "blank" if _blank(kb) else "no valid copy"))
    return lines


def decode_card(image, region="auto", first_block=None):
    """A whole card or the log region alone -> (records, LogReport).  region: "card" (the log
    starts at firmware/card.py LOG_FIRST_BLOCK), "log" (the image is the log region, whose
    first block is card block ``first_block``, default 0), or "auto" (looks_like_card)."""
    if region == "auto":
        region = "card" if looks_like_card(image) else "log"
    if region == "card":
        records, rep = decode(image[CARD.LOG_FIRST_BLOCK * BS:], CARD.LOG_FIRST_BLOCK)
        rep.region = "card"
        rep.card = card_regions(image)
        return records, rep
    records, rep = decode(image, first_block or 0)
    return records, rep


def dtype():
    import numpy as np
    return np.dtype([(name, _NP_CODES[code]) for name, code in S.RECORD_FIELDS])


def to_numpy(records):
    """Records as a numpy structured array with the schema's field names."""
    import numpy as np
    return np.array(records, dtype=dtype())


EXIT_DAMAGED = 4   # the same code as `phoenix log ...` (host_tools/errors.py EXIT_LOG_DAMAGED)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m host_tools.logfmt",
                                 description="Decode a Phoenix SD-card image (whole card or "
                                             "log region); exit 4 if it is damaged.")
    ap.add_argument("image", help="raw image: the whole card or its log region")
    ap.add_argument("--first-block", type=int, default=None,
                    help="card block number of a log-region image's first block")
    ap.add_argument("--csv", help="write the intact records as CSV")
    args = ap.parse_args(argv)
    try:
        with open(args.image, "rb") as f:
            data = f.read()
    except OSError as e:
        print("error: cannot read %s: %s" % (args.image, e.strerror), file=sys.stderr)
        return 2
    records, rep = decode_card(data, "log" if args.first_block is not None else "auto",
                               args.first_block)
    for d in rep.defects:
        print(d.line(), file=sys.stderr)
    print(rep.summary())
    if args.csv:
        with open(args.csv, "w") as f:
            f.write(",".join(S.RECORD_NAMES) + "\n")
            for r in records:
                f.write(",".join(str(v) for v in r) + "\n")
    return EXIT_DAMAGED if rep.damaged() else 0


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
