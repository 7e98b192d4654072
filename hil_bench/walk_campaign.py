"""Walk campaign: a Monte Carlo of the fault-free walk on the dynamic plant (issue 14).

    python -m hil_bench.walk_campaign [--runs N] [--jobs N] [--dask local|ADDRESS] [--out DIR]
                                      [--seed N] [--params FILE] [--scenario FILE] [--corners]
                                      [--list]

Each run plays the walk scenario (hil_bench/scenarios/walk.toml: stand up, first step, 8 steps,
stop, feet together, 2 s standing) on a fresh Bench and a fresh MuJoCo plant, crossing:

  noise seed      the bench seed (encoder / IMU / SD twins' noise), one per run
  pilot size      height from the 5th-percentile woman to the 95th-percentile man, mass from a
                  body-mass index in BMI_RANGE (anthropometry.SIZE_RANGE; the plant's segments
                  follow from height and mass by seed Appendix A)
  step time       across the parameter table's range (Table 4.2: step_time_s 0.9 .. 1.5 s)
  pilot model     strength (crutch force and torso torque bounds) x STRENGTH_RANGE, and the
                  period of the pilot's control law in PILOT_PERIOD_MS (a slower pilot)

Height, step time, strength and pilot period are stratified (each run takes its own slice of
each range, in independent random orders: a Latin hypercube), so 50 runs cover every range
evenly.  --corners adds the corners of the Table 4.2 walking ranges (docs/parameters.md) on the
default pilot.

Measured per run (plant side, hil_bench/metrics.py): steps, falls, loaded-knee unlocks (with the
knee load), the minimum mid-swing toe clearance of every step, heel-strike speeds, hip RMS
tracking error in the active states, crutch impulse, torso torque RMS, the worst standing error
from 1 s after entering standing.  Outputs: DIR/runs/<id>.json per run, DIR/walk_campaign.json
(all runs, the targets, per size class) and DIR/walk_campaign.md (the table).  Exit status 0
when every target is met, 1 otherwise, 2 on bad usage.
"""

import argparse
import json
import math
import os
import sys
import time

WALK_SCENARIO = os.path.join(os.path.dirname(os.path.abspath(__file__)), "scenarios", "walk.toml")
DEFAULT_RUNS = 50
STRENGTH_RANGE = (0.85, 1.15)     # x the pilot model's crutch and torso bounds (docs/plant.md)
PILOT_PERIOD_MS = (2.0, 6.0)      # the pilot law's update period (default 2 ms)
BMI_RANGE = (19.0, 30.0)          # kg/m^2: the body-mass indices the campaign crosses
FAULT_WATCH_S = 4.0               # a run in FAULT is watched this long for a fall, then ends

# Campaign targets (issue 14)
TOE_MIN_M = 0.02
HEEL_P95_MAX_MPS = 0.3
HIP_RMS_MEDIAN_MAX_DEG = 2.0
STAND_ERR_MAX_DEG = 1.0


# ===================================================================================== the runs
def build_runs(n=DEFAULT_RUNS, seed=0, corners=False):
    """The run list: dicts with id, seed, height_m, mass_kg, step_time_s, strength,
    pilot_period_ms and the parameter overrides they imply.  Deterministic for `seed`."""
    import numpy as np

    from firmware import params as P
    from hil_bench.plant import anthropometry as A

    rng = np.random.default_rng(seed)
    lo_h, hi_h = A.SIZE_RANGE["height_m"]
    row = P.TABLE[P.P_STEP_TIME_S]
    lo_t, hi_t = row[4] / row[3], row[5] / row[3]

    def strata():
        return (rng.permutation(n) + rng.random(n)) / n      # one point in each 1/n slice

    uh, ut, us, up = strata(), strata(), strata(), strata()
    bmi = rng.uniform(*BMI_RANGE, n)
    runs = []
    for i in range(n):
        h = round(lo_h + (hi_h - lo_h) * float(uh[i]), 3)
        m = round(float(np.clip(bmi[i] * h * h, *A.SIZE_RANGE["mass_kg"])), 1)
        runs.append({
            "id": "r%02d" % i, "seed": seed * 1000 + i + 1, "height_m": h, "mass_kg": m,
            "step_time_s": round(lo_t + (hi_t - lo_t) * float(ut[i]), 2),
            "strength": round(STRENGTH_RANGE[0] + (STRENGTH_RANGE[1] - STRENGTH_RANGE[0])
                              * float(us[i]), 3),
            # a multiple of the plant's 0.5 ms physics step
            "pilot_period_ms": round(2 * (PILOT_PERIOD_MS[0] + (PILOT_PERIOD_MS[1]
                                                                - PILOT_PERIOD_MS[0])
                                          * float(up[i]))) / 2.0,
            "params": {},
        })
    if corners:
        runs += corner_runs(seed)
    return runs


