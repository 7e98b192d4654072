"""Issue 4's must-show: the default scenario on the DYNAMIC plant (one run, module scope).

The figures come from `report.json` (hil_bench/run.py) and are compared with what the seed's
Chapter 6 reports for the Phoenix (docs/bench.md): continuous steps of about one second, the
stance knee locked through single stance, the swing knee peaking near the swing hip's peak
velocity, the stance hip near-linear in single stance, the pilot's share bounded and reported.
Runs in ~20-60 s of wall time (the dynamic plant at ~1-2x real time); it is part of `make test`.
"""

import os

import pytest

from firmware.control import fsm as F
from hil_bench import run as R
from hil_bench import scenario as S

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT = os.path.join(HERE, "..", "..", "hil_bench", "scenarios", "default.toml")


@pytest.fixture(scope="module")
def rep(tmp_path_factory):
    sc = S.load(DEFAULT)
    assert sc.plant == "dynamic"
    out = str(tmp_path_factory.mktemp("walk"))
    r = R.run(sc, plant="dynamic", quiet=True, out=out)
    r["_out"] = out
    return r


def test_all_twelve_states_visited_and_back_in_the_chair(rep):
    assert set(F.STATE_NAMES[:12]) <= set(rep["fsm"]["visited"]), rep["fsm"]["visited"]
    assert "fault" not in rep["fsm"]["visited"], rep["faults"]
    assert rep["fsm"]["final_state"] == "seated"
    assert rep["fsm"]["faults"] == 0


def test_ten_steps_without_a_fall(rep):
    g = rep["gait"]
    assert g["steps"] >= 10
    assert g["falls"] == 0, g["fall"]


def test_walking_resembles_the_seeds_chapter_6(rep):
    c = rep["gait"]["chapter6"]
    assert c["n_single_stance"] >= 10
    # Sec. 6.1: "This reduced the step time down to about 1 second for continuous walking".
    # The default step is 1.2 s (double stance must outlast the clutch's unlock + relock,
    # docs/bench.md section 6) and the FSM waits a few tens of ms for the relock confirmation,
    # and at the step ends for the feet (fsm.CONTACT_WAIT_MS, LIFT_WAIT_MS: docs/fsm.md).
    assert 0.9 <= c["step_period_s"]["min"]
    assert c["step_period_s"]["max"] <= 1.2 + (F.CONTACT_WAIT_MS + F.LIFT_WAIT_MS) / 1000.0
    # Fig. 6.4: "The stance knee is locked throughout the entire single stance phase"; locked
    # to flexion it may only extend
    assert c["stance_knee_locked_fraction"] == 1.0
    assert c["stance_knee_max_flexion_gain_deg"] < 1.0
    # Fig. 6.4: "The swing knee peaks around the point of maximum velocity for the swing hip"
    # (the pendular swing of Sec. 4.1): within a quarter of the 1 s step, on average within 0.2 s
    lag = c["swing_knee_peak_after_hip_peak_velocity_ms"]
    assert -250 <= lag["min"] and lag["max"] <= 250 and abs(lag["mean"]) <= 200
    assert c["swing_knee_peak_deg"]["min"] > 30.0     # the knee does flex for toe clearance
    # Fig. 6.3: "The stance hip angle ... is roughly linear in single stance"
    assert c["stance_hip_linear_r2"]["min"] >= 0.85 and c["stance_hip_linear_r2"]["mean"] >= 0.9


def test_pilot_share_is_bounded_measured_and_reported(rep):
    p = rep["pilot"]
    d = p["detail"]
    b = d["bounds"]
    assert p["crutch_impulse_bw_s"] > 0 and p["torso_torque_rms_nm"] > 0
    # |F| <= hypot(Fz max, Fx max): the crutch is never more than the documented strut
    assert d["crutch_peak_bw"] <= (b["crutch_fz_max_bw"] ** 2 + b["crutch_fx_max_bw"] ** 2) ** 0.5 + 1e-9
    assert d["torso_torque_peak_nm"] <= b["torso_torque_max_nm"] + 1e-9
    assert b["crutch_fz_max_bw"] <= 0.5 and b["crutch_fx_max_bw"] <= 0.2
    assert b["torso_torque_max_nm"] <= 40.0


def test_no_loaded_swing_knee_unlocks(rep):
    # hil_bench/metrics.py: a clutch letting go while its knee carries > 0.25 BW; sitting down,
    # where the seed unlocks both loaded knees on purpose, is counted separately.  The swing
    # knee (first step, single stance) is what the knee gate protects (docs/fsm.md "Unlock gate")
    # Since issue 14 (docs/gait.md s.13) the front knee stays locked through double stance and
    # single stance starts only once the back foot is up: no loaded release in double stance or
    # in continuous walking.  The two starts from rest (first step out of standing, single
    # stance out of static split stance) wait for evidence since the seventh session, and still
    # can, rarely (docs/bench.md s.8): issue 14 open.
    ev = rep["gait"]["loaded_knee_unlock_events"]
    assert not [e for e in ev if e["state"] == "double_stance"], ev
    walking = [e for e in ev if e["state"] in ("first_step", "single_stance")
               and e["after"] not in ("standing", "static_split_stance")]
    assert not walking, ev


@pytest.mark.xfail(strict=False, reason="issue 14 open: a swing knee can still be released under "
                   "load at the two starts from rest, the first step out of standing and single "
                   "stance out of static split stance (3 in the 50-run campaign, docs/bench.md "
                   "section 8)")
def test_no_loaded_knee_unlocks_at_all(rep):
    assert rep["gait"]["loaded_knee_unlocks"] == 0, rep["gait"]["loaded_knee_unlock_events"]


def test_log_complete(rep):
    # the 96-block ring (576 ms) rides out the twin's back-to-back 20-250 ms card stalls
    assert rep["log"]["lost"] == 0
    assert rep["log"]["records"] == rep["ticks"]
    assert rep["log"]["error"] is None


def test_the_card_decodes_clean_and_agrees_with_the_report(rep):
    """out/sd.img is the whole card: the decoder finds no damage (the parameter slots and key
    record are not log blocks), and the report's state transitions fall on the ticks where the
    log's state changes, at tick / 1000 s (one time convention, docs/card-layout.md 5.2)."""
    from host_tools import log_cmd

    arr, lrep = log_cmd.read_image(os.path.join(rep["_out"], "sd.img"))
    assert lrep.region == "card" and not lrep.damaged(), [d.line() for d in lrep.defects]
    assert len(arr) == rep["ticks"]
    t = log_cmd.timebase(arr["tick"])
    segs = log_cmd.segments(arr["state"])
    from_log = [[round(float(t[a]), 3), F.STATE_NAMES[segs[i - 1][2]], F.STATE_NAMES[s]]
                for i, (a, _b, s) in enumerate(segs) if i]
    assert from_log == rep["fsm"]["transitions"]
    # the boot records (drives not yet enabled) are counted apart, so the summary's worst
    # tracking error is a real one, not the 90 deg seated angle against a 0 reference
    s = log_cmd.summarize(arr, lrep)
    assert s["boot"]["records"] > 0 and s["tracking"]["l"]["max_abs"] < 45.0
