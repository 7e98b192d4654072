"""The bench proof of issue 15 (`make gait-optimize`): optimised vs default sets, five pilots.

For each pilot (5th to 95th percentile, PILOTS) this runs, as separate processes exactly as a
user would:

1. `python -m host_tools gait optimize --height H --mass M --bench-refine --out DIR/pilot.toml`
   (timed; the model's optimum refined on the bench, refine.py, within the 5 min budget; with
   --no-refine the model's optimum alone, as before);
2. `python -m hil_bench run --scenario S` on the dynamic plant, S = the default walking
   scenario (hil_bench/scenarios/default.toml, seed 0: not a seed the refinement ran) with a
   [params] table carrying the pilot and the default gait, the model's optimum (when the model
   converged) and the bench-refined set (when there is one);

and reads each run's out/report.json (falls, loaded-knee unlocks, the pilot model's crutch impulse
and torso torque RMS, steps) and its SD card image (hip torque RMS over the walking states,
single + double stance, from the drives' torque feedback).  Writes DIR/results.json and
DIR/table.md (docs/optimal_gaits.md quotes it).

    python -m host_tools.gaitopt.proof [--out DIR] [--pilots N] [--no-refine] [--only NAME]
"""
import argparse
import json
import os
import subprocess
import sys
import time
import tomllib

import numpy as np

from firmware import params as P
from firmware.control import fsm as F
from host_tools import logfmt, paramfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_SCENARIO = os.path.join(ROOT, "hil_bench", "scenarios", "default.toml")
# Approximate US adult percentiles (women's 5th ... men's 95th for stature and mass, pooled in
# between), rounded; inside Table 4.2's pilot ranges and the brace's segment ranges.
PILOTS = (
    ("p05", 1.52, 52.0),
    ("p25", 1.62, 64.0),
    ("p50", 1.70, 78.0),
    ("p75", 1.78, 92.0),
    ("p95", 1.88, 118.0),
)
LOG_FIRST_BLOCK = 64  # hil_bench.bench.LOG_FIRST_BLOCK (not imported: that pulls in MuJoCo)


def _py():
    return sys.executable


def scenario_text(params, seed=None):
    """The default walking scenario with a [params] table (name -> value in table units) and,
    if given, another bench noise seed (the scenario's is 0)."""
    with open(DEFAULT_SCENARIO, "rb") as f:
        doc = tomllib.load(f)
    import tomli_w
    if seed is not None:
        doc["seed"] = int(seed)
    doc["params"] = dict(params)
    doc["name"] = "default walking with %s" % params.get("note", "a parameter set")
    doc["params"].pop("note", None)
    return tomli_w.dumps(doc)


def hip_torque(sd_path):
    """RMS and peak hip torque (N m, drive feedback) over single + double stance, both legs."""
    with open(sd_path, "rb") as f:
        recs, _ = logfmt.decode(f.read(), first_block=LOG_FIRST_BLOCK)
    a = logfmt.to_numpy(recs)
    walk = np.isin(a["state"], [F.SINGLE_STANCE, F.DOUBLE_STANCE])
    t = np.concatenate([a["drive_torque_l_mnm"][walk], a["drive_torque_r_mnm"][walk]]) / 1000.0
    if not len(t):
        return {"rms_nm": None, "peak_nm": None, "walking_s": 0.0}
    return {"rms_nm": float(np.sqrt(np.mean(t * t))), "peak_nm": float(np.max(np.abs(t))),
            "walking_s": float(walk.sum()) / 1000.0}


