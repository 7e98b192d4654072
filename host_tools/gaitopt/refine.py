"""Bench-in-the-loop refinement around the model's optimum (`gait optimize --bench-refine`).

The 5-link model of cycle.py is not the bench: its pilot holds the torso at torso_angle_deg and
shares the generalized force by least norm, where the bench's pilot (hil_bench/plant/dynamic.py
PilotModel) is a saturated feedback law toward an upright trunk with a 5 deg deadband, and the
firmware tracks the hip splines with a PD loop through the knee clutches' timing
(docs/optimal_gaits.md §3 "The model's pilot is not the bench's", §4).  So the model's optimum is
taken as the start of a short derivative-free search whose every evaluation is a bench run:

* the run: the default walking scenario (hil_bench/scenarios/default.toml: stand up, 12 steps,
  feet together, sit down; ~27 s of wall time) on the dynamic plant, in this process, with the
  candidate set and a bench noise seed (REFINE_SEEDS: 1, or 2 if the default set does not
  complete the scenario on 1) that is *not* the proof's (seed 0: the refined set is then judged
  on a run it was not fitted to).  The sit-down is part of it: a first version fitted to the
  walk alone (hil_bench/scenarios/walk.toml) gave a set that fell in the proof's sit-down;
* the measure: hip torque RMS over single + double stance from the drives' feedback in the SD
  log (the proof's own figure, proof.hip_torque);
* the bench constraints, against the default set on the same scenario and seed (one reference
  run): no fall, no loaded-knee unlock, every step of the scenario made, seated at the end, the
  pilot model's crutch impulse and torso torque RMS EFFORT_MARGIN (0.5 %) below the reference's
  (the seed-to-seed spread), hip RMS within 41.9 N m, and the minimum mid-swing toe clearance
  no lower (the default walk does not clear the model's 2 cm on the bench either, so the
  refinement may not trade clearance for torque);
* the search: COBYLA (scipy.optimize) over max_hip_flexion_deg, time_to_max_flexion_pct and
  torso_angle_deg, each in units of its REFINE_STEP (signed: the first probes go where the bench
  measurements of docs/optimal_gaits.md §3 say it pays), started at the model's optimum if the
  bench prefers it to the default set, else at the default set; a wall-time budget (BUDGET_S for
  the whole `gait optimize` command, the issue's 5 min per pilot) stops it, and the best
  evaluated set that meets every bench constraint and beats the reference's hip RMS is
  returned, or none.

The bench runs are deterministic for a given set and seed (docs/optimal_gaits.md §4), so the
search sees no noise; it does see a staircase (stored ints, the clutch timing).
"""
import math
import os
import tempfile
import time

import numpy as np
from scipy.optimize import minimize

from firmware import params as P

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
WALK_SCENARIO = os.path.join(ROOT, "hil_bench", "scenarios", "default.toml")
# bench noise seeds for the refinement; the proof runs seed 0.  The first one on which the
# default set completes the scenario cleanly is used (the default walk's final sit-down falls on
# some seeds: docs/optimal_gaits.md §4)
REFINE_SEEDS = (1, 2)
REFINE_SEED = REFINE_SEEDS[0]
# three of the model's five decision variables (cycle.DECISION): ~10 bench runs fit the budget
REFINE_DECISION = (P.P_MAX_HIP_FLEXION_DEG, P.P_TIME_TO_MAX_FLEXION_PCT, P.P_TORSO_ANGLE_DEG)
# COBYLA's first step per variable, in table units (one unit of the search variable).  COBYLA
# probes each variable first in the + direction of its search variable; the signs make those
# first probes the directions the bench measured to pay (docs/optimal_gaits.md §4): less peak
# flexion (less hip torque, less clearance), an earlier peak (more clearance), more torso lean
# (the bench's trunk sits behind torso_angle; leaning the plan forward lowers the hip torque)
REFINE_STEP = {P.P_MAX_HIP_FLEXION_DEG: -3.0, P.P_TIME_TO_MAX_FLEXION_PCT: -4.0,
               P.P_TORSO_ANGLE_DEG: 3.0}
BUDGET_S = 300.0                 # issue 15: one pilot in <= 5 min on this machine
HIP_CONTINUOUS_NM = 41.9         # the drive's continuous rating (cycle.HIP_CONTINUOUS_NM)
# The search asks the pilot's crutch impulse and torso torque RMS to be this fraction *below* the
# reference's, not just no higher: the proof judges on other seeds, and the default set's crutch
# impulse alone varies by up to 0.7 % between bench seeds 0-3 (p05, p25; docs/optimal_gaits.md
# §4).  A first proof without it: the p25 set met "crutch no higher" on its seed and missed it,
# by 0.3-1.1 %, on the other three (seeds 0, 2, 3).
EFFORT_MARGIN = 0.005


