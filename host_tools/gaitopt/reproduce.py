"""The seed's Chapter 5 runs (`python -m host_tools gait reproduce`), figures and numbers.

    Sec. 5.1 single stance phase 1: 0.6 s, three nodes, the 1.75 m / 80.7 kg pilot   (Figs. 5.2, 5.3)
    Sec. 5.1 double stance phase 2: 0.1 s, three nodes                               (Figs. 5.4, 5.5)
    Sec. 5.2 double stance phase 1: 20 Euler steps over 0.3 s, hips only; hips + torso (5.7-5.9)

Writes DIR/reproduce.json and DIR/fig5_*.png.  docs/optimal_gaits.md compares them with the seed.
"""
import json
import math
import os

import numpy as np

from host_tools.errors import progress
from host_tools.gaitopt import discretised as DZ
from host_tools.gaitopt import model as MD
from host_tools.gaitopt import parametric as PM
from host_tools.gaitopt import plots
from host_tools.gaitopt import poses as PS

SEED_SS1_PEAK_NM = 52.87   # Sec. 5.1: "the optimization results in a peak torque of around 52.87"
TORSO = math.radians(6.0)  # Sec. 4.6 torso angle
ANKLE = math.radians(6.0)  # Sec. 4.6 front ankle flexion
R = math.radians
# The seed lists no joint-range constraints for its Sec. 5.1 runs; none are imposed here (the
# swing knee's hyperextension that results is reported, docs/optimal_gaits.md).


def ss1(n_samples=61, maxiter=200):
    a = MD.seed_pilot()
    m = MD.heel_pivot(a)
    ph = PM.Phase(m, "ss1", 0.6, PS.ss1_start(m, TORSO), PS.ss1_end(m, TORSO),
                  ("st_hip", "sw_hip"), n_nodes=3, n_samples=n_samples, locked=(MD.ST_KNEE,),
                  end_rest=(MD.SW_KNEE,), impactless=True, clearance=0.0)
    return ph, ph.solve(maxiter=maxiter)


def ds2(n_samples=41, maxiter=200):
    a = MD.seed_pilot()
    m = MD.ToePivotFiveLink(a)
    L = PS.step_b(a)
    q0 = PS.ds1_end(m, L, TORSO, ANKLE)
    q1 = PS.ds2_end(m, L, TORSO)
    ph = PM.Phase(m, "ds2", 0.1, q0, q1, ("st_hip", "sw_hip"), n_nodes=3, n_samples=n_samples,
                  end_rest=(MD.SW_KNEE,), heel_pinned_at=(L, 0.0))
    return ph, ph.solve(maxiter=maxiter)


def ds1_discrete(inputs, n_steps=20, maxiter=60, torso_bound=40.0):
    a = MD.seed_pilot()
    m = MD.ToePivotFiveLink(a)
    L = PS.step_b(a)
    q0 = PS.ds1_start(m, L, TORSO)
    q1 = PS.ds1_end(m, L, TORSO, ANKLE)
    # the end of phase 1 is the front ankle's flexion (Sec. 4.6: the front shank angle phi);
    # the rest of the four-bar follows from the chain, so fixing more would be redundant
    tr = DZ.Transcription(m, "ds1", 0.3, n_steps, q0, q1, inputs, step=L,
                          end_joints=[4], input_bounds={"torso": (-torso_bound,
                                                                            torso_bound)})
    return tr, tr.solve(maxiter=maxiter)


def _peaks(tau, names):
    return {n: round(float(np.max(np.abs(tau[:, i]))), 2) for i, n in enumerate(names)}


def _range_deg(q):
    q = np.asarray(q)
    q = q if q.shape[0] != 5 else q.T
    return {n: [round(float(np.degrees(q[:, j].min())), 1), round(float(np.degrees(q[:, j].max())), 1)]
            for j, n in enumerate(MD.NAMES)}


