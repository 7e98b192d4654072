"""Property tests of firmware/params.py (CPython + hypothesis).

References that params.py did not produce: zlib.crc32 (IEEE CRC-32), the seed's Table 4.2 as it
appears in the dissertation text, and the exhaustive torn-write rule (the previous set survives
any cut until every differing byte of the new record is written).
"""
import pathlib
import struct
import subprocess
import sys
import zlib
from array import array

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from firmware import params as P

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "firmware"))
from hil_bench.stand_ins.chips import ramdisk  # noqa: E402
import test_params as fw  # noqa: E402  (shares torn_write_case / check_torn)

SEED = ROOT.parent / "shared" / "seed" / "000_5fca53335b88f01c.txt"
N = P.N_PARAMS
FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _in_range(row):
    pid, lo, hi = row[0], row[4], row[5]
    s = st.integers(lo, hi)
    if pid in P.DERIVED_IF_ZERO:
        s = st.one_of(st.just(0), s)
    return s


in_range_sets = st.tuples(*[_in_range(r) for r in P.TABLE]).map(lambda t: array("i", t))


def _repair(v):
    # Nudge an in-range set into satisfying the three cross rules, keeping most of its spread.
    lead = v[P.P_KNEE_LOCK_LEAD_MS]
    step = v[P.P_STEP_TIME_S]
    if step * v[P.P_DOUBLE_STANCE_PCT] < lead * 10000:
        v[P.P_DOUBLE_STANCE_PCT] = min(2000, -(-lead * 10000 // step))
        v[P.P_KNEE_LOCK_LEAD_MS] = min(lead, step * v[P.P_DOUBLE_STANCE_PCT] // 10000)
    v[P.P_KNEE_LOCK_TIMEOUT_MS] = max(v[P.P_KNEE_LOCK_TIMEOUT_MS],
                                      max(v[P.P_KNEE_LOCK_LEAD_MS], v[P.P_KNEE_UNLOCK_LEAD_MS]) + 1)
    if v[P.P_SHANK_LENGTH_M] == 0 and v[P.P_PILOT_HEIGHT_M] * 285 > 549000:
        v[P.P_SHANK_LENGTH_M] = 549
    return v


valid_sets = in_range_sets.map(_repair).filter(lambda v: P.validate(v) == [])
anything = st.one_of(st.integers(), st.floats(allow_nan=True), st.none(), st.text(max_size=3),
                     st.booleans(), st.binary(max_size=3))


def _check_shape(errs):
    assert isinstance(errs, list)
    pids = [p for p, _ in errs]
    assert pids == sorted(pids) and len(set(pids)) == len(pids)
    for pid, r in errs:
        assert r in (P.R_UNKNOWN, P.R_BELOW_MIN, P.R_ABOVE_MAX, P.R_INCONSISTENT, P.R_BAD_LENGTH)
        assert pid == -1 if r == P.R_BAD_LENGTH else 0 <= pid < N


# --- validate -------------------------------------------------------------------------------

@FAST
@given(st.lists(st.integers(), max_size=N + 5))
def test_validate_never_raises_on_int_lists(vals):
    errs = P.validate(vals)
    _check_shape(errs)
    if len(vals) != N:
        assert errs == [(-1, P.R_BAD_LENGTH)]


@FAST
@given(st.lists(st.integers(-(1 << 40), 1 << 40), min_size=N, max_size=N))
def test_validate_range_reasons_agree_with_table(vals):
    errs = dict(P.validate(vals))
    for row in P.TABLE:
        pid, lo, hi = row[0], row[4], row[5]
        v = vals[pid]
        in_range = lo <= v <= hi or (v == 0 and pid in P.DERIVED_IF_ZERO)
        if in_range:
            assert errs.get(pid) in (None, P.R_INCONSISTENT)
        else:
            assert errs.get(pid) == (P.R_BELOW_MIN if v < lo else P.R_ABOVE_MAX)


@FAST
@given(st.one_of(anything, st.lists(anything, max_size=N + 2),
                 st.lists(anything, min_size=N, max_size=N), st.dictionaries(st.integers(), anything)))
def test_validate_never_raises_on_anything(obj):
    _check_shape(P.validate(obj))


@FAST
@given(in_range_sets)
def test_in_range_sets_fail_only_cross_rules(v):
    for _, r in P.validate(v):
        assert r == P.R_INCONSISTENT


@FAST
@given(in_range_sets)
def test_cross_rules_match_independent_statement(v):
    # The three rules of docs/parameters.md, restated in floats from the documented formulas.
    step_s = v[P.P_STEP_TIME_S] / 1000
    ds_ms = step_s * 1000 * (v[P.P_DOUBLE_STANCE_PCT] / 100) / 100
    want = set()
    if ds_ms < v[P.P_KNEE_LOCK_LEAD_MS] - 1e-9:
        want |= {P.P_STEP_TIME_S, P.P_DOUBLE_STANCE_PCT, P.P_KNEE_LOCK_LEAD_MS}
    t = v[P.P_KNEE_LOCK_TIMEOUT_MS]
    if t <= v[P.P_KNEE_LOCK_LEAD_MS] or t <= v[P.P_KNEE_UNLOCK_LEAD_MS]:
        want |= {P.P_KNEE_LOCK_TIMEOUT_MS, P.P_KNEE_LOCK_LEAD_MS, P.P_KNEE_UNLOCK_LEAD_MS}
    h = v[P.P_PILOT_HEIGHT_M] / 1000
    for pid, prop, lo_m, hi_m in ((P.P_THIGH_LENGTH_M, 0.245, 0.323, 0.508),
                                  (P.P_SHANK_LENGTH_M, 0.285, 0.345, 0.549),
                                  (P.P_FOOT_LENGTH_M, 0.13, 0.150, 0.320)):
        if v[pid] == 0 and not (lo_m - 1e-9 <= prop * h <= hi_m + 1e-9):
            want |= {pid, P.P_PILOT_HEIGHT_M}
    assert {p for p, _ in P.validate(v)} == want


# --- ParamSet -------------------------------------------------------------------------------

@FAST
@given(st.lists(st.one_of(in_range_sets, st.lists(st.integers(-(1 << 31), (1 << 31) - 1),
                                                   min_size=N, max_size=N)), max_size=6))
def test_stage_all_or_nothing(candidates):
    ps = P.ParamSet()
    expect = list(ps.values)
    gen = 0
    for c in candidates:
        errs = ps.stage(c)
        if P.validate(c) == []:
            assert errs == []
            expect = list(c)
            gen += 1
        else:
            assert errs == P.validate(c)
        assert list(ps.values) == expect and ps.generation == gen
        assert P.validate(ps.values) == []


# --- serialized form --------------------------------------------------------------------------

@FAST
@given(valid_sets)
def test_round_trip_and_zlib_crc(v):
    b = P.serialize(v)
    assert struct.unpack_from("<I", b, len(b) - 4)[0] == zlib.crc32(b[:-4])
    got, reason = P.deserialize(b)
    assert reason == P.R_OK and list(got) == list(v)


@FAST
@given(valid_sets, st.data())
def test_any_single_byte_corruption_rejected(v, data):
    b = bytearray(P.serialize(v))
    i = data.draw(st.integers(0, len(b) - 1))
    b[i] ^= data.draw(st.integers(1, 255))
    got, reason = P.deserialize(b)
    assert got is None and reason != P.R_OK


@FAST
@given(st.binary(max_size=P.SERIALIZED_LEN + 8))
def test_deserialize_never_raises_on_garbage(b):
    got, reason = P.deserialize(b)
    assert (got is None) == (reason != P.R_OK)


def test_every_single_byte_corruption_exhaustive():
    b = P.serialize(P.defaults())
    for i in range(len(b)):
        for x in range(1, 256):
            bad = bytearray(b)
            bad[i] ^= x
            assert P.deserialize(bad)[0] is None, (i, x)


# --- persistence ----------------------------------------------------------------------------

@pytest.mark.parametrize("prev_writes", [0, 1, 2])
def test_torn_write_every_byte(prev_writes):
    for k in range(P.SLOT_BYTES + 1):
        fw.check_torn(k, prev_writes)


@FAST
@given(st.lists(valid_sets, min_size=1, max_size=5), st.integers(0, P.SLOT_BYTES),
       st.integers(0, 4))
def test_random_save_sequences_with_a_cut(sets, k, first_block):
    d = ramdisk.RamBlockDev(first_block + 2 * P.SLOT_BLOCKS)
    store = P.ParamStore(d, first_block)
    for s in sets[:-1]:
        store.save(s)
    previous = list(sets[-2]) if len(sets) > 1 else None
    d.write_budget = k
    cut = False
    try:
        P.ParamStore(d, first_block).save(sets[-1])
    except OSError:
        cut = True
    d.write_budget = -1
    values, source = P.ParamStore(d, first_block).load()
    if not cut:
        assert list(values) == list(sets[-1])
    elif previous is None:
        assert source == "defaults" or list(values) == list(sets[-1])
    else:
        assert list(values) in (previous, list(sets[-1]))


@FAST
@given(valid_sets, valid_sets, st.integers(0, P.SLOT_RECORD_LEN - 1), st.integers(1, 255))
def test_corrupted_newest_slot_falls_back(a, b, i, x):
    d = ramdisk.RamBlockDev(2 * P.SLOT_BLOCKS)
    store = P.ParamStore(d)
    store.save(a)
    store.save(b)                               # slot 1 is newest
    d.corrupt(P.SLOT_BYTES + i, x)
    values, source = P.ParamStore(d).load()
    assert source == "slot0" and list(values) == list(a)


# --- seed and docs ----------------------------------------------------------------------------

@pytest.mark.skipif(not SEED.exists(), reason="seed text not present")
def test_table_4_2_matches_seed_text():
    lines = SEED.read_text(encoding="utf-8").splitlines()
    start = lines.index("Parameter\tMinimum\tMaximum\tUnit")
    rows = lines[start + 1:start + 11]
    units = {"Degrees": "deg", "Seconds": "s", "Percent": "%"}
    for pid, line in enumerate(rows):
        label, lo, hi, unit = line.split("\t")
        row = P.TABLE[pid]
        assert row[2] == units[unit], label
        assert P.to_value(pid, row[4]) == pytest.approx(float(lo)), label
        assert P.to_value(pid, row[5]) == pytest.approx(float(hi)), label


def test_parameters_doc_is_current():
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_param_doc.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