# Table 4.2's walking parameters: the corners the campaign covers with --corners
CORNER_PARAMS = ("max_hip_flexion_deg", "step_time_s", "double_stance_pct",
                 "time_to_max_flexion_pct")


def corner_runs(seed=0):
    """One run per corner of the CORNER_PARAMS ranges (2^4 = 16), default pilot, default model."""
    from firmware import params as P

    out = []
    ranges = []
    for name in CORNER_PARAMS:
        r = P.TABLE[P.by_name(name)]
        ranges.append((name, r[4] / r[3], r[5] / r[3]))
    for k in range(1 << len(ranges)):
        over = {}
        for j, (name, lo, hi) in enumerate(ranges):
            over[name] = hi if (k >> j) & 1 else lo
        out.append({"id": "c%02d" % k, "seed": seed * 1000 + 500 + k, "height_m": 1.75,
                    "mass_kg": 80.7, "step_time_s": over.pop("step_time_s"), "strength": 1.0,
                    "pilot_period_ms": 2.0, "params": over})
    return out


def size_class(h):
    """'small' / 'medium' / 'large' pilot by height (docs/bench.md section 8)."""
    return "small" if h < 1.64 else ("large" if h >= 1.78 else "medium")


def run_values(spec, base=None):
    """The parameter set a run pushes before boot: `base` (default: the table defaults) with the
    run's pilot height, mass, step time and overrides.  Returns (values, rejections)."""
    from firmware import params as P

    vals = list(base) if base is not None else P.defaults()
    vals[P.P_PILOT_HEIGHT_M] = P.from_value(P.P_PILOT_HEIGHT_M, spec["height_m"])
    vals[P.P_PILOT_MASS_KG] = P.from_value(P.P_PILOT_MASS_KG, spec["mass_kg"])
    vals[P.P_STEP_TIME_S] = P.from_value(P.P_STEP_TIME_S, spec["step_time_s"])
    for name, v in spec.get("params", {}).items():
        vals[P.by_name(name)] = P.from_value(P.by_name(name), v)
    return vals, P.validate(vals)