class BudgetSpent(Exception):
    pass


def bench_walk(values, seed=REFINE_SEED, scenario_path=WALK_SCENARIO):
    """One bench run of `values` (a full stored list) on the walk scenario; the figures the
    refinement and the proof judge by."""
    from hil_bench import run as R
    from hil_bench import scenario as S
    from host_tools.gaitopt import proof as PF

    sc = S.load(scenario_path)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gait_refine_") as out:
        rep = R.run(sc, seed=seed, out=out, can_log=False, quiet=True, values=list(values),
                    plots=False)
        ht = PF.hip_torque(os.path.join(out, "sd.img"))
    g = rep["gait"]
    return {"steps": g["steps"], "falls": g["falls"], "loaded_knee_unlocks": g["loaded_knee_unlocks"],
            "final_state": rep["fsm"]["final_state"], "min_toe_clearance_m": g["min_toe_clearance_m"],
            "crutch_impulse_bw_s": rep["pilot"]["crutch_impulse_bw_s"],
            "torso_torque_rms_nm": rep["pilot"]["torso_torque_rms_nm"],
            "hip_rms_nm": ht["rms_nm"], "hip_peak_nm": ht["peak_nm"],
            "min_steps": int(sc.expect.get("min_steps", 0)),
            "expected_final": sc.expect.get("final_state"),
            "wall_s": round(time.perf_counter() - t0, 1)}


def margins(run, ref):
    """Bench constraint margins (>= 0 met) of a run against the reference run (the default set
    on the same scenario and seed)."""
    walked = (run["falls"] == 0 and run["loaded_knee_unlocks"] == 0
              and run["steps"] >= run["min_steps"]
              and (run["expected_final"] is None or run["final_state"] == run["expected_final"])
              and run["hip_rms_nm"] is not None)
    toe, toe_ref = run["min_toe_clearance_m"], ref["min_toe_clearance_m"]
    hip = run["hip_rms_nm"]
    return {
        "walks": 1.0 if walked else -1.0,
        "hip_continuous_nm": (HIP_CONTINUOUS_NM - hip) if hip is not None else -1.0,
        "crutch_impulse_bw_s": ((1.0 - EFFORT_MARGIN) * ref["crutch_impulse_bw_s"]
                                - run["crutch_impulse_bw_s"]),
        "torso_torque_rms_nm": ((1.0 - EFFORT_MARGIN) * ref["torso_torque_rms_nm"]
                                - run["torso_torque_rms_nm"]),
        "toe_clearance_m": (toe - toe_ref) if toe is not None and toe_ref is not None else -1.0,
    }


SCALE = {"walks": 1.0, "hip_continuous_nm": 0.1, "crutch_impulse_bw_s": 1.0, "torso_torque_rms_nm": 1.0,
         "toe_clearance_m": 1000.0}


def meets(run, ref):
    return min(margins(run, ref).values()) >= 0.0


def walks(run):
    """The reference itself walked the scenario (otherwise there is nothing to compare with)."""
    return margins(run, run)["walks"] > 0.0


def better(run, ref):
    """Meets every bench constraint and has a lower hip torque RMS than the reference."""
    return meets(run, ref) and run["hip_rms_nm"] < ref["hip_rms_nm"]


