"""The log decoder never hides damage (issue 16): real card images, damaged by hypothesis.

The card comes from the bench itself: the firmware's SdLog on the SD-card twin behind
DriverHw, a short session from boot (records before the drives are enabled included), closed as
`hil_bench run` closes it.  The truth every expectation is built from is independent of
host_tools.logfmt:
  * the firmware appended one record per control cycle, ticks 0 .. loop.ticks - 1;
  * this file's own block reader (struct + binascii, from docs/card-layout.md) says which
    records each card block holds;
  * the damage this test inflicts says which blocks (and so which records) are gone.
The decoder must output exactly the records of the undamaged blocks, each once, name every
defect by kind and card block, count the lost records exactly where intact blocks surround the
damage (upper bound where they cannot), and call the image damaged.
"""
import binascii
import csv
import random
import struct

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from host_tools import logfmt
from host_tools.__main__ import main

B = 512
LOG0 = 64                  # docs/card-layout.md: the log region starts at card block 64
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ------------------------------------------------------------------ the card and its truth
def _read_blocks(img):
    """Independent reader: per log-region block (seq, count, flags, kind, [records as tuples]).
    Header: <HBBIIBBBB magic 0x4C50, schema 1, record size 82, seq, lost, count, flags, kind;
    CRC-32 (binascii) of bytes 0..507 at 508, little-endian; records '<iiBBBBiiiiiiiiiiiiiiiHBBiH'
    from byte 16."""
    out = []
    n = len(img) // B
    for k in range(LOG0, n):
        blk = img[k * B:(k + 1) * B]
        if blk.count(0xFF) == B:
            break
        magic, schema, rsize, seq, _lost, count, flags, kind, _z = struct.unpack_from(
            "<HBBIIBBBB", blk, 0)
        assert magic == 0x4C50 and schema == 1 and rsize == 82
        assert struct.unpack_from("<I", blk, 508)[0] == binascii.crc32(blk[:508]) & 0xFFFFFFFF
        recs = [struct.unpack_from("<iiBBBBiiiiiiiiiiiiiiiHBBiH", blk, 16 + 82 * r)
                for r in range(count)]
        out.append({"seq": seq, "count": count, "flags": flags, "kind": kind, "recs": recs})
    return out


@pytest.fixture(scope="module")
def card():
    from hil_bench.bench import Bench

    seed = random.randrange(1000)
    b = Bench(plant="ideal", seed=seed)
    boot = 0
    while not b.hw.ready and boot < 3000:
        b.run(1)
        boot += 1
    b.run(1000 - boot)
    # a parameter change over the app channel, committed by the loop while seated: the card
    # gets a second parameter dump and the records' param_seq switches
    b.app_push({"step_time_s": 1.1})
    b.run(1500)
    for _ in range(200):
        if b.hw.sd.close() == 0:
            break
        b.t += 0.01
    img = bytes(b.sd_image())
    blocks = _read_blocks(img)
    ticks = [r[0] for blk in blocks for r in blk["recs"]]
    # the firmware's truth: one record per control cycle, none lost on this run
    assert ticks == list(range(b.loop.ticks)) and b.hw.sd.lost == 0, seed
    assert [blk["seq"] for blk in blocks] == list(range(len(blocks)))
    assert blocks[-1]["flags"] & 8 and blocks[-1]["count"] == 0      # BF_END block
    rec_blocks = [i for i, blk in enumerate(blocks) if blk["count"]]
    return {"img": img, "blocks": blocks, "ticks": b.loop.ticks, "boot": boot, "seed": seed,
            "by_tick": {r[0]: r for blk in blocks for r in blk["recs"]},
            # a damaged block's records are counted exactly when intact blocks with records
            # lie on both sides of it: the first and last such block bound the exact range
            "lo": rec_blocks[0], "hi": rec_blocks[-1], "bench": b}


def _check(card, img, lost_blocks, expect):
    """Decode `img`; the output must be exactly the records outside the region blocks
    `lost_blocks` (indices into card["blocks"]), each once; `expect` = [(kind, card block,
    records or None, exact)] must be among the defects."""
    records, rep = logfmt.decode_card(img)
    ticks = [r[0] for r in records]
    want = sorted(r[0] for i, blk in enumerate(card["blocks"]) if i not in lost_blocks
                  for r in blk["recs"])
    info = "seed %d, defects: %s" % (card["seed"], [d.line() for d in rep.defects])
    assert len(ticks) == len(set(ticks)), "a record output twice; " + info
    assert sorted(ticks) == want, info
    assert all(tuple(r) == card["by_tick"][r[0]] for r in records), info
    assert rep.damaged() and rep.region == "card", info
    got = {(d.kind, d.block): d for d in rep.defects}
    for kind, block, n, exact in expect:
        assert (kind, block) in got, "%s at block %d not reported; %s" % (kind, block, info)
        d = got[(kind, block)]
        if n is not None and exact:
            assert d.records == n and d.exact, info
        elif n is not None:
            assert d.records is None or d.records >= n, info     # an upper bound
    return rep


