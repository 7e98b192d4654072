# firmware/params.py under CPython (pytest) and both MicroPython ports (mp_runner).
# Expected values come from the seed (Table 4.2, Appendix A, Sections 2.3-2.4, 4.6, 4.8), the
# IEEE CRC-32 definition and MicroPython's block-device protocol, not from params.py itself.
import struct
from array import array

from firmware import params as P
from hil_bench.stand_ins.chips.ramdisk import RamBlockDev

# seed Table 4.2, typed from the dissertation: (name, minimum, maximum, unit)
SEED_TABLE_4_2 = (
    ("max_hip_extension_deg", 0, 10, "deg"),
    ("max_hip_flexion_deg", 20, 40, "deg"),
    ("stance_start_deg", 0, 20, "deg"),
    ("step_time_s", 0.9, 1.5, "s"),
    ("double_stance_pct", 5, 20, "%"),
    ("time_to_max_flexion_pct", 35, 60, "%"),
    ("walking_angle_deg", 0, 10, "deg"),
    ("standing_angle_deg", -5, 20, "deg"),
    ("seated_angle_deg", 85, 105, "deg"),
    ("bent_forward_angle_deg", 110, 135, "deg"),
)

ARCH_NAMES = ("pilot_height_m", "pilot_mass_kg", "thigh_length_m", "shank_length_m",
              "foot_length_m", "step_length_m", "front_ankle_flexion_deg", "torso_angle_deg",
              "knee_lock_lead_ms", "knee_unlock_lead_ms", "knee_lock_timeout_ms",
              "first_step_flexion_extra_deg", "transition_time_s")

STATES = ("seated", "seated_to_bent", "bent_forward", "bent_to_seated", "standing_up",
          "standing", "sitting_down", "first_step", "static_split_stance", "single_stance",
          "double_stance", "feet_together")
STATIC = ("seated", "bent_forward", "standing", "static_split_stance")  # seed Table 4.3


def _crc32_ref(data):
    # Bitwise IEEE 802.3 CRC-32 (reflected, poly 0xEDB88320, init/xorout 0xFFFFFFFF).
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xEDB88320 if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


def _with(changes):
    v = P.defaults()
    for name in changes:
        v[P.by_name(name)] = changes[name]
    return v


def _reasons(errs):
    d = {}
    for pid, r in errs:
        d[pid] = r
    return d


# --- the table ------------------------------------------------------------------------------

def test_table_shape_and_ids():
    assert len(P.TABLE) == P.N_PARAMS
    names = []
    for i in range(len(P.TABLE)):
        row = P.TABLE[i]
        assert len(row) == 8
        pid, name, unit, scale, lo, hi, default, meaning = row
        assert pid == i                       # pid is the index into a value array
        assert type(scale) is int and scale > 0
        for x in (lo, hi, default):
            assert type(x) is int and -(1 << 30) <= x < (1 << 30)
        assert lo <= hi
        if default == 0 and pid in P.DERIVED_IF_ZERO:
            pass
        else:
            assert lo <= default <= hi, name
        assert len(meaning) > 10 and "\n" not in meaning
        names.append(name)
        assert getattr(P, "P_" + name.upper()) == pid   # exported P_ constant agrees
    assert len(set(names)) == len(names)


def test_stable_ids():
    # Ids are a persistent contract (stored sets, BLE protocol): pin a few.
    assert P.P_MAX_HIP_EXTENSION_DEG == 0
    assert P.P_BENT_FORWARD_ANGLE_DEG == 9
    assert P.P_PILOT_HEIGHT_M == 10
    assert P.P_TRANSITION_TIME_S == 22
    assert P.P_KP_SEATED_SWING_NM_PER_DEG == 23
    assert P.P_KD_SEATED_TO_BENT_SWING_NMS_PER_DEG == 47
    assert P.N_PARAMS == 67
    assert P.P_KD_STANDING_SWING_NMS_PER_DEG == 63


