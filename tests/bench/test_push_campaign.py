"""A parameter push mid-step, end to end on the bench (issue 11): the ideal plant, two cases of
hil_bench.push_campaign (the full campaign on the dynamic plant is `make push-campaign`)."""
from hil_bench import push_campaign as PC


def _case(case_id):
    return [c for c in PC.build_cases() if c["id"] == case_id][0]


def test_push_mid_single_stance_runs_from_the_next_commit_point():
    r = PC.run_case(_case("valid:single_stance@50%"),
                    {"scenario": PC.DEFAULT_SCENARIO, "plant": "ideal", "seed": 3})
    assert r["ok"], r["problems"]
    assert r["pushed_in"] == "single_stance"
    # the pushed set changes the standing angle: static split stance is its first commit point
    assert r["commit_in"] == "static_split_stance" and r["commit_at_s"] > r["pushed_at_s"]


def test_unsigned_push_in_standing_changes_nothing():
    r = PC.run_case(_case("unsigned:standing"),
                    {"scenario": PC.DEFAULT_SCENARIO, "plant": "ideal", "seed": 5})
    assert r["ok"], r["problems"]
    assert r["commit_at_s"] is None and r["steps"] >= 10


def test_allowed_states_follow_the_set_points():
    from firmware import params as P
    old = list(P.defaults())
    same_posture = list(old)
    same_posture[P.P_MAX_HIP_FLEXION_DEG] = 30000
    assert PC.allowed_states(old, same_posture) == {"seated", "bent_forward", "standing",
                                                    "static_split_stance"}
    # a pure height change scales every segment: the node angles, hence the split-stance
    # posture, do not change (Appendix A proportions)
    taller = list(old)
    taller[P.P_PILOT_HEIGHT_M] = 1850
    assert "static_split_stance" in PC.allowed_states(old, taller)
    # a new step timing moves the front hip of static split stance (node 5 is derived from the
    # double-stance share since issue 14, docs/gait.md s.13); stance_start_deg no longer does
    other = list(old)
    other[P.P_DOUBLE_STANCE_PCT] = P.from_value(P.P_DOUBLE_STANCE_PCT, 15)
    retired = list(old)
    retired[P.P_STANCE_START_DEG] = 15000
    assert "static_split_stance" in PC.allowed_states(old, retired)
    assert PC.allowed_states(old, other) == {"seated", "bent_forward", "standing"}
    # a new standing angle keeps split stance but not standing
    lean = list(old)
    lean[P.P_STANDING_ANGLE_DEG] = 3000
    assert PC.allowed_states(old, lean) == {"seated", "bent_forward", "static_split_stance"}