def run_one(spec, opts):
    """One walk.  Returns the JSON-able result.  Top level so that process pools and Dask
    workers can import it."""
    from firmware import params as P
    from firmware.control import fsm as F
    from firmware.control import supervisor as SV
    from hil_bench import scenario as S
    from hil_bench.bench import Bench
    from hil_bench.metrics import Metrics
    from hil_bench.plant.pilot_intent import PilotBehaviour

    wall0 = time.time()
    sc = S.load(opts.get("scenario") or WALK_SCENARIO)
    vals, bad = run_values(spec, opts.get("base_values"))
    res = dict(spec, size=size_class(spec["height_m"]))
    if bad:
        res["refused"] = ", ".join("%s (%s)" % (P.TABLE[pid][1] if pid >= 0 else "set",
                                                P.REASON_NAMES[r]) for pid, r in bad)
        return res
    b = Bench(plant="dynamic", seed=spec["seed"], values=vals)
    pm = b.plant.pilot
    # the pilot's strength and timing (hil_bench/plant/dynamic.py PilotModel bounds)
    pm.torque_max *= spec["strength"]
    pm.fz_max *= spec["strength"]
    pm.fx_max *= spec["strength"]
    b.plant.pilot_period_s = spec["pilot_period_ms"] / 1000.0
    runner = S.Runner(sc, b)
    pilot = PilotBehaviour(b.plant, runner)
    metrics = Metrics(b, int(sc.max_s * 1000) + 10)

    def after():
        runner.after_tick()
        pilot.after_tick()
        metrics.after_tick()

    b.scheduler.after_tick = after

    fault_t = [None]

    def stop():
        if b.plant.fallen()[0]:
            return True
        # a run that ended in FAULT stops FAULT_WATCH_S later (still upright then, or fallen)
        if b.loop.fsm.state == F.FAULT:
            if fault_t[0] is None:
                fault_t[0] = b.t
            elif b.t >= fault_t[0] + FAULT_WATCH_S:
                return True
        return runner.done_at is not None and b.t >= runner.done_at + sc.end_after_s

    b.run(int(sc.max_s * 1000), stop=stop)
    fallen, why, when = b.plant.fallen()
    effort = b.plant.pilot_effort()
    trips, warns, first = SV.faults_names(b.loop.sup.faults_word())
    toe = [round(x, 4) for x in metrics.toe_steps if math.isfinite(x)]
    res.update({
        "steps": int(b.loop.fsm.steps),
        "fall": bool(fallen),
        "fall_reason": why if fallen else None,
        "fall_t_s": when,
        "final_state": F.STATE_NAMES[b.loop.fsm.state],
        "fault_from": F.STATE_NAMES[b.loop.fsm.fault_from] if b.loop.fsm.state == F.FAULT
        else None,
        "trips": trips,
        # step ends that waited in vain for the feet (docs/fsm.md "Foot evidence at the step
        # ends"): a lift timeout ends the walk in static split stance, the documented safe path
        "lift_timeouts": int(b.loop.fsm.lift_timeouts),
        "contact_timeouts": int(b.loop.fsm.contact_timeouts),
        # walk-on presses in static split stance given up: the back leg never showed unloaded
        # (docs/fsm.md "Starting from static split stance"); the pilot rests there, knees locked
        "start_timeouts": int(b.loop.fsm.start_timeouts),
        "loaded_knee_unlocks": metrics.loaded_unlocks,
        "toe_clearance_per_step_m": toe,
        "toe_clearance_min_m": min(toe) if toe else None,
        "heel_strike_speeds_mps": [round(v, 3) for v in metrics.heel_speeds],
        "hip_rms_deg": round(metrics.hip_rms_error_deg(), 3),
        "standing_err_max_deg": round(metrics.standing_err_max_deg, 3),
        "standing_sway_deg": round(metrics.standing_sway_deg, 3),
        "crutch_impulse_bw_s": round(effort.get("crutch_impulse_bw_s", 0.0), 3),
        "crutch_mean_bw": round(effort.get("crutch_mean_bw", 0.0), 3),
        "torso_torque_rms_nm": round(effort.get("torso_torque_rms_nm", 0.0), 2),
        "sim_s": round(b.t, 3),
        "wall_s": round(time.time() - wall0, 1),
    })
    b.close()
    return res


# ===================================================================================== verdict
def _p(xs, q):
    import numpy as np

    return round(float(np.percentile(xs, q)), 3) if len(xs) else None


def clean(r):
    """A run that meets every per-run target."""
    return (not r.get("refused") and not r["fall"] and not r["loaded_knee_unlocks"]
            and r["final_state"] == "standing"
            and (r["toe_clearance_min_m"] is not None and r["toe_clearance_min_m"] >= TOE_MIN_M))


