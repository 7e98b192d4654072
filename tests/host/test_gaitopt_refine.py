"""host_tools/gaitopt/refine.py: the bench-in-the-loop refinement's logic, with stand-in
evaluations (the bench runs themselves belong to `make gait-optimize`, not the default tests).

Independent references: an analytic bowl whose constrained minimum is known in closed form
(the search must move toward it and never return a set that misses a constraint), the
parameter table's ranges and resolution (firmware/params.py), and a clock for the budget.
"""
import math

import pytest

from firmware import params as P
from host_tools.gaitopt import refine as RF


def _run(hip, falls=0, unlocks=0, steps=8, toe=0.012, crutch=5.0, torso=20.0, final="standing"):
    return {"steps": steps, "falls": falls, "loaded_knee_unlocks": unlocks, "final_state": final,
            "min_toe_clearance_m": toe, "crutch_impulse_bw_s": crutch,
            "torso_torque_rms_nm": torso, "hip_rms_nm": hip, "hip_peak_nm": 100.0,
            "min_steps": 8, "expected_final": "standing", "wall_s": 1.0}


def test_margins_judge_each_bench_criterion_against_the_reference():
    ref = _run(40.0)
    ok = dict(crutch=4.9, torso=19.8)               # 2 % / 1 % below the reference's effort
    assert RF.better(_run(39.0, **ok), ref)
    assert not RF.better(_run(40.0, **ok), ref)      # equal is not lower
    assert not RF.better(_run(30.0, falls=1, **ok), ref)
    assert not RF.better(_run(30.0, unlocks=1, **ok), ref)
    assert not RF.better(_run(30.0, steps=7, **ok), ref)
    assert not RF.better(_run(30.0, final="static_split_stance", **ok), ref)
    assert not RF.better(_run(30.0, toe=0.0119, **ok), ref)
    assert not RF.better(_run(None, **ok), ref)
    assert not RF.better(_run(42.0, **ok), _run(45.0))    # above the drive's 41.9 N m
    # the effort margin: no higher is not enough, EFFORT_MARGIN below is needed
    e = RF.EFFORT_MARGIN
    assert not RF.better(_run(30.0, crutch=5.0, torso=19.8), ref)
    assert not RF.better(_run(30.0, crutch=4.9, torso=20.0), ref)
    assert not RF.better(_run(30.0, crutch=5.0 * (1 - 0.9 * e), torso=19.8), ref)
    assert RF.better(_run(30.0, crutch=5.0 * (1 - 1.1 * e), torso=20.0 * (1 - 1.1 * e)), ref)
    m = RF.margins(_run(39.0, toe=0.010, crutch=4.0), ref)
    assert m["toe_clearance_m"] == pytest.approx(-0.002)
    assert m["crutch_impulse_bw_s"] == pytest.approx(5.0 * (1 - e) - 4.0)
    assert m["hip_continuous_nm"] == pytest.approx(41.9 - 39.0)


def _bowl(target_flex, target_torso, toe_floor_flex):
    """A stand-in bench: hip RMS a bowl in (flexion, torso) with its minimum at the target;
    toe clearance falls with lower flexion and misses the reference's below toe_floor_flex
    (None: the same clearance everywhere)."""
    calls = []

    def evaluate(v, seed=1):
        calls.append(list(v))
        f = P.to_value(P.P_MAX_HIP_FLEXION_DEG, v[P.P_MAX_HIP_FLEXION_DEG])
        t = P.to_value(P.P_TORSO_ANGLE_DEG, v[P.P_TORSO_ANGLE_DEG])
        hip = 30.0 + 0.05 * (f - target_flex) ** 2 + 0.2 * (t - target_torso) ** 2
        toe = 0.012 if toe_floor_flex is None else 0.012 + 0.001 * (f - toe_floor_flex)
        # the reference (the table's defaults in the searched rows) has the effort; every
        # other set 2 % less
        d = P.defaults()
        less = 1.0 if all(v[p] == d[p] for p in RF.REFINE_DECISION) else 0.98
        return _run(hip, toe=toe, crutch=5.0 * less, torso=20.0 * less)
    return evaluate, calls