def test_the_whole_card_decodes_with_no_false_damage(card, tmp_path, capsys):
    records, rep = logfmt.decode_card(card["img"])
    assert rep.region == "card" and rep.defects == [] and not rep.damaged()
    assert [r[0] for r in records] == list(range(card["ticks"]))
    assert any(line.startswith("parameter slot A") and "valid" in line for line in rep.card)
    # the log region alone gives the same records
    records2, rep2 = logfmt.decode_card(card["img"][LOG0 * B:])
    assert rep2.region == "log" and records2 == records and not rep2.damaged()
    p = tmp_path / "sd.img"
    p.write_bytes(card["img"])
    rc = main(["log", "summary", str(p)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "0 defect(s) in all" in out
    # the boot records: the ticks the bench ran before DriverHw reported the drives enabled
    assert "boot: %d record(s)" % card["boot"] in out


KINDS = ("bitflip", "zero", "dup_insert", "dup_over", "remove", "truncate", "tear")


@SETTINGS
@given(st.data())
def test_one_damage_is_found_counted_and_never_doubles_a_record(card, data):
    img = bytearray(card["img"])
    blocks = card["blocks"]
    n = len(blocks)                      # region blocks; the last one is the empty END block
    lo, hi = card["lo"], card["hi"]
    kind = data.draw(st.sampled_from(KINDS), label="kind")
    if kind == "bitflip":
        k = data.draw(st.integers(lo + 1, hi - 1), label="block")
        off = data.draw(st.integers(0, B - 1), label="byte")
        img[(LOG0 + k) * B + off] ^= 1 << data.draw(st.integers(0, 7), label="bit")
        _check(card, bytes(img), {k}, [("bad_block", LOG0 + k, blocks[k]["count"], True)])
    elif kind == "zero":
        k = data.draw(st.integers(lo + 1, hi - 1), label="block")
        img[(LOG0 + k) * B:(LOG0 + k + 1) * B] = bytes(B)
        _check(card, bytes(img), {k}, [("hole", LOG0 + k, blocks[k]["count"], True)])
    elif kind == "dup_insert":
        k = data.draw(st.integers(0, n - 1), label="block")
        at = (LOG0 + k + 1) * B
        img[at:at] = img[at - B:at]
        _check(card, bytes(img), set(), [("duplicate", LOG0 + k + 1, blocks[k]["count"], True)])
    elif kind == "dup_over":
        k = data.draw(st.integers(lo, hi - 2), label="block")
        at = (LOG0 + k + 1) * B
        img[at:at + B] = img[at - B:at]
        _check(card, bytes(img), {k + 1},
               [("duplicate", LOG0 + k + 1, blocks[k]["count"], True),
                ("missing", LOG0 + k + 2, blocks[k + 1]["count"], True)])
    elif kind == "remove":
        k = data.draw(st.integers(lo + 1, hi - 1), label="block")
        del img[(LOG0 + k) * B:(LOG0 + k + 1) * B]
        _check(card, bytes(img), {k}, [("missing", LOG0 + k, blocks[k]["count"], True)])
    elif kind == "truncate":
        p = data.draw(st.integers(LOG0 * B + 1, len(img) - 1), label="length")
        whole = p // B - LOG0                    # region blocks kept whole
        lost = set(range(whole, n))
        if p % B:
            expect = [("truncated", LOG0 + whole, None, False)]
        else:
            expect = [("no_end", LOG0 + whole - 1, None, False)]
        _check(card, bytes(img[:p]), lost, expect)
    else:  # tear: the last block written was cut by a power loss (the rest of it still erased)
        k = data.draw(st.integers(1, n - 2), label="block")
        cut = data.draw(st.integers(1, 507), label="cut")
        img = img[:(LOG0 + k + 1) * B]
        img[(LOG0 + k) * B + cut:(LOG0 + k + 1) * B] = b"\xff" * (B - cut)
        _check(card, bytes(img), set(range(k, n)),
               [("torn_final", LOG0 + k, blocks[k]["count"], False)])


@SETTINGS
@given(st.data())
def test_several_damages_lose_only_the_damaged_blocks(card, data):
    blocks = card["blocks"]
    # positions at least 3 blocks apart, applied from the highest down so that an insert or a
    # removal does not move a damage still to be applied
    slots = list(range(card["lo"] + 1, card["hi"] - 1, 4))
    picks = data.draw(st.lists(st.sampled_from(slots), min_size=2, max_size=5, unique=True),
                      label="blocks")
    img = bytearray(card["img"])
    lost = set()
    kinds = []
    for k in sorted(picks, reverse=True):
        kind = data.draw(st.sampled_from(("bitflip", "zero", "dup_insert", "dup_over",
                                          "remove")), label="kind")
        at = (LOG0 + k) * B
        if kind == "bitflip":
            img[at + data.draw(st.integers(0, B - 1))] ^= 0x80
            lost.add(k)
        elif kind == "zero":
            img[at:at + B] = bytes(B)
            lost.add(k)
        elif kind == "dup_insert":
            img[at + B:at + B] = img[at:at + B]
        elif kind == "dup_over":
            img[at + B:at + 2 * B] = img[at:at + B]
            lost.add(k + 1)
        else:
            del img[at:at + B]
            lost.add(k)
        kinds.append(kind)
    rep = _check(card, bytes(img), lost, [])
    want = {"bitflip": "bad_block", "zero": "hole", "dup_insert": "duplicate",
            "dup_over": "duplicate", "remove": "missing"}
    found = [d.kind for d in rep.defects]
    for kind in kinds:
        assert want[kind] in found
    # every lost record is counted, exactly: intact blocks surround each damage
    n_lost, exact = rep.records_lost_to_damage()
    assert exact and n_lost == sum(blocks[k]["count"] for k in lost)


def test_cli_refuses_a_damaged_card_unless_lenient(card, tmp_path, capsys):
    blocks = card["blocks"]
    k = len(blocks) // 2
    img = bytearray(card["img"])
    at = (LOG0 + k) * B
    img[at + B:at + B] = img[at:at + B]          # a duplicated block
    img[(LOG0 + 2) * B + 100] ^= 4               # a bit flip
    p = tmp_path / "bad.img"
    p.write_bytes(bytes(img))
    out_csv = tmp_path / "out.csv"
    rc = main(["log", "decode", str(p), "--csv", str(out_csv)])
    _out, err = capsys.readouterr()
    assert rc == 4 and not out_csv.exists()
    assert "block %d: duplicate" % (LOG0 + k + 1) in err
    assert "block %d: bad_block" % (LOG0 + 2) in err
    assert err.strip().splitlines()[-1].startswith("phoenix: error: ")
    rc = main(["log", "decode", str(p), "--csv", str(out_csv), "--lenient"])
    capsys.readouterr()
    assert rc == 4
    with open(out_csv) as f:
        rows = list(csv.reader(f))[1:]
    ticks = [int(r[0]) for r in rows]
    want = [t for i, blk in enumerate(blocks) if i != 2 for t in (r[0] for r in blk["recs"])]
    assert ticks == want            # each record once, in order; block 2's six are gone


def _dumps(card):
    """Independent read of the parameter-dump blocks (kind 1): after the 16-byte header,
    <HIiH param_seq, table CRC, tick, n, then n int32 values (docs/card-layout.md)."""
    out = []
    img = card["img"]
    for i, blk in enumerate(card["blocks"]):
        if blk["kind"] != 1:
            continue
        base = (LOG0 + i) * B
        pseq, crc, tick, n = struct.unpack_from("<HIiH", img, base + 16)
        values = list(struct.unpack_from("<%di" % n, img, base + 28))
        out.append((LOG0 + i, pseq, crc, tick, values))
    return out


def test_the_running_parameter_sets_are_on_the_card_and_in_the_summary(card, tmp_path, capsys):
    from firmware import params as P

    b = card["bench"]
    dumps = _dumps(card)
    boot_set = list(b.boot_values)
    pushed = list(boot_set)
    pushed[P.by_name("step_time_s")] = 1100        # 1.1 s in ms, the table's stored unit
    assert [d[1] for d in dumps] == [0, 1]
    assert dumps[0][4] == boot_set and dumps[1][4] == pushed
    for _blk, _seq, crc, _tick, values in dumps:
        # the protocol's table CRC: CRC-32 of the values as int32 little-endian in pid order
        assert crc == binascii.crc32(struct.pack("<%di" % len(values), *values)) & 0xFFFFFFFF
    # the records: param_seq 0 until the commit, 1 from then on, exactly once each
    pseq = [card["by_tick"][t][25] for t in range(card["ticks"])]
    switch = pseq.index(1)
    assert pseq == [0] * switch + [1] * (card["ticks"] - switch)
    records, rep = logfmt.decode_card(card["img"])
    assert sorted(rep.params) == [0, 1] and rep.params[1].values == pushed
    p = tmp_path / "sd.img"
    p.write_bytes(card["img"])
    assert main(["log", "summary", str(p)]) == 0
    out = capsys.readouterr()[0]
    assert ("parameters t 0.000-%.3f s (ticks 0..%d, %d records): param_seq 0, table CRC 0x%08x "
            "(dump in block %d)" % ((switch - 1) / 1000, switch - 1, switch, dumps[0][2],
                                    dumps[0][0])) in out
    assert "param_seq 1, table CRC 0x%08x (dump in block %d); changed: step_time_s 1.2 -> 1.1" \
        % (dumps[1][2], dumps[1][0]) in out
