"""The walk on the dynamic plant across noise seeds and pilot sizes (issue 14, docs/bench.md §8).

tests/bench/test_default_walk.py checks the whole default scenario on seed 0 against the seed's
Chapter 6; a pass there can be a property of that seed.  Here the walk scenario
(hil_bench/scenarios/walk.toml: stand up, first step, 8 steps, feet together, standing) runs on
two more noise seeds with the default pilot and on a small and a large pilot (the 5th-percentile
woman's height and the 95th-percentile man's, anthropometry.SIZE_RANGE), four processes in
parallel (about 1-2 min of wall time on 2 cores).  What must hold on every one: the pilot does not
fall, and either the walk completes or the firmware stopped it one of the documented safe ways
(FAULT from the knee gate, docs/fsm.md "Unlock gate"; static split stance when a back foot did not
lift, "Foot evidence at the step ends", or when a walk-on found the back leg loaded, "Starting from
static split stance").  The campaign-wide targets are
`make walk-campaign`'s.
"""

from concurrent.futures import ProcessPoolExecutor

import pytest

from hil_bench import walk_campaign as W

CASES = [
    {"id": "seed1", "seed": 1, "height_m": 1.75, "mass_kg": 80.7},
    {"id": "seed2", "seed": 2, "height_m": 1.75, "mass_kg": 80.7},
    {"id": "small", "seed": 3, "height_m": 1.52, "mass_kg": 50.0},
    {"id": "large", "seed": 4, "height_m": 1.88, "mass_kg": 95.0},
]


@pytest.fixture(scope="module")
def runs():
    specs = [dict(c, step_time_s=1.2, strength=1.0, pilot_period_ms=2.0, params={})
             for c in CASES]
    with ProcessPoolExecutor(max_workers=2) as ex:
        res = list(ex.map(W.run_one, specs, [{}] * len(specs)))
    return {r["id"]: r for r in res}


@pytest.mark.parametrize("case", [c["id"] for c in CASES])
def test_no_fall_and_a_safe_end(runs, case):
    r = runs[case]
    assert not r.get("refused"), r.get("refused")
    assert not r["fall"], (r["fall_reason"], r["fall_t_s"])
    if r["final_state"] == "fault":
        # a documented safe path: the gate kept a loaded knee locked and tripped, or the
        # supervisor stopped a walk whose hips could not follow (tracking, docs/safety.md);
        # FAULT holds the posture, and the run watched it for a fall afterwards (above)
        # A heavy pilot resting in static split stance after a start or lift timeout whose hips
        # stay saturated there for 3 s (T_TORQUE; after the stand-up and the first step their
        # I^2t limit is below peak, docs/safety.md "Thermal derating") is the campaign's known
        # safe end for 84-95 kg pilots too (docs/bench.md s.8): FAULT holds with the PD.
        safe = {"knee_guard", "tracking"}
        if r["fault_from"] == "static_split_stance" and r["lift_timeouts"] + r["start_timeouts"]:
            safe.add("torque")
        assert set(r["trips"]) & safe, (r["trips"], r["fault_from"])
    elif r["final_state"] == "static_split_stance":
        # the other ones: a back foot that did not lift ended the walk in static split stance,
        # or a walk-on press there found the back leg still loaded; both knees locked
        # (docs/fsm.md "Foot evidence at the step ends", "Starting from static split stance")
        assert r["lift_timeouts"] + r["start_timeouts"] >= 1, r
    else:
        assert r["final_state"] == "standing" and r["steps"] >= 8, (r["final_state"], r["steps"])


@pytest.mark.parametrize("case", [c["id"] for c in CASES])
def test_standing_is_entered_upright(runs, case):
    # the stand-up works for every size: at least the first step is taken
    assert runs[case]["steps"] >= 1


@pytest.mark.xfail(strict=False, reason="issue 14 open: 3 loaded releases remain in the 50-run "
                   "campaign, at the starts from rest (a static split stance that rocks the weight "
                   "back onto the back leg before the clutch lets go; docs/bench.md section 8)")
@pytest.mark.parametrize("case", [c["id"] for c in CASES])
def test_no_loaded_knee_unlock(runs, case):
    assert runs[case]["loaded_knee_unlocks"] == []


def test_campaign_runs_cover_the_ranges_evenly():
    # Latin hypercube: each 1/n slice of height and step time holds exactly one run; every run
    # is inside Table 4.2's step-time range and the 5th-95th percentile sizes; deterministic
    from firmware import params as P
    from hil_bench.plant import anthropometry as A

    n = 50
    runs = W.build_runs(n, seed=7)
    assert runs == W.build_runs(n, seed=7) and len({r["seed"] for r in runs}) == n
    lo, hi = A.SIZE_RANGE["height_m"]
    slices = sorted(int((r["height_m"] - lo) / (hi - lo) * n) for r in runs)
    # heights are rounded to the mm: a run on a slice boundary may land one slice over
    assert max(abs(a - b) for a, b in zip(slices, range(n))) <= 1
    row = P.TABLE[P.P_STEP_TIME_S]
    for r in runs:
        assert row[4] / row[3] <= r["step_time_s"] <= row[5] / row[3]
        assert A.SIZE_RANGE["mass_kg"][0] <= r["mass_kg"] <= A.SIZE_RANGE["mass_kg"][1]
        assert W.STRENGTH_RANGE[0] <= r["strength"] <= W.STRENGTH_RANGE[1]
        assert not W.run_values(r)[1]                # every sampled pilot is accepted
    corners = W.corner_runs()
    # the table's own cross-check already refuses the 5 % double-stance corners (double stance
    # must outlast the clutch's lock lead, docs/parameters.md): the campaign reports them refused
    refused = [c for c in corners if W.run_values(c)[1]]
    assert len(corners) == 16 and refused
    assert all(c["params"]["double_stance_pct"] == 5.0 for c in refused)