def test_search_improves_on_the_start_and_respects_the_constraint():
    ref_values = P.defaults()              # flexion 35, torso 6
    start = list(ref_values)
    start[P.P_MAX_HIP_FLEXION_DEG] = P.from_value(P.P_MAX_HIP_FLEXION_DEG, 33.0)
    # unconstrained minimum at flexion 25, torso 2; the toe constraint (clearance no lower than
    # the reference's, i.e. flexion >= 35 here) binds: the constrained optimum is flexion 35,
    # torso 2, hip RMS 30 + 0.05 * 100 = 35
    evaluate, calls = _bowl(25.0, 2.0, 35.0)
    r = RF.Refinement(ref_values, start, budget_s=1e9, evaluate=evaluate).solve()
    ref = r["reference"]
    assert ref["hip_rms_nm"] == pytest.approx(30.0 + 0.05 * 100 + 0.2 * 16)
    best = r["best"]
    assert best is not None and RF.meets(best, ref)
    f = P.to_value(P.P_MAX_HIP_FLEXION_DEG, r["best_values"][P.P_MAX_HIP_FLEXION_DEG])
    t = P.to_value(P.P_TORSO_ANGLE_DEG, r["best_values"][P.P_TORSO_ANGLE_DEG])
    assert f >= 35.0 - 1e-9
    assert best["hip_rms_nm"] < 35.0 + 0.5          # within 0.5 N m of the constrained optimum
    assert t == pytest.approx(2.0, abs=1.2)
    # every evaluated set is a valid device set, inside Table 4.2, and only the decision moved
    for v in calls:
        assert P.validate(v) == []
        assert all(v[i] == ref_values[i] or i in RF.REFINE_DECISION for i in range(len(v)))
    assert len({tuple(v) for v in calls}) == len(calls)   # no set run twice


def test_no_better_set_returns_none():
    # the reference is the bowl's minimum: nothing can beat it
    evaluate, _ = _bowl(35.0, 6.0, None)
    start = P.defaults()
    start[P.P_TORSO_ANGLE_DEG] = P.from_value(P.P_TORSO_ANGLE_DEG, 4.0)
    r = RF.Refinement(P.defaults(), start, budget_s=1e9, evaluate=evaluate).solve()
    assert r["best_values"] is None and r["best"] is None