def evaluate(results):
    """The campaign targets over all runs, and per size class."""
    import numpy as np

    ran = [r for r in results if not r.get("refused")]
    toes = [t for r in ran for t in r["toe_clearance_per_step_m"]]
    heels = [v for r in ran for v in r["heel_strike_speeds_mps"]]
    rms = [r["hip_rms_deg"] for r in ran]
    checks = {
        "runs": len(results),
        "refused": len(results) - len(ran),
        "falls": sum(1 for r in ran if r["fall"]),
        "loaded_knee_unlocks": sum(len(r["loaded_knee_unlocks"]) for r in ran),
        "steps": sum(r["steps"] for r in ran),
        "steps_toe_below_2cm": sum(1 for t in toes if t < TOE_MIN_M),
        "toe_clearance_min_m": round(min(toes), 4) if toes else None,
        "heel_strike_p95_mps": _p(heels, 95),
        "hip_rms_median_deg": round(float(np.median(rms)), 3) if rms else None,
        "standing_err_max_deg": max((r["standing_err_max_deg"] for r in ran), default=None),
        "not_back_to_standing": sum(1 for r in ran if r["final_state"] != "standing"),
        "lift_timeouts": sum(r.get("lift_timeouts", 0) for r in ran),
        "start_timeouts": sum(r.get("start_timeouts", 0) for r in ran),
        "standing_sway_max_deg": max((r.get("standing_sway_deg", 0.0) for r in ran),
                                     default=None),
    }
    checks["passed"] = (checks["refused"] == 0 and checks["falls"] == 0
                        and checks["loaded_knee_unlocks"] == 0
                        and checks["steps_toe_below_2cm"] == 0
                        and checks["not_back_to_standing"] == 0
                        and (checks["heel_strike_p95_mps"] or 0) <= HEEL_P95_MAX_MPS
                        and (checks["hip_rms_median_deg"] or 0) <= HIP_RMS_MEDIAN_MAX_DEG)
    classes = {}
    for r in results:
        c = classes.setdefault(r["size"], {"runs": 0, "clean": 0, "falls": 0, "unlocks": 0,
                                           "refused": 0, "height_m": [9, 0]})
        c["runs"] += 1
        c["height_m"] = [min(c["height_m"][0], r["height_m"]), max(c["height_m"][1],
                                                                   r["height_m"])]
        if r.get("refused"):
            c["refused"] += 1
            continue
        c["clean"] += int(clean(r))
        c["falls"] += int(r["fall"])
        c["unlocks"] += len(r["loaded_knee_unlocks"])
    for c in classes.values():
        c["served"] = c["clean"] == c["runs"]
    return checks, classes