class Refinement:
    """COBYLA over REFINE_DECISION with bench runs as evaluations.  `evaluate(values, seed)` is
    injectable (tests use a stand-in; the default is bench_walk)."""

    def __init__(self, reference_values, start_values, budget_s=BUDGET_S, evaluate=None,
                 seeds=REFINE_SEEDS, progress=None):
        self.ref_values = list(reference_values)
        self.start = list(start_values)
        self.base = list(reference_values)
        self.budget_s = float(budget_s)
        self.seeds = tuple(seeds)
        self.seed = self.seeds[0]
        self.evaluate = evaluate or (lambda v, seed: bench_walk(v, seed=seed))
        self.progress = progress or (lambda m: None)
        self.rows = {p: next(r for r in P.TABLE if r[0] == p) for p in REFINE_DECISION}
        self.lo = np.array([self.rows[p][4] for p in REFINE_DECISION], dtype=float)
        self.hi = np.array([self.rows[p][5] for p in REFINE_DECISION], dtype=float)
        self.cache = {}
        self.history = []
        self.ref = None

    # the search variable: each parameter in units of its REFINE_STEP (COBYLA's rhobeg = 1);
    # the other parameters are the start's (self.base)
    def _unit(self, p):
        return REFINE_STEP[p] * self.rows[p][3]       # stored ints per step

    def to_values(self, u):
        v = list(self.base)
        for p, lo, hi, ui in zip(REFINE_DECISION, self.lo, self.hi, u):
            v[p] = int(round(min(max(float(ui) * self._unit(p), lo), hi)))
        return v

    def to_u(self, values):
        return np.array([values[p] / self._unit(p) for p in REFINE_DECISION], dtype=float)

    def _run(self, values, t0, label):
        key = (tuple(values), self.seed)
        if key in self.cache:
            return self.cache[key]
        last = max((h["run"]["wall_s"] for h in self.history), default=0.0)
        if self.history and time.perf_counter() - t0 + last > self.budget_s:
            raise BudgetSpent()
        r = self.evaluate(list(values), self.seed)
        self.cache[key] = r
        self.history.append({"label": label, "seed": self.seed,
                             "values": {P.TABLE[p][1]: P.to_value(p, values[p])
                                        for p in range(len(values)) if values[p] != self.ref_values[p]},
                             "run": r})
        if self.ref is not None:
            m = margins(r, self.ref)
            self.progress("  bench %2d: %s -> hip RMS %s N m, %s (%.0f s)" % (
                len(self.history),
                {P.TABLE[p][1]: round(P.to_value(p, values[p]), 2) for p in REFINE_DECISION},
                _f(r["hip_rms_nm"]), "meets" if meets(r, self.ref) else "misses " + ", ".join(
                    k for k, x in m.items() if x < 0), r["wall_s"]))
        return r

    def _result(self, t0, stopped, start_label):
        best = None
        for (key, seed), r in self.cache.items():
            if self.ref is None or seed != self.seed or list(key) == self.ref_values:
                continue
            if better(r, self.ref) and (best is None or r["hip_rms_nm"] < best[1]["hip_rms_nm"]):
                best = (list(key), r)
        return {"reference": self.ref, "seed": self.seed, "best_values": best[0] if best else None,
                "best": best[1] if best else None, "start": start_label, "stopped": stopped,
                "bench_runs": len(self.history), "seconds": round(time.perf_counter() - t0, 1),
                "history": self.history}

    def solve(self, t_start=None):
        """The reference on the first seed where the default set completes the scenario, then
        COBYLA from the start until it ends or the budget (counted from t_start, default now)
        would be overrun by one more run of the last run's length."""
        t0 = time.perf_counter() if t_start is None else t_start
        ref = None
        try:
            for seed in self.seeds:
                self.seed = seed
                ref = self._run(self.ref_values, t0, "reference (default set)")
                self.progress("  bench reference (default set, seed %d): hip RMS %s N m, toe %s m,"
                              " crutch %s, torso %s, %s (%.0f s)" % (
                                  seed, _f(ref["hip_rms_nm"]), ref["min_toe_clearance_m"],
                                  ref["crutch_impulse_bw_s"], ref["torso_torque_rms_nm"],
                                  "completes" if walks(ref) else "does not complete the scenario",
                                  ref["wall_s"]))
                if walks(ref):
                    break
        except BudgetSpent:
            pass
        if ref is None or not walks(ref):
            return self._result(t0, "the default set does not complete the scenario on the bench "
                                "(seeds %s)" % ", ".join(str(s) for s in self.seeds), None)
        self.ref = ref

        def at(u):
            return self._run(self.to_values(u), t0, "cobyla")

        def cost(u):
            r = at(u)
            h = r["hip_rms_nm"] if r["hip_rms_nm"] is not None else 2.0 * ref["hip_rms_nm"]
            return h / ref["hip_rms_nm"]

        def cons(u):
            m = margins(at(u), ref)
            return np.array([m[k] * w for k, w in SCALE.items()])

        bounds = [tuple(sorted((lo / self._unit(p), hi / self._unit(p))))
                  for p, lo, hi in zip(REFINE_DECISION, self.lo, self.hi)]
        stopped, start_label = "COBYLA ended", None
        try:
            # COBYLA starts at the model's optimum, unless the bench prefers the default set:
            # the model's optimum misses a bench constraint, or meets them at a higher hip RMS
            st = (self._run(self.start, t0, "model optimum") if self.start != self.ref_values
                  else ref)
            if better(st, ref):
                self.base, start_label = list(self.start), "model optimum"
            else:
                self.base, start_label = list(self.ref_values), "default set (the bench prefers it)"
            self.progress("  search starts at the %s" % start_label)
            minimize(cost, self.to_u(self.base), method="COBYLA", bounds=bounds,
                     constraints=[{"type": "ineq", "fun": cons}],
                     options={"maxiter": 60, "rhobeg": 1.0, "tol": 0.05})
        except BudgetSpent:
            stopped = "budget spent"
        return self._result(t0, stopped, start_label)


def _f(x):
    return "%.1f" % x if x is not None else "-"