def main(out, quick=False, quiet=False):
    say = (lambda m: None) if quiet else progress
    os.makedirs(out, exist_ok=True)
    res = {}
    mi = 15 if quick else 200
    say("gait reproduce: Sec. 5.1 single stance phase 1 (0.6 s, 3 nodes)")
    ph, r = ss1(n_samples=21 if quick else 61, maxiter=mi)
    pk = PM.peaks(r)
    res["ss1_parametric"] = {
        "success": r["success"], "message": r["message"], "iterations": r["iterations"],
        "seconds": round(r["seconds"], 1), "cost_n2m2s": round(r["cost"], 1),
        "peak_nm": {k: round(v, 2) for k, v in pk.items()},
        "seed_peak_nm": SEED_SS1_PEAK_NM,
        "unbalanced_generalized_force_max": round(float(r["residual"].max()), 1),
        "angle_range_deg": _range_deg(r["q"])}
    plots.angles(os.path.join(out, "fig5_2_ss1_angles.png"), r["t"], r["q"],
                 "Sec. 5.1 single stance phase 1: joint angles (cf. seed Fig. 5.2)")
    plots.torques(os.path.join(out, "fig5_3_ss1_torques.png"), r["t"], r["tau"], r["inputs"],
                  "Sec. 5.1 single stance phase 1: hip torques (cf. seed Fig. 5.3)")
    say("gait reproduce: Sec. 5.1 double stance phase 2 (0.1 s, 3 nodes)")
    ph2, r2 = ds2(n_samples=21 if quick else 41, maxiter=mi)
    q = r2["q"]
    rank = [MD.pseudo_jacobian_rank(ph2.model, "ds2", q[:, i], r2["dq"][:, i])
            for i in range(q.shape[1])]
    res["ds2_parametric"] = {
        "success": r2["success"], "message": r2["message"], "iterations": r2["iterations"],
        "seconds": round(r2["seconds"], 1),
        "peak_nm": {k: round(v, 2) for k, v in PM.peaks(r2).items()},
        "max_chain_violation_m": round(r2["max_chain_violation_m"], 4),
        "unbalanced_generalized_force_max": round(float(r2["residual"].max()), 1),
        "pseudo_jacobian_min_singular": round(float(min(rank)), 5),
        "peak_ground_force_n": round(float(np.max(np.abs(r2["lam"]))), 1),
        "angle_range_deg": _range_deg(q)}
    plots.angles(os.path.join(out, "fig5_4_ds2_angles.png"), r2["t"], q,
                 "Sec. 5.1 double stance phase 2: joint angles (cf. seed Fig. 5.4)")
    plots.torques(os.path.join(out, "fig5_5_ds2_torques.png"), r2["t"], r2["tau"], r2["inputs"],
                  "Sec. 5.1 double stance phase 2: hip torques (cf. seed Fig. 5.5)")
    for key, inputs, figs in (("ds1_discrete_hips", ("st_hip", "sw_hip"), ("5_7", None)),
                              ("ds1_discrete_hips_torso", ("st_hip", "sw_hip", "torso"),
                               ("5_8", "5_9"))):
        say("gait reproduce: Sec. 5.2 double stance phase 1, inputs %s (20 steps, 0.3 s)"
            % ", ".join(inputs))
        tr, r3 = ds1_discrete(inputs, n_steps=6 if quick else 20, maxiter=10 if quick else 60)
        res[key] = {"success": r3["success"], "message": r3["message"],
                    "iterations": r3["iterations"], "seconds": round(r3["seconds"], 1),
                    "cost_eq59": round(r3["cost"], 3),
                    "peak_nm": _peaks(r3["tau"], inputs),
                    "dynamics_violation_max": round(r3["eq_violation"], 4),
                    "max_chain_violation_m": round(r3["max_chain_violation_m"], 4),
                    "angle_range_deg": _range_deg(r3["q"])}
        plots.torques(os.path.join(out, "fig%s_ds1_torques.png" % figs[0]), r3["t"][:-1],
                      r3["tau"], inputs, "Sec. 5.2 double stance phase 1: torques, inputs %s "
                      "(cf. seed Fig. %s)" % ("+".join(inputs), figs[0].replace("_", ".")),
                      t_steps=True)
        if figs[1]:
            plots.angles(os.path.join(out, "fig%s_ds1_angles.png" % figs[1]), r3["t"], r3["q"],
                         "Sec. 5.2 double stance phase 1: angles, hips + torso (cf. seed Fig. 5.9)")
    with open(os.path.join(out, "reproduce.json"), "w") as f:
        json.dump(res, f, indent=1)
    for k, v in res.items():
        print("%-24s %s peak %s (%d iterations, %s s)" % (k, "converged" if v["success"] else
                                                          "NOT converged", v["peak_nm"],
                                                          v["iterations"], v["seconds"]))
    print("outputs      %s/ (reproduce.json, fig5_*.png)" % out)
    return 0