def markdown(results, checks, classes, meta):
    lines = ["# Walk campaign", "",
             "Command: `%s`  " % meta["command"],
             "Scenario %s, dynamic plant, %d runs, %.0f s wall (%s)." % (
                 meta["scenario"], len(results), meta["wall_s"], meta["executor"]), "",
             "| run | seed | H m | M kg | step s | strength | pilot ms | steps | fall | "
             "loaded unlocks (load BW) | min toe per step mm | heel max m/s | hip RMS deg | "
             "stand err deg | stand sway deg | crutch BW*s | torso RMS N*m | end |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        head = "| %s | %d | %.2f | %.1f | %.2f | %.2f | %.1f |" % (
            r["id"], r["seed"], r["height_m"], r["mass_kg"], r["step_time_s"], r["strength"],
            r["pilot_period_ms"])
        if r.get("refused"):
            lines.append(head + " refused: %s |" % r["refused"] + " |" * 10)
            continue
        unl = ", ".join("%.2f" % e["load_bw"] for e in r["loaded_knee_unlocks"][:6]) or "0"
        if len(r["loaded_knee_unlocks"]) > 6:
            unl += " (+%d)" % (len(r["loaded_knee_unlocks"]) - 6)
        toe = " ".join("%.0f" % (1000 * t) for t in r["toe_clearance_per_step_m"]) or "-"
        lines.append(head + " %d | %s | %s | %s | %s | %.2f | %.2f | %.2f | %.2f | %.1f | %s |" % (
            r["steps"], ("**%s**" % r["fall_reason"]) if r["fall"] else "no", unl, toe,
            "%.2f" % max(r["heel_strike_speeds_mps"]) if r["heel_strike_speeds_mps"] else "-",
            r["hip_rms_deg"], r["standing_err_max_deg"], r.get("standing_sway_deg", 0.0),
            r["crutch_impulse_bw_s"],
            r["torso_torque_rms_nm"],
            r["final_state"] + (" (%s)" % ",".join(r["trips"]) if r["trips"] else "")))
    lines += ["", "Targets (issue 14): 0 falls, 0 loaded-knee unlocks, toe clearance >= 2 cm on "
              "every step, heel-strike p95 <= 0.3 m/s, median hip RMS <= 2 deg.", ""]
    for k, v in checks.items():
        lines.append("- %s: %s" % (k, v))
    lines += ["", "| size class | heights m | runs | clean | falls | loaded unlocks | refused | "
              "served |", "|---|---|---|---|---|---|---|---|"]
    for name in ("small", "medium", "large"):
        c = classes.get(name)
        if c:
            lines.append("| %s | %.2f-%.2f | %d | %d | %d | %d | %d | %s |" % (
                name, c["height_m"][0], c["height_m"][1], c["runs"], c["clean"], c["falls"],
                c["unlocks"], c["refused"], "yes" if c["served"] else "no"))
    return "\n".join(lines) + "\n"


def run_campaign(specs, opts, jobs=None, dask=None, progress=None):
    """Every run, in parallel; returns (results in spec order, checks, classes)."""
    jobs = jobs or os.cpu_count() or 1
    progress = progress or (lambda r, i: None)
    # longest first: slow steps and large pilots take longer
    order = sorted(specs, key=lambda s: -s["step_time_s"])
    from hil_bench.executors import run_all
    got = run_all(run_one, order, opts, jobs, dask, progress)
    by_id = {r["id"]: r for r in got}
    results = [by_id[s["id"]] for s in specs]
    checks, classes = evaluate(results)
    return results, checks, classes