def test_budget_stops_the_search(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(RF.time, "perf_counter", lambda: clock[0])
    evaluate0, calls = _bowl(25.0, 10.0, None)   # COBYLA's first probe goes downhill

    def evaluate(v, seed):
        clock[0] += 30.0                    # each bench run takes 30 s
        r = evaluate0(v)
        r["wall_s"] = 30.0
        return r
    r = RF.Refinement(P.defaults(), P.defaults(), budget_s=100.0, evaluate=evaluate).solve(
        t_start=0.0)
    # runs start only while elapsed + the last run's length fits: 0, 30, 60 -> 3 runs, 90 s
    assert r["stopped"] == "budget spent"
    assert len(calls) == 3 and clock[0] <= 100.0
    assert r["best"] is not None                  # the bowl's slope found a better set already


def test_the_start_is_the_model_optimum_only_when_the_bench_prefers_it():
    evaluate, calls = _bowl(25.0, 2.0, None)     # no toe constraint: lower flexion is better
    start = P.defaults()
    start[P.P_MAX_HIP_FLEXION_DEG] = P.from_value(P.P_MAX_HIP_FLEXION_DEG, 30.0)
    start[P.P_FRONT_ANKLE_FLEXION_DEG] = P.from_value(P.P_FRONT_ANKLE_FLEXION_DEG, 9.0)
    r = RF.Refinement(P.defaults(), start, budget_s=1e9, evaluate=evaluate).solve()
    assert r["start"] == "model optimum"
    # the parameters outside the search keep the start's values
    assert all(v[P.P_FRONT_ANKLE_FLEXION_DEG] == start[P.P_FRONT_ANKLE_FLEXION_DEG]
               for v in calls[2:])
    evaluate, calls = _bowl(40.0, 2.0, None)     # now the model's lower flexion is worse
    r = RF.Refinement(P.defaults(), start, budget_s=1e9, evaluate=evaluate).solve()
    assert r["start"].startswith("default set")
    assert all(v[P.P_FRONT_ANKLE_FLEXION_DEG] == P.defaults()[P.P_FRONT_ANKLE_FLEXION_DEG]
               for v in calls[2:])


def test_a_reference_that_does_not_complete_moves_to_the_next_seed():
    seen = []

    def evaluate(v, seed):
        seen.append(seed)
        return _run(30.0, falls=1 if seed == 1 else 0)
    r = RF.Refinement(P.defaults(), P.defaults(), budget_s=1e9, evaluate=evaluate,
                      seeds=(1, 2)).solve()
    assert seen[:2] == [1, 2] and r["seed"] == 2 and r["reference"]["falls"] == 0
    r = RF.Refinement(P.defaults(), P.defaults(), budget_s=1e9,
                      evaluate=lambda v, seed: _run(30.0, falls=1), seeds=(1, 2)).solve()
    assert r["best"] is None and "does not complete" in r["stopped"]


def test_proof_scenario_and_model_set():
    """The proof's bench scenario is the default one (seed 0 unless asked) with the pilot's
    [params]; the model's optimum row carries only what differs from the table's defaults."""
    import tomllib

    from host_tools.gaitopt import proof as PF

    doc = tomllib.loads(PF.scenario_text({"pilot_height_m": 1.7, "note": "x"}))
    with open(PF.DEFAULT_SCENARIO, "rb") as f:
        ref = tomllib.load(f)
    assert doc["step"] == ref["step"] and doc.get("seed", 0) == ref.get("seed", 0) == 0
    assert doc["params"] == {"pilot_height_m": 1.7}
    assert tomllib.loads(PF.scenario_text({}, seed=2))["seed"] == 2
    rep = {"model_parameters": {"max_hip_flexion_deg": 30.2, "torso_angle_deg": 6.0}}
    assert PF.model_params(1.7, 78.0, rep) == {"pilot_height_m": 1.7, "pilot_mass_kg": 78.0,
                                              "max_hip_flexion_deg": 30.2}
    assert PF.model_params(1.7, 78.0, {"model_parameters": None}) == PF.pilot_params(1.7, 78.0)


def test_cli_bench_refine_writes_a_device_set_or_nothing(tmp_path, monkeypatch, capsys):
    """`gait optimize --bench-refine` end to end with a stand-in bench (the model solve is
    real, capped at 3 evaluations so it does not converge and the search starts at the default
    set): the file it writes passes the firmware's own table (params validate), the report
    says what the bench search did; with a bench nothing beats, exit 1 and no file."""
    import json
    import subprocess
    import sys

    from host_tools.__main__ import main

    evaluate, calls = _bowl(25.0, 10.0, None)
    monkeypatch.setattr(RF, "bench_walk", lambda v, seed=1: evaluate(v, seed))
    out = tmp_path / "p.toml"
    args = ["gait", "optimize", "--height", "1.62", "--mass", "64", "--max-iter", "3",
            "--quiet", "--bench-refine", "--bench-budget", "1e9", "--out", str(out)]
    assert main(args) == 0
    rep = json.loads((tmp_path / "p.report.json").read_text())
    assert rep["model_converged"] is False and rep["converged"] is True
    br = rep["bench_refinement"]
    assert br["start"].startswith("default set") and br["best"]["hip_rms_nm"] < \
        br["reference"]["hip_rms_nm"]
    assert len(br["history"]) == len(calls)
    v = subprocess.run([sys.executable, "-m", "host_tools", "params", "validate", str(out)],
                       cwd=RF.ROOT, capture_output=True, text=True)
    assert v.returncode == 0, v.stdout + v.stderr
    assert "bench-refined" in out.read_text()

    evaluate, _ = _bowl(35.0, 6.0, None)          # the default set is the bowl's minimum
    monkeypatch.setattr(RF, "bench_walk", lambda v, seed=1: evaluate(v, seed))
    out2 = tmp_path / "q.toml"
    assert main(args[:-1] + [str(out2)]) == 1
    assert not out2.exists()
    assert "no set beat the default set on the bench" in capsys.readouterr().err