def test_table_4_2_ranges_exactly_as_printed():
    for i in range(len(SEED_TABLE_4_2)):
        name, lo, hi, unit = SEED_TABLE_4_2[i]
        pid = P.by_name(name)
        assert pid == i, name                 # the table's order
        row = P.TABLE[pid]
        assert row[2] == unit
        assert abs(P.to_value(pid, row[4]) - lo) < 1e-9, name
        assert abs(P.to_value(pid, row[5]) - hi) < 1e-9, name


def test_architecture_names_present():
    for name in ARCH_NAMES:
        assert P.by_name(name) >= 0, name


def test_defaults_from_seed():
    v = P.defaults()
    assert isinstance(v, array) and len(v) == P.N_PARAMS
    assert P.validate(v) == []
    # Appendix A: height 1.75 m, mass 80.7 kg
    assert v[P.P_PILOT_HEIGHT_M] == 1750
    assert v[P.P_PILOT_MASS_KG] == 807
    # Section 4.6: 6 deg front ankle flexion, 6 deg torso angle; stance start = the Sec. 4.6
    # kinematics for them (17.82 deg; the seed's quoted 14.29 deg needs 0 deg of ankle, see
    # docs/gait.md contradiction 2); max hip extension 0 = exactly the kinematic heel strike
    # (the printed 0..10 deg is extension beyond it, docs/gait.md "Nodes")
    assert v[P.P_FRONT_ANKLE_FLEXION_DEG] == 6000
    assert v[P.P_TORSO_ANGLE_DEG] == 6000
    assert v[P.P_STANCE_START_DEG] == 17816
    assert v[P.P_MAX_HIP_EXTENSION_DEG] == 0
    # lengths derive from height by default (0), the lock lead covers the 100-200 ms clutch
    for pid in P.DERIVED_IF_ZERO:
        assert v[pid] == 0
    assert 100 <= v[P.P_KNEE_LOCK_LEAD_MS] <= 200
    # defaults() returns a fresh array each time
    v[0] = 12345
    assert P.defaults()[0] == P.TABLE[0][6]


def test_segment_lengths_appendix_a():
    v = P.defaults()
    # Table A.1 for 1.75 m: foot 0.2275, shank 0.4987(5), thigh 0.4287(5) m
    assert P.segment_length_mm(v, P.P_FOOT_LENGTH_M) in (227, 228)
    assert P.segment_length_mm(v, P.P_SHANK_LENGTH_M) in (498, 499)
    assert P.segment_length_mm(v, P.P_THIGH_LENGTH_M) in (428, 429)
    v[P.P_SHANK_LENGTH_M] = 450
    assert P.segment_length_mm(v, P.P_SHANK_LENGTH_M) == 450