# ===================================================================================== CLI
def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m hil_bench.walk_campaign",
        description="Walk campaign: the fault-free walk on the dynamic plant across noise seeds, "
        "pilot sizes (5th-95th percentile), step times and pilot-model strength/timing, in "
        "parallel; writes DIR/walk_campaign.json, DIR/walk_campaign.md and DIR/runs/*.json.  "
        "Exit 0 when every target is met, 1 otherwise, 2 on bad usage.")
    p.add_argument("--runs", type=int, default=DEFAULT_RUNS, metavar="N",
                   help="Monte Carlo runs (default %d)" % DEFAULT_RUNS)
    p.add_argument("--corners", action="store_true",
                   help="add the 16 corners of the Table 4.2 walking ranges (%s)"
                   % ", ".join(CORNER_PARAMS))
    p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="host_tools parameter file applied over the defaults for every run")
    p.add_argument("--scenario", default=WALK_SCENARIO, metavar="FILE",
                   help="scenario TOML (default hil_bench/scenarios/walk.toml)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="parallel worker processes (default: the CPU count)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster at ADDRESS (tcp://host:8786), or 'local' for a "
                   "LocalCluster of --jobs workers")
    p.add_argument("--only", default=None, metavar="ID,...", help="only these run ids")
    p.add_argument("--out", default=os.path.join("out", "walk_campaign"), metavar="DIR",
                   help="output directory (default out/walk_campaign)")
    p.add_argument("--list", action="store_true", help="list the runs and exit")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.runs < 0 or (args.runs == 0 and not args.corners):
        p.exit(2, "%s: error: --runs must be >= 1 (or 0 with --corners)\n" % p.prog)
    if args.jobs is not None and args.jobs < 1:
        p.exit(2, "%s: error: --jobs must be >= 1\n" % p.prog)
    if not os.path.isfile(args.scenario):
        p.exit(2, "%s: error: cannot read scenario %s\n" % (p.prog, args.scenario))
    from firmware import params as P
    from hil_bench import scenario as S

    try:
        S.load(args.scenario)
    except S.ScenarioError as e:
        p.exit(2, "%s: error: %s\n" % (p.prog, e))
    base = None
    if args.params:
        from host_tools import paramfile
        from host_tools.errors import UsageError

        try:
            given, problems = paramfile.load(args.params)
        except UsageError as e:
            p.exit(2, "%s: error: %s\n" % (p.prog, e))
        if problems:
            p.exit(2, "%s: error: %s: %s\n" % (p.prog, args.params, problems[0]))
        base = paramfile.complete(given, P.defaults())
    specs = build_runs(args.runs, args.seed, args.corners)
    if args.only:
        want = set(x.strip() for x in args.only.split(","))
        specs = [s for s in specs if s["id"] in want]
        if not specs:
            p.exit(2, "%s: error: no run matches --only %s\n" % (p.prog, args.only))
    if args.list:
        for s in specs:
            print("%s seed=%d H=%.3f M=%.1f step=%.2f strength=%.3f pilot=%.1f ms %s" % (
                s["id"], s["seed"], s["height_m"], s["mass_kg"], s["step_time_s"], s["strength"],
                s["pilot_period_ms"], s["params"] or ""))
        return 0
    if args.dask:
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            p.exit(2, "%s: error: --dask needs the 'distributed' package\n" % p.prog)
    opts = {"scenario": args.scenario, "base_values": base}
    jobs = args.jobs or os.cpu_count() or 1
    runs_dir = os.path.join(args.out, "runs")
    os.makedirs(runs_dir, exist_ok=True)
    n = len(specs)
    wall0 = time.time()

    def progress(r, i):
        with open(os.path.join(runs_dir, r["id"] + ".json"), "w") as f:
            json.dump(r, f, indent=1)
        print("  [%3d/%d] %s H=%.2f M=%.1f step=%.2f  %s  (%s s, %.0f s elapsed)" % (
            i, n, r["id"], r["height_m"], r["mass_kg"], r["step_time_s"],
            r.get("refused") or "steps=%d fall=%s unlocks=%d toe=%s" % (
                r["steps"], r["fall"], len(r["loaded_knee_unlocks"]), r["toe_clearance_min_m"]),
            r.get("wall_s", "-"), time.time() - wall0), file=sys.stderr, flush=True)

    print("walk campaign: %d runs, dynamic plant, %s" % (
        n, ("dask " + args.dask) if args.dask else "%d local processes" % jobs),
        file=sys.stderr, flush=True)
    results, checks, classes = run_campaign(specs, opts, jobs=jobs, dask=args.dask,
                                            progress=progress)
    meta = {"command": "python -m hil_bench.walk_campaign " + " ".join(
                argv if argv is not None else sys.argv[1:]),
            "scenario": os.path.relpath(args.scenario), "params": args.params,
            "wall_s": time.time() - wall0,
            "executor": ("dask " + args.dask) if args.dask else "%d processes" % jobs}
    with open(os.path.join(args.out, "walk_campaign.json"), "w") as f:
        json.dump({"meta": meta, "checks": checks, "classes": classes, "runs": results}, f,
                  indent=1, default=str)
    md = markdown(results, checks, classes, meta)
    with open(os.path.join(args.out, "walk_campaign.md"), "w") as f:
        f.write(md)
    print(md)
    print("walk campaign: wrote %s/walk_campaign.json, walk_campaign.md, runs/" % args.out,
          file=sys.stderr)
    return 0 if checks["passed"] else 1


if __name__ == "__main__":
    from host_tools import pipes
    pipes.run(main)
