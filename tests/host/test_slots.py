"""The tick's slot schedule (firmware/hw.py SLOTS, docs/performance.md §10): the table in the
docs is the table in the code, and on the drivers stack each slow device is addressed only in
its own slots, no tick addresses two slow groups, and the hip loop's devices every tick.

Independent of the code under test: which chip a tick talks to is counted at the chip stubs'
chip selects (hil_bench/stand_ins/chips), not taken from hw.py's own bookkeeping."""
import pathlib
import re

from firmware import hw as HW
from firmware.control import controller as C
from firmware.control import loop as L
from hil_bench.stand_ins.stub_hw import StubSession
from hil_bench.stand_ins.scripted_pilot import ANY
from firmware.control import fsm as F

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "performance.md"

# seated -> bent forward -> stand up -> first step -> walking: chair, transition, static and
# walking ticks, clutch moves, IMU packets
SESSION = (
    (F.SEATED, 100, L.EV_FWD_PRESS, 0),
    (ANY, 50, L.EV_FWD_RELEASE, 0),
    (F.BENT_FORWARD, 100, L.EV_FWD_PRESS, 0),
    (ANY, 50, L.EV_FWD_RELEASE, 0),
    (F.STANDING, 200, L.EV_FWD_PRESS, 0),
    (ANY, 50, L.EV_FWD_RELEASE, 0),
    (F.STATIC_SPLIT_STANCE, 200, L.EV_FWD_PRESS, 0),
    (F.SINGLE_STANCE, 0, L.EV_FWD_RELEASE, 2),
    (F.STATIC_SPLIT_STANCE, 100, 0, 0),
)


def _doc_table():
    """slot -> (work, rate Hz) from the slot table of docs/performance.md §10."""
    rows = {}
    text = DOC.read_text()
    sec = text[text.index("### 10.1 Slot table"):]
    sec = sec[:sec.index("\n### ", 5)]
    for line in sec.splitlines():
        m = re.match(r"\|\s*([0-9, ]+)\s*\|\s*`(\w+)`\s*\|[^|]*\|\s*(\d+)\s*Hz", line)
        if m:
            for s in m.group(1).split(","):
                rows[int(s)] = (m.group(2), int(m.group(3)))
    return rows


def test_doc_table_is_the_code_table():
    rows = _doc_table()
    assert sorted(rows) == list(range(HW.SLOT_FRAME))
    per_work = {}
    for slot, work in HW.SLOTS:
        assert rows[slot][0] == work
        per_work[work] = per_work.get(work, 0) + 1
    for slot, (work, rate) in rows.items():
        # the rate column says how often the work runs: its slots per 10-tick frame
        assert rate == per_work[work] * 1000 // HW.SLOT_FRAME, (slot, work, rate)


def test_controller_io_copies_in_loop():
    assert (L._IO_LEG, L._IO_KP, L._IO_KD, L._IO_REF, L._IO_VREF, L._IO_MEAS, L._IO_VMEAS,
            L._IO_FLAGS) == (C.IO_LEG, C.IO_KP, C.IO_KD, C.IO_REF, C.IO_VREF, C.IO_MEAS,
                             C.IO_VMEAS, C.IO_FLAGS)


class _Sel:
    """Counts chip selects of one stub device."""

    def __init__(self, dev):
        self.n = 0
        orig = dev.on_select

        def on_select():
            self.n += 1
            return orig()
        dev.on_select = on_select


def test_each_slow_device_only_in_its_slots_and_one_slot_per_tick():
    s = StubSession(session=SESSION)
    b = s.board
    hw = s.hw
    enc = [_Sel(d) for d in b.enc]
    imu = _Sel(b.imu)
    stp = [_Sel(d) for d in b.stp]
    seen = {k: set() for k in ("imu", "knee_enc_l", "knee_enc_r", "clutch_l", "clutch_r",
                               "hip_diag")}
    ticks = 0
    moving_ticks = 0
    while not s.pilot.done and ticks < 20000:
        before = [e.n for e in enc] + [imu.n] + [k.n for k in stp]
        st0 = [hw.knees[leg].lock_state for leg in range(2)]
        s.step()
        slot = hw._slot
        after = [e.n for e in enc] + [imu.n] + [k.n for k in stp]
        d = [a - b_ for a, b_ in zip(after, before)]
        # the hip loop: both hip encoders every tick
        assert d[0] >= 1 and d[1] >= 1, ticks
        groups = []
        if d[4]:
            groups.append("imu")
        if d[0] > 1 or d[1] > 1:
            # a hip encoder's interleaved DIAG read: two frames more in this tick (10.13)
            groups.append("hip_diag")
        if d[2]:
            groups.append("knee_enc_l")
        if d[3]:
            groups.append("knee_enc_r")
        for leg, name in ((0, "clutch_l"), (1, "clutch_r")):
            # a clutch at rest before and after the tick is polled in its slot only (a moving
            # one every tick; a lock / unlock command changes its state)
            st = hw.knees[leg].lock_state
            if st0[leg] in (HW._STP_LOCKED, HW._STP_UNLOCKED) and st == st0[leg]:
                if d[5 + leg]:
                    groups.append(name)
            else:
                moving_ticks += 1
        for g in groups:
            seen[g].add(slot)
        assert len(groups) <= 1, (ticks, slot, groups)
        ticks += 1
    table = {}
    for slot, work in HW.SLOTS:
        table.setdefault(work, set()).add(slot)
    for g in seen:
        assert seen[g] and seen[g] <= table[g], (g, seen[g], table[g])
    assert moving_ticks > 100          # the session did move the clutches
