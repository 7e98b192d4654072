"""docs/parameters.md says what the table says (issue 11 item 11: the prose had defaults
10 / 14.29 / 1.0 and gain ranges 0-5 / 0-0.5 where the table and the device had 0 / 17.816 / 1.2
and 0-20 / 0-2).  Read from the page's text, not from the generator."""
import binascii
import pathlib
import re

from firmware import params as P

ROOT = pathlib.Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "parameters.md").read_text(encoding="utf-8")


def _doc_rows():
    """pid -> (name, unit as printed, scale, min, max, default) from the page's table."""
    rows = {}
    for m in re.finditer(r"^\| (\d+) \| `(\w+)` \| ([^|]+) \| (\d+) \| ([^|]+) \| ([^|]+) \| ([^|]+) \|",
                         DOC, re.M):
        rows[int(m.group(1))] = (m.group(2), m.group(3).strip(), int(m.group(4)),
                                 m.group(5).strip(), m.group(6).strip(), m.group(7).strip())
    return rows


def test_every_default_the_prose_quotes_is_the_tables():
    rows = {name: (pid, d) for pid, (name, _u, _s, _lo, _hi, d) in _doc_rows().items()}
    prose = DOC[DOC.index("## Where each group comes from"):]
    quoted = [(n, v) for n, v in re.findall(r"`(\w+)` = ([-\d.]+)", prose) if n in rows]
    assert len(quoted) >= 15
    for name, value in quoted:
        pid, table_default = rows[name]
        assert float(value) == float(table_default), name
        assert P.from_value(pid, float(value)) == P.TABLE[pid][6], name   # and the device's
    for name, pair in re.findall(r"`(\w+)` / `\w+` = ([\d.]+ / [\d.]+)", prose):
        assert float(pair.split("/")[0]) == float(rows[name][1])


def test_the_gain_ranges_the_prose_quotes_are_the_tables():
    m = re.search(r"Kp 0–([\d.]+) N·m/deg.*?Kd 0–([\d.]+) N·m·s/deg", DOC, re.S)
    kp_hi = {r[4] for pid, r in _doc_rows().items() if r[0].startswith("kp_")}
    kd_hi = {r[4] for pid, r in _doc_rows().items() if r[0].startswith("kd_")}
    assert kp_hi == {m.group(1)} and kd_hi == {m.group(2)}
    assert float(m.group(1)) * 1000 == P.KP_MAX_STORED and float(m.group(2)) * 1000 == P.KD_MAX_STORED


def test_table_id_recomputed_from_the_page_as_the_icd_defines_it():
    rows = _doc_rows()
    assert sorted(rows) == list(range(P.N_PARAMS))
    text = ";".join("%d %s %s %d" % (pid, rows[pid][0], rows[pid][1].replace("·", "*"),
                                      rows[pid][2]) for pid in sorted(rows))
    tid = binascii.crc32(text.encode("ascii")) & 0xFFFFFFFF
    assert tid == P.TABLE_ID
    assert "`0x%08X`" % tid in DOC
    assert "`0x%08X`" % tid in (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