def bench(params, out_dir, label, seed=None):
    os.makedirs(out_dir, exist_ok=True)
    sc = os.path.join(out_dir, "scenario.toml")
    with open(sc, "w", encoding="utf-8") as f:
        f.write(scenario_text(dict(params, note=label), seed=seed))
    t0 = time.perf_counter()
    p = subprocess.run([_py(), "-m", "hil_bench", "run", "--scenario", sc, "--out", out_dir,
                        "--quiet", "--no-can-log"], cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    rp = os.path.join(out_dir, "report.json")
    if not os.path.exists(rp):
        return {"error": (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no report"],
                "wall_s": wall}
    with open(rp) as f:
        rep = json.load(f)
    g = rep["gait"]
    return {"exit": p.returncode, "wall_s": round(wall, 1), "steps": g["steps"],
            "falls": g["falls"], "fall": g["fall"], "loaded_knee_unlocks": g["loaded_knee_unlocks"],
            "min_toe_clearance_m": g["min_toe_clearance_m"],
            "hip_rms_error_deg": g["hip_rms_error_deg"],
            "crutch_impulse_bw_s": rep["pilot"]["crutch_impulse_bw_s"],
            "torso_torque_rms_nm": rep["pilot"]["torso_torque_rms_nm"],
            "hip_torque": hip_torque(os.path.join(out_dir, "sd.img")),
            "expectations_failed": rep["expectations"]["failed"]}


def pilot_params(h, m):
    return {"pilot_height_m": h, "pilot_mass_kg": m}


def optimised_params(path):
    given, problems = paramfile.load(path)
    if problems:
        raise SystemExit("%s: %s" % (path, problems[0]))
    d = P.defaults()
    return {paramfile.name_of(pid): P.to_value(pid, v) for pid, v in given.items()
            if v != d[pid] or pid in (P.P_PILOT_HEIGHT_M, P.P_PILOT_MASS_KG)}


def model_params(h, m, report):
    """The model's optimum from a --bench-refine report (its file is the refined set)."""
    d = P.defaults()
    out = pilot_params(h, m)
    for name, x in (report.get("model_parameters") or {}).items():
        pid = P.by_name(name)
        if P.from_value(pid, x) != d[pid]:
            out[name] = x
    return out


def verdict(d, o):
    if "error" in d or "error" in o:
        return "bench error"
    ok = []
    ok.append(o["falls"] == 0 and o["loaded_knee_unlocks"] == 0)
    hd, ho = d["hip_torque"]["rms_nm"], o["hip_torque"]["rms_nm"]
    ok.append(hd is not None and ho is not None and ho < hd)
    ok.append(o["crutch_impulse_bw_s"] <= d["crutch_impulse_bw_s"] + 1e-9)
    ok.append(o["torso_torque_rms_nm"] <= d["torso_torque_rms_nm"] + 1e-9)
    names = ("walks", "hip RMS lower", "crutch no higher", "torso no higher")
    bad = [n for n, k in zip(names, ok) if not k]
    return "all met" if not bad else "not met: " + ", ".join(bad)


SETS = (("default", "default"), ("optimised", "model optimum"), ("refined", "bench-refined"))


def table(rows):
    lines = ["| pilot | H m / M kg | opt. s | set | falls | knee unlocks | steps | hip RMS N m "
             "| hip peak N m | crutch BW s | torso RMS N m | min toe m | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for k, label in SETS:
            if k not in r:
                continue
            b = r[k]
            if b is None or "error" in b:
                lines.append("| %s | %.2f / %.0f | %s | %s | %s |||||||||" % (
                    r["pilot"], r["height_m"], r["mass_kg"],
                    ("%.0f" % r["optimise_s"]) if k != "default" else "", label,
                    r.get("why_" + k, "not run") if b is None else "error: %s" % b["error"]))
                continue
            ht = b["hip_torque"]
            lines.append("| %s | %.2f / %.0f | %s | %s | %d | %d | %d | %s | %s | %.2f | %.1f | %s | %s |"
                         % (r["pilot"], r["height_m"], r["mass_kg"],
                            ("%.0f" % r["optimise_s"]) if k != "default" else "", label,
                            b["falls"], b["loaded_knee_unlocks"], b["steps"],
                            "%.1f" % ht["rms_nm"] if ht["rms_nm"] is not None else "-",
                            "%.0f" % ht["peak_nm"] if ht["peak_nm"] is not None else "-",
                            b["crutch_impulse_bw_s"], b["torso_torque_rms_nm"],
                            b["min_toe_clearance_m"], r.get("verdict_" + k, "")))
    return "\n".join(lines) + "\n"


def seeds_table(rows):
    """Default vs bench-refined on the other seeds: the seed-to-seed spread of the verdict."""
    lines = ["| pilot | seed | set | falls | knee unlocks | steps | hip RMS N m | crutch BW s "
             "| torso RMS N m | min toe m | verdict |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        runs = [(0, {"default": r["default"], "refined": r.get("refined"),
                     "verdict": r.get("verdict_refined", "")})]
        runs += sorted((int(k), v) for k, v in r.get("seeds", {}).items())
        if len(runs) < 2:
            continue
        for sd, v in runs:
            for k in ("default", "refined"):
                b = v[k]
                if not b or "error" in b:
                    continue
                ht = b["hip_torque"]["rms_nm"]
                lines.append("| %s | %d | %s | %d | %d | %d | %s | %.2f | %.1f | %s | %s |" % (
                    r["pilot"], sd, k, b["falls"], b["loaded_knee_unlocks"], b["steps"],
                    "%.1f" % ht if ht is not None else "-", b["crutch_impulse_bw_s"],
                    b["torso_torque_rms_nm"], b["min_toe_clearance_m"],
                    v["verdict"] if k == "refined" else ""))
    return "\n".join(lines) + "\n"


def run_pilot(args, name, h, m, d, toml):
    """gait optimize (with --bench-refine unless --no-refine) and the seed-0 bench runs."""
    if os.path.exists(toml):
        os.remove(toml)
    t0 = time.perf_counter()
    cmd = [_py(), "-m", "host_tools", "gait", "optimize", "--height", str(h), "--mass", str(m),
           "--out", toml, "--quiet"] + ([] if args.no_refine else ["--bench-refine"])
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    print("%s: optimize exit %d in %.1f s: %s" % (name, p.returncode, dt,
                                                  (p.stdout + p.stderr).strip()[-200:]),
          flush=True)
    with open(os.path.join(d, "optimised.report.json")) as f:
        opt_report = json.load(f)
    model_ok = opt_report.get("model_converged", opt_report["converged"])
    row = {"pilot": name, "height_m": h, "mass_kg": m, "optimise_s": round(dt, 1),
           "optimise_exit": p.returncode, "model": {"start": opt_report["start"],
                                                    "optimised": opt_report["optimised"],
                                                    "solver": opt_report["solver"],
                                                    "converged": model_ok}}
    if "bench_refinement" in opt_report:
        br = dict(opt_report["bench_refinement"])
        br.pop("history", None)
        row["bench_refinement"] = br
    row["default"] = bench(pilot_params(h, m), os.path.join(d, "bench_default"),
                           "the default gait (%s)" % name)
    print("  default:   %s" % json.dumps({k: row["default"].get(k) for k in
                                           ("falls", "loaded_knee_unlocks", "steps")}),
          flush=True)
    if args.no_refine:
        mset = optimised_params(toml) if p.returncode == 0 else None
    else:
        mset = model_params(h, m, opt_report) if model_ok else None
    row["optimised"] = None
    row["why_optimised"] = "not run (the model did not converge)"
    if mset is not None:
        row["optimised"] = bench(mset, os.path.join(d, "bench_optimised"),
                                 "the model's optimum (%s)" % name)
        row["verdict_optimised"] = verdict(row["default"], row["optimised"])
        print("  model optimum: %s" % json.dumps({k: row["optimised"].get(k) for k in
                                                   ("falls", "loaded_knee_unlocks", "steps")}),
              flush=True)
    if not args.no_refine:
        row["refined"] = None
        br = opt_report.get("bench_refinement", {})
        row["why_refined"] = "not run (%s)" % br.get("stopped", "no refinement")
        if p.returncode == 0:
            row["refined"] = bench(optimised_params(toml), os.path.join(d, "bench_refined"),
                                   "the bench-refined gait (%s)" % name)
            row["verdict_refined"] = verdict(row["default"], row["refined"])
            print("  refined:   %s" % json.dumps({k: row["refined"].get(k) for k in
                                                   ("falls", "loaded_knee_unlocks", "steps")}),
                  flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m host_tools.gaitopt.proof",
                                 description="Optimised vs default gait sets on the bench.")
    ap.add_argument("--out", default="out/gait_optimize", metavar="DIR")
    ap.add_argument("--pilots", type=int, default=len(PILOTS), metavar="N")
    ap.add_argument("--only", action="append", metavar="NAME", help="only this pilot (p05 ...)")
    ap.add_argument("--no-refine", action="store_true",
                    help="the model's optimum only (no bench-in-the-loop refinement)")
    ap.add_argument("--seeds", metavar="S,S", default="",
                    help="also run the default and the bench-refined set on these bench seeds "
                    "(the seed-to-seed spread; DIR/seeds.md)")
    ap.add_argument("--reuse", action="store_true",
                    help="take the pilots' rows from an earlier DIR/results.json (no new "
                    "optimisation or seed-0 runs): with --seeds, add the other seeds only")
    args = ap.parse_args(argv)
    extra = [int(x) for x in args.seeds.split(",") if x.strip()]
    earlier = {}
    if args.reuse:
        with open(os.path.join(args.out, "results.json")) as f:
            earlier = {r["pilot"]: r for r in json.load(f)}
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for name, h, m in PILOTS[:args.pilots]:
        if args.only and name not in args.only:
            if name in earlier:
                rows.append(earlier[name])
            continue
        d = os.path.join(args.out, name)
        os.makedirs(d, exist_ok=True)
        toml = os.path.join(d, "optimised.toml")
        if name in earlier:
            row = earlier[name]
        else:
            row = run_pilot(args, name, h, m, d, toml)
        if extra and row.get("refined") and "error" not in row["refined"]:
            row["seeds"] = {}
            for sd in extra:
                row["seeds"][sd] = {
                    k: bench(pilot_params(h, m) if k == "default" else optimised_params(toml),
                             os.path.join(d, "bench_%s_seed%d" % (k, sd)),
                             "the %s gait (%s, seed %d)" % (k, name, sd), seed=sd)
                    for k in ("default", "refined")}
                row["seeds"][sd]["verdict"] = verdict(row["seeds"][sd]["default"],
                                                      row["seeds"][sd]["refined"])
                print("  seed %d: %s" % (sd, row["seeds"][sd]["verdict"]), flush=True)
        rows.append(row)
        if extra:
            with open(os.path.join(args.out, "seeds.md"), "w") as f:
                f.write(seeds_table(rows))
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(rows, f, indent=1)
        with open(os.path.join(args.out, "table.md"), "w") as f:
            f.write(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