def test_gain_rows():
    kp = [r for r in P.TABLE if r[1].startswith("kp_")]
    kd = [r for r in P.TABLE if r[1].startswith("kd_")]
    assert len(kp) == 24 and len(kd) == 20
    for s in range(12):
        for ri in range(2):
            role = ("swing", "stance")[ri]
            kpid = P.by_name("kp_%s_%s_nm_per_deg" % (STATES[s], role))
            assert kpid == P.KP_PID[2 * s + ri] == P.P_KP_BASE + 2 * s + ri
            kdid = P.by_name("kd_%s_%s_nms_per_deg" % (STATES[s], role))
            assert kdid == P.KD_PID[2 * s + ri]
            if STATES[s] in ("seated", "bent_forward"):
                assert kdid == -1            # the chair-side static states run P only (Sec. 4.4)
            else:
                assert kdid >= 0             # active states; the standing holds are damped
    for r in kp:
        assert r[3] == 1000 and r[4] >= 0 and r[5] <= P.KP_MAX_STORED and r[2] == "N*m/deg"
    for r in kd:
        assert r[3] == 1000 and r[4] >= 0 and r[5] <= P.KD_MAX_STORED and r[2] == "N*m*s/deg"
    # the rows are written out (a literal table, no rows made at import): the Kd rows follow the
    # active states in order from P_KD_BASE, and both roles of a state share their defaults
    active = [i for i in range(24) if STATES[i // 2] not in STATIC]
    assert [P.KD_PID[i] for i in active] == list(range(P.P_KD_BASE, P.P_KD_BASE + 16))
    standing = [i for i in range(24) if STATES[i // 2] in ("standing", "static_split_stance")]
    assert [P.KD_PID[i] for i in standing] == [63, 64, 65, 66]      # appended, ids are stable
    for s in range(12):
        assert P.TABLE[P.KP_PID[2 * s]][6] == P.TABLE[P.KP_PID[2 * s + 1]][6]
        if P.KD_PID[2 * s] >= 0:
            assert P.TABLE[P.KD_PID[2 * s]][6] == P.TABLE[P.KD_PID[2 * s + 1]][6]
    # 20 N*m/deg and 2 N*m*s/deg: far inside the controller's GAIN_MAX overflow bound
    # (docs/fixed-point.md), which the table must never exceed
    assert P.KP_MAX_STORED == 20000 and P.KD_MAX_STORED == 2000
    assert P.KP_MAX_STORED <= 100000 and P.KD_MAX_STORED <= 100000
    # static hold is looser than active tracking ("not tuned to forcefully hold the pilot")
    v = P.defaults()
    assert v[P.P_KP_STANDING_SWING_NM_PER_DEG] < v[P.P_KP_SINGLE_STANCE_SWING_NM_PER_DEG]


def test_gain_states_match_fsm():
    try:
        from firmware.control import fsm
    except ImportError:
        return  # module not there yet
    for s in range(12):
        assert fsm.STATE_NAMES[s] == P.GAIN_STATES[s]


# --- conversions ----------------------------------------------------------------------------

def test_by_name():
    assert P.by_name("max_hip_flexion_deg") == P.P_MAX_HIP_FLEXION_DEG
    assert P.by_name("no_such_parameter") == -1
    assert P.by_name(None) == -1
    assert P.by_name([1]) == -1


def test_to_from_value():
    assert P.from_value(P.P_STEP_TIME_S, 1.2) == 1200
    assert P.from_value(P.P_PILOT_MASS_KG, 80.7) == 807
    assert P.from_value(P.P_STANDING_ANGLE_DEG, -5) == -5000
    assert P.from_value(P.P_KD_SINGLE_STANCE_SWING_NMS_PER_DEG, 0.05) == 50
    # half away from zero (2.125 x 100 = 212.5 exactly in binary)
    assert P.from_value(P.P_DOUBLE_STANCE_PCT, 2.125) == 213
    assert P.from_value(P.P_DOUBLE_STANCE_PCT, -2.125) == -213
    for row in P.TABLE:
        for stored in (row[4], row[5], row[6]):
            assert P.from_value(row[0], P.to_value(row[0], stored)) == stored


# --- validation -----------------------------------------------------------------------------

def test_validate_bad_length_never_raises():
    for bad in (None, 5, 1.5, "x" * P.N_PARAMS, [], [0] * (P.N_PARAMS - 1),
                [0] * (P.N_PARAMS + 1), array("i", [0] * 3)):
        errs = P.validate(bad)
        if type(bad) is str:
            assert len(errs) == P.N_PARAMS   # right length, every element not an int
        else:
            assert errs == [(-1, P.R_BAD_LENGTH)], bad


def test_validate_non_int_elements():
    v = list(P.defaults())
    v[3] = 1.2
    v[5] = None
    v[7] = True
    assert P.validate(v) == [(3, P.R_UNKNOWN), (5, P.R_UNKNOWN), (7, P.R_UNKNOWN)]
    d = {}
    for i in range(P.N_PARAMS):
        d[i] = 0
    del d[4]
    d["extra"] = 0            # keep len() == N_PARAMS so element 4 is what fails
    assert _reasons(P.validate(d))[4] == P.R_UNKNOWN


def test_validate_bounds_inclusive():
    for row in P.TABLE:
        pid, lo, hi = row[0], row[4], row[5]
        for ok in (lo, hi):
            v = P.defaults()
            v[pid] = ok
            errs = _reasons(P.validate(v))
            assert pid not in errs or errs[pid] == P.R_INCONSISTENT, row[1]
        v = P.defaults()
        v[pid] = lo - 1
        if not (lo - 1 == 0 and pid in P.DERIVED_IF_ZERO):
            assert _reasons(P.validate(v)).get(pid) == P.R_BELOW_MIN, row[1]
        v[pid] = hi + 1
        assert _reasons(P.validate(v)).get(pid) == P.R_ABOVE_MAX, row[1]


def test_derived_if_zero_valid_set():
    for pid in P.DERIVED_IF_ZERO:
        lo, hi = P.TABLE[pid][4], P.TABLE[pid][5]
        for x, want in ((0, None), (lo, None), (hi, None), (1, P.R_BELOW_MIN),
                        (lo - 1, P.R_BELOW_MIN), (-1, P.R_BELOW_MIN), (hi + 1, P.R_ABOVE_MAX)):
            v = P.defaults()
            v[pid] = x
            assert _reasons(P.validate(v)).get(pid) == want, (pid, x)


def test_one_reason_per_value_sorted():
    v = P.defaults()
    for i in range(P.N_PARAMS):
        v[i] = -(1 << 29)
    errs = P.validate(v)
    pids = [e[0] for e in errs]
    assert pids == sorted(pids) and len(set(pids)) == len(pids)


def test_double_stance_must_outlast_knee_lock():
    # Seed Ch. 3 footnote: the clutch delay "is acceptable as long as the double stance period
    # is greater than that".  0.9 s x 5 % = 45 ms < 150 ms lock lead.
    v = _with({"step_time_s": 900, "double_stance_pct": 500, "knee_lock_lead_ms": 150})
    errs = _reasons(P.validate(v))
    assert errs == {P.P_STEP_TIME_S: P.R_INCONSISTENT, P.P_DOUBLE_STANCE_PCT: P.R_INCONSISTENT,
                    P.P_KNEE_LOCK_LEAD_MS: P.R_INCONSISTENT}
    # 1.5 s x 10 % = 150 ms: exactly enough
    assert P.validate(_with({"step_time_s": 1500, "double_stance_pct": 1000,
                             "knee_lock_lead_ms": 150})) == []
    assert P.validate(_with({"step_time_s": 1500, "double_stance_pct": 999,
                             "knee_lock_lead_ms": 150})) != []
    # a range error suppresses the cross check and is the only reason reported
    v = _with({"step_time_s": 800, "double_stance_pct": 500})
    assert P.validate(v) == [(P.P_STEP_TIME_S, P.R_BELOW_MIN)]


def test_knee_timeout_exceeds_leads():
    assert P.validate(_with({"knee_lock_timeout_ms": 200, "knee_lock_lead_ms": 150,
                             "knee_unlock_lead_ms": 150})) == []
    errs = _reasons(P.validate(_with({"knee_lock_timeout_ms": 200, "knee_unlock_lead_ms": 200})))
    assert errs.get(P.P_KNEE_LOCK_TIMEOUT_MS) == P.R_INCONSISTENT


def test_derived_lengths_must_fit_braces():
    # Seed Sec. 2.3: tibia 13.6-21.6 in.  A 2.00 m pilot's derived shank 0.57 m is too long.
    errs = _reasons(P.validate(_with({"pilot_height_m": 2000})))
    assert errs == {P.P_PILOT_HEIGHT_M: P.R_INCONSISTENT, P.P_SHANK_LENGTH_M: P.R_INCONSISTENT}
    assert P.validate(_with({"pilot_height_m": 2000, "shank_length_m": 549})) == []
    # 0.285 x 1.926 = 0.54891 m > 0.549? no: 548.91 mm fits; 1.927 m -> 549.195 mm does not
    assert P.validate(_with({"pilot_height_m": 1926})) == []
    assert P.validate(_with({"pilot_height_m": 1927})) != []
    # the shortest pilot: everything derived fits
    assert P.validate(_with({"pilot_height_m": 1400})) == []


# --- ParamSet -------------------------------------------------------------------------------

def test_paramset_stage_applies_valid_set():
    ps = P.ParamSet()
    assert list(ps.values) == list(P.defaults()) and ps.generation == 0
    new = _with({"step_time_s": 1200, "max_hip_flexion_deg": 30000})
    assert ps.stage(new) == []
    assert list(ps.values) == list(new) and ps.generation == 1
    new[P.P_STEP_TIME_S] = 1300          # the caller's array is copied, not aliased
    assert ps.values[P.P_STEP_TIME_S] == 1200


def test_paramset_stage_all_or_nothing():
    ps = P.ParamSet()
    before = list(ps.values)
    ref = ps.values
    bad = _with({"step_time_s": 1200, "max_hip_flexion_deg": 30000, "seated_angle_deg": 80000})
    errs = ps.stage(bad)
    assert errs == [(P.P_SEATED_ANGLE_DEG, P.R_BELOW_MIN)]
    assert list(ps.values) == before and ps.values is ref and ps.generation == 0
    for junk in (None, [0] * 5, [1.0] * P.N_PARAMS):
        assert ps.stage(junk) != []
        assert list(ps.values) == before
    # two valid stages in a row alternate buffers and keep the latest
    a = _with({"walking_angle_deg": 1000})
    b = _with({"walking_angle_deg": 2000})
    assert ps.stage(a) == [] and ps.stage(b) == []
    assert ps.values[P.P_WALKING_ANGLE_DEG] == 2000 and ps.generation == 2


# --- serialized form --------------------------------------------------------------------------

def test_crc_reference_check_value():
    assert _crc32_ref(b"123456789") == 0xCBF43926   # the CRC-32/ISO-HDLC check value


def test_serialize_layout():
    v = _with({"step_time_s": 1234})
    b = P.serialize(v)
    assert len(b) == 12 + 4 * P.N_PARAMS + 4 == P.SERIALIZED_LEN
    assert b[0:4] == b"PXPR"
    magic, version, count, table_id = struct.unpack_from("<4sHHI", b, 0)
    assert version == P.FORMAT_VERSION and count == P.N_PARAMS and table_id == P.TABLE_ID
    assert struct.unpack_from("<i", b, 12 + 4 * P.P_STEP_TIME_S)[0] == 1234
    assert struct.unpack_from("<i", b, 12 + 4 * P.P_STANDING_ANGLE_DEG)[0] == \
        v[P.P_STANDING_ANGLE_DEG]
    # trailer = IEEE CRC-32 of everything before it (independent bitwise reference)
    assert struct.unpack_from("<I", b, len(b) - 4)[0] == _crc32_ref(b[:-4])


def test_serialize_round_trip():
    v = _with({"pilot_height_m": 1600, "shank_length_m": 400, "standing_angle_deg": -4000})
    got, reason = P.deserialize(P.serialize(v))
    assert reason == P.R_OK and list(got) == list(v)
    got, reason = P.deserialize(bytearray(P.serialize(v)) + b"\x00\x00")  # trailing ignored
    assert reason == P.R_OK and list(got) == list(v)


def test_deserialize_rejects_every_single_byte_corruption():
    b = P.serialize(P.defaults())
    for i in range(len(b)):
        for x in (0x01, 0x80):
            bad = bytearray(b)
            bad[i] ^= x
            got, reason = P.deserialize(bad)
            assert got is None and reason != P.R_OK, (i, x)


def test_deserialize_reasons():
    b = P.serialize(P.defaults())
    assert P.deserialize(b[:-1]) == (None, P.R_BAD_LENGTH)
    assert P.deserialize(b"") == (None, P.R_BAD_LENGTH)
    assert P.deserialize(None) == (None, P.R_BAD_LENGTH)
    assert P.deserialize(b"XXXX" + b[4:]) == (None, P.R_BAD_VERSION)
    bad = bytearray(b)
    bad[20] ^= 0xFF
    assert P.deserialize(bad) == (None, P.R_BAD_CRC)

    def resealed(edit):
        buf = bytearray(b)
        edit(buf)
        struct.pack_into("<I", buf, len(buf) - 4, _crc32_ref(buf[:-4]))
        return buf

    def v2(buf):
        struct.pack_into("<H", buf, 4, P.FORMAT_VERSION + 1)
    assert P.deserialize(resealed(v2)) == (None, P.R_BAD_VERSION)

    def other_table(buf):
        struct.pack_into("<I", buf, 8, (P.TABLE_ID + 1) & 0xFFFFFFFF)
    assert P.deserialize(resealed(other_table)) == (None, P.R_BAD_VERSION)

    def out_of_range(buf):
        struct.pack_into("<i", buf, 12 + 4 * P.P_SEATED_ANGLE_DEG, 200000)
    assert P.deserialize(resealed(out_of_range)) == (None, P.R_ABOVE_MAX)

    # a well-formed set of another length (table grew/shrank): refused, not padded
    short = bytearray(struct.pack("<4sHHI", b"PXPR", P.FORMAT_VERSION, 3, P.TABLE_ID))
    short += struct.pack("<iii", 1, 2, 3)
    short += struct.pack("<I", _crc32_ref(short))
    assert P.deserialize(short) == (None, P.R_BAD_LENGTH)


# --- persistence ----------------------------------------------------------------------------

def _disk(first_block=0):
    return RamBlockDev(first_block + 2 * P.SLOT_BLOCKS + 1)


def test_store_blank_device_gives_defaults():
    for fill in (0xFF, 0x00):
        d = RamBlockDev(2 * P.SLOT_BLOCKS, fill=fill)
        values, source = P.ParamStore(d).load()
        assert source == "defaults" and list(values) == list(P.defaults())


def test_store_save_load_alternates():
    d = _disk()
    st = P.ParamStore(d)
    a = _with({"step_time_s": 1100})
    b = _with({"step_time_s": 1200})
    c = _with({"step_time_s": 1300})
    assert st.save(a) == 1 and st.source == "slot0"
    assert st.save(b) == 2 and st.source == "slot1"
    assert st.save(c) == 3 and st.source == "slot0"
    values, source = P.ParamStore(d).load()   # a fresh store: as after a reboot
    assert source == "slot0" and list(values) == list(c)
    # the older slot still holds b
    d.corrupt(P.SLOT_BLOCKS * 0 + 40)
    values, source = P.ParamStore(d).load()
    assert source == "slot1" and list(values) == list(b)


def test_store_respects_first_block():
    first = 3
    d = _disk(first)
    before = bytes(d.data)
    P.ParamStore(d, first).save(P.defaults())
    lo = first * 512
    hi = (first + 2 * P.SLOT_BLOCKS) * 512
    assert d.data[:lo] == before[:lo] and d.data[hi:] == before[hi:]
    assert d.data[lo:lo + 4] == b"PXSL"
    assert P.ParamStore(d, first).load()[1] == "slot0"
    assert P.ParamStore(d, 0).load()[1] == "defaults"


def test_store_rejects_invalid_and_small_devices():
    d = _disk()
    st = P.ParamStore(d)
    before = bytes(d.data)
    try:
        st.save(_with({"seated_angle_deg": 0}))
        assert False, "invalid set persisted"
    except ValueError:
        pass
    assert bytes(d.data) == before and d.writes == 0
    for bad in ((RamBlockDev(2 * P.SLOT_BLOCKS - 1), 0), (RamBlockDev(8), 5),
                (RamBlockDev(8, block_size=1024), 0)):
        try:
            P.ParamStore(bad[0], bad[1])
            assert False, "accepted an unusable device"
        except ValueError:
            pass


def test_store_corrupted_slots_rejected():
    d = _disk()
    st = P.ParamStore(d)
    a = _with({"walking_angle_deg": 1000})
    b = _with({"walking_angle_deg": 2000})
    st.save(a)
    st.save(b)                                # newest in slot 1
    base = P.SLOT_BLOCKS * 512
    rec_len = P.SLOT_RECORD_LEN
    img = bytes(d.data)
    for i in range(0, rec_len, 5):            # damage anywhere in the newest record
        d.data[:] = img
        d.corrupt(base + i, 0x10)
        values, source = P.ParamStore(d).load()
        assert source == "slot0" and list(values) == list(a), i
    d.data[:] = img
    d.corrupt(5)
    d.corrupt(base + 5)
    st2 = P.ParamStore(d)
    assert st2.load()[1] == "defaults"
    assert st2.slot_reasons == [P.R_BAD_CRC, P.R_BAD_CRC]


def test_store_recovers_after_cut():
    d = _disk()
    P.ParamStore(d).save(_with({"walking_angle_deg": 1000}))
    d.write_budget = 100
    try:
        P.ParamStore(d).save(_with({"walking_angle_deg": 2000}))
        assert False, "cut write reported success"
    except OSError:
        pass
    d.write_budget = -1
    st = P.ParamStore(d)
    assert st.load()[0][P.P_WALKING_ANGLE_DEG] == 1000
    st.save(_with({"walking_angle_deg": 3000}))   # goes to the torn slot, not over the good one
    assert st.source == "slot1"
    assert P.ParamStore(d).load()[0][P.P_WALKING_ANGLE_DEG] == 3000


def torn_write_case(k, prev_writes=2):
    """Save A, B (B newest), then cut the save of C after k bytes.  Returns (loaded values,
    source, A, B, C, index of the last byte of the slot record (the CRC-covered part; the zero
    padding after it carries nothing) where the old slot image and C's differ).
    Shared with tests/host (exhaustive over k)."""
    a = _with({"step_time_s": 1100, "walking_angle_deg": 1000})
    b = _with({"step_time_s": 1200, "walking_angle_deg": 2000})
    c = _with({"step_time_s": 1300, "walking_angle_deg": 3000,
               "kd_feet_together_stance_nms_per_deg": 77})
    d = _disk()
    st = P.ParamStore(d)
    if prev_writes >= 1:
        st.save(a)
    if prev_writes >= 2:
        st.save(b)
    # which slot C goes to and what its complete image would be
    target = 0 if prev_writes != 1 else 1
    lo = target * P.SLOT_BLOCKS * 512
    hi = lo + P.SLOT_BLOCKS * 512
    old_img = bytes(d.data[lo:hi])
    probe = RamBlockDev(len(d.data) // 512)
    probe.data[:] = d.data
    P.ParamStore(probe).save(c)
    new_img = bytes(probe.data[lo:hi])
    last_diff = -1
    assert P.SLOT_RECORD_LEN == 8 + P.SERIALIZED_LEN + 4
    for i in range(P.SLOT_RECORD_LEN):
        if new_img[i] != old_img[i]:
            last_diff = i
    d.write_budget = k
    try:
        P.ParamStore(d).save(c)
    except OSError:
        pass
    d.write_budget = -1
    values, source = P.ParamStore(d).load()   # reboot
    return values, source, a, b, c, last_diff


def check_torn(k, prev_writes=2):
    values, source, a, b, c, last_diff = torn_write_case(k, prev_writes)
    prev = (None, a, b)[prev_writes]
    if k <= last_diff:
        # the new image is not complete: the previous set must come back intact
        if prev is None:
            assert source == "defaults", k
        else:
            assert list(values) == list(prev), k
    else:
        assert list(values) == list(c), k


def test_torn_write_sampled():
    slot = P.SLOT_BLOCKS * 512
    ks = list(range(0, slot + 1, 37)) + [1, 4, 8, 12, 20, 8 + P.SERIALIZED_LEN,
                                         8 + P.SERIALIZED_LEN + 3, 8 + P.SERIALIZED_LEN + 4,
                                         slot - 1, slot]
    for k in ks:
        check_torn(k, 2)
    for k in (0, 5, 100, 280, slot):
        check_torn(k, 1)
        check_torn(k, 0)


def test_seq_newer_wraps():
    assert P.seq_newer(2, 1) and not P.seq_newer(1, 2) and not P.seq_newer(5, 5)
    assert P.seq_newer(1, 0x3FFFFFFF)        # the wrap still orders correctly


def test_store_read_error_falls_back():
    d = _disk()
    P.ParamStore(d).save(_with({"walking_angle_deg": 1000}))

    class Broken(RamBlockDev):
        def readblocks(self, n, buf, offset=0):
            raise OSError(5)
    b = Broken(len(d.data) // 512)
    b.data[:] = d.data
    values, source = P.ParamStore(b).load()
    assert source == "defaults" and list(values) == list(P.defaults())
    got, reason = P.deserialize("x" * 400)   # a str: MicroPython even lends it as a buffer
    assert got is None and reason != P.R_OK
