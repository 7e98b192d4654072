"""`python -m host_tools gait optimize|reproduce` (docs/host_tools.md, docs/optimal_gaits.md).

    gait optimize (--pilot FILE | --height M --mass KG) [--step-length M] [--step-time S]
                  [--torque-margin NM] [--clearance-margin M] [--pilot-rms-max NM]
                  [--max-iter N] [--bench-refine [--bench-budget S]]
                  --out FILE.toml [--report FILE.json]
    gait reproduce [--out DIR] [--quick]      the seed's Chapter 5 runs and figures

optimize writes a parameter file that `params push` accepts (validated by firmware/params.py
validate, the same table) and a JSON report; it exits 1 and writes no parameter file when the
solver did not converge to a set that meets every constraint.  With --bench-refine the model's
optimum (or the starting set) is the start of a bench-in-the-loop search (refine.py: runs of the
default walking scenario on the dynamic plant, within --bench-budget seconds for the whole
command, default 300 = the issue's 5 min per pilot); the file is then the best set that beats the
default set on the bench under its constraints, and exit 1 (no file) when no evaluated set does.
"""
import json
import math
import os
import sys

import numpy as np

from firmware import params as P
from host_tools import paramfile
from host_tools.errors import UsageError, progress

EXIT_NOT_CONVERGED = 1


def _values_for(args):
    if args.pilot:
        if args.height is not None or args.mass is not None:
            raise UsageError("gait optimize: give --pilot FILE or --height/--mass, not both")
        given, problems = paramfile.load(args.pilot)
        if problems:
            raise UsageError("%s: %s" % (args.pilot, problems[0]))
        if P.P_PILOT_HEIGHT_M not in given or P.P_PILOT_MASS_KG not in given:
            raise UsageError("%s: needs pilot_height_m and pilot_mass_kg" % args.pilot)
        values = paramfile.complete(given, P.defaults())
    else:
        if args.height is None or args.mass is None:
            raise UsageError("gait optimize: give --pilot FILE, or both --height M and --mass KG")
        values = P.defaults()
        for pid, x, name in ((P.P_PILOT_HEIGHT_M, args.height, "--height"),
                             (P.P_PILOT_MASS_KG, args.mass, "--mass")):
            values[pid] = _stored(pid, x, name)
    if args.step_length is not None:
        values[P.P_STEP_LENGTH_M] = _stored(P.P_STEP_LENGTH_M, args.step_length, "--step-length")
    if args.step_time is not None:
        values[P.P_STEP_TIME_S] = _stored(P.P_STEP_TIME_S, args.step_time, "--step-time")
    problems = paramfile.check(values)
    if problems:
        raise UsageError("pilot/step parameters rejected by the device's table: %s" % problems[0])
    return values


def _stored(pid, x, flag):
    if not math.isfinite(x):
        raise UsageError("%s: not a finite number" % flag)
    row = paramfile.row(pid)
    v = P.from_value(pid, x)
    if not (row[4] <= v <= row[5]):
        raise UsageError("%s %g outside the table's range %s" % (flag, x, paramfile.allowed_text(pid)))
    return v


def _phase_report(r):
    out = {}
    for name, ph in r["phases"].items():
        out[name] = {k: ({kk: round(vv, 2) for kk, vv in v.items()} if isinstance(v, dict)
                         else round(float(v), 3)) for k, v in ph.items()}
    return out


def _summary(r):
    return {"hip_rms_nm": round(r["hip_rms_nm"], 2), "hip_peak_nm": round(r["hip_peak_nm"], 2),
            "pilot_effort_rms_nm": round(r["pilot_rms_nm"], 2),
            "crutch_impulse_bw_s_per_step": round(r["crutch_impulse_bw_s"], 4),
            "toe_clearance_m": round(r["ss"]["toe_clearance_m"], 4),
            "heel_strike": {"foot_mm": round(r["ss"]["strike_foot_mm"], 2),
                            "heel_speed_m_s": round(r["ss"]["strike_speed_m_s"], 3)},
            "double_stance": {"back_toe_lift_end_mm": round(r["ds"]["back_toe_lift_end_mm"], 2),
                              "back_toe_min_mm": round(r["ds"]["back_toe_min_mm"], 2),
                              "front_heel_force_peak_bw": round(float(
                                  np.max(r["ds"]["heel_force"][:, 1])) / r["bw_n"], 3),
                              "front_knee_clutch_peak_nm": round(float(
                                  np.max(np.abs(r["ds"]["clutch_tau"][:, 0]))), 1),
                              "front_shank_deg": [round(x, 2) for x in
                                                  r["ds"]["front_shank_deg"]]},
            "point5_deg": round(r["plan"].nodes[8 + 1] / 1000.0, 3),
            "phases": _phase_report(r)}


def cmd_optimize(args):
    import time

    from host_tools.gaitopt import cycle as C

    t_command = time.perf_counter()
    values = _values_for(args)
    if args.max_iter < 1:
        raise UsageError("--max-iter must be at least 1")
    say = (lambda m: None) if args.quiet else progress
    h = P.to_value(P.P_PILOT_HEIGHT_M, values[P.P_PILOT_HEIGHT_M])
    m = P.to_value(P.P_PILOT_MASS_KG, values[P.P_PILOT_MASS_KG])
    say("gait optimize: pilot %.3f m / %.1f kg, step %.3f s, %d parameters, COBYLA <= %d "
        "evaluations" % (h, m, P.to_value(P.P_STEP_TIME_S, values[P.P_STEP_TIME_S]),
                         len(C.DECISION), args.max_iter))
    try:
        prob = C.Problem(values, torque_margin_nm=args.torque_margin,
                         clearance_margin_m=args.clearance_margin,
                         pilot_rms_max_nm=args.pilot_rms_max)
    except ValueError as e:
        raise UsageError("gait optimize: %s" % e)
    if prob.baseline is None:
        raise UsageError("gait optimize: the starting set gives no feasible gait for this pilot")
    say("  start: hip RMS %.1f N m, peak %.1f N m, pilot effort RMS %.1f"
        % (prob.baseline["hip_rms_nm"], prob.baseline["hip_peak_nm"],
           prob.baseline["pilot_rms_nm"]))

    def prog(n, r):
        if "infeasible" not in r:
            say("  %4d evaluations: hip RMS %.2f N m, peak %.1f N m" % (n, r["hip_rms_nm"],
                                                                     r["hip_peak_nm"]))
    sol = prob.solve(maxiter=args.max_iter, progress=prog)
    new = sol["values"]
    problems = paramfile.check(new)
    converged = sol["converged"] and not problems
    refined = None
    model_converged = converged
    if args.bench_refine:
        # the search starts at the model's optimum when the model converged; otherwise (and
        # when the bench prefers it) at the starting set (refine.Refinement.solve)
        from host_tools.gaitopt import refine as RF
        say("  bench refinement (%s, seeds %s, budget %.0f s for the command)%s"
            % (os.path.relpath(RF.WALK_SCENARIO, RF.ROOT), "/".join(map(str, RF.REFINE_SEEDS)),
               args.bench_budget,
               "" if converged else ": the model did not converge, the search starts at the "
               "starting set"))
        ref = RF.Refinement(values, new if converged else values, budget_s=args.bench_budget,
                            progress=say)
        refined = ref.solve(t_start=t_command)
    report = {
        "pilot": {"height_m": h, "mass_kg": m},
        "solver": {"method": "scipy.optimize COBYLA", "success": sol["success"],
                   "status": sol["status"], "message": sol["message"], "result": sol["picked"],
                   "evaluations": sol["iterations"], "seconds": round(sol["seconds"], 2),
                   "max_evaluations": args.max_iter},
        "converged": converged,
        "constraints_met": sol["feasible"],
        "margins": {k: round(float(v), 4) for k, v in (sol["margins"] or {}).items()},
        "limits": {"hip_peak_nm": C.HIP_PEAK_NM, "hip_continuous_nm": C.HIP_CONTINUOUS_NM,
                   "toe_clearance_m": C.TOE_CLEARANCE_M, "torque_margin_nm": args.torque_margin,
                   "clearance_margin_m": args.clearance_margin,
                   "pilot_rms_max_nm": round(prob.pilot_rms_max, 2)},
        "start": _summary(prob.baseline),
        "optimised": _summary(sol["result"]) if "infeasible" not in sol["result"] else None,
        "parameters": {P.TABLE[p][1]: P.to_value(p, new[p]) for p in C.DECISION},
        "parameter_file": os.path.abspath(args.out) if converged else None,
        "validation": problems,
    }
    if refined is not None:
        report["model_converged"] = model_converged
        report["model_parameters"] = report["parameters"] if model_converged else None
        report["bench_refinement"] = {
            "method": "scipy.optimize COBYLA over %s, bench runs of %s (seed %s) as evaluations"
                      % (", ".join(P.TABLE[p][1] for p in RF.REFINE_DECISION),
                         os.path.relpath(RF.WALK_SCENARIO, RF.ROOT), refined["seed"]),
            "constraints": "against the default set on the same run: no fall, no loaded-knee "
                           "unlock, every step, seated at the end; crutch impulse and torso "
                           "torque RMS %.1f %% below, minimum mid-swing toe clearance no lower, "
                           "hip torque RMS within the drive's continuous 41.9 N m; hip torque "
                           "RMS lower" % (100 * RF.EFFORT_MARGIN),
            "start": refined["start"], "stopped": refined["stopped"], "bench_runs": refined["bench_runs"],
            "seconds": refined["seconds"], "budget_s": args.bench_budget,
            "reference": refined["reference"], "best": refined["best"],
            "history": refined["history"]}
        if refined["best_values"] is None:
            converged = False
            report["converged"] = False
            report["parameter_file"] = None
        else:
            new = refined["best_values"]
            problems = paramfile.check(new)
            converged = not problems
            report["converged"] = converged
            report["parameters"] = {P.TABLE[p][1]: P.to_value(p, new[p]) for p in C.DECISION}
            report["parameter_file"] = os.path.abspath(args.out) if converged else None
            report["validation"] = problems
            try:   # what the model says of the refined set (its constraints may now be missed)
                rm = prob.cm.evaluate(new)
                report["bench_refinement"]["model_of_refined"] = _summary(rm)
                report["bench_refinement"]["model_margins_of_refined"] = {
                    k: round(float(v), 4) for k, v in prob.margins(rm).items()}
            except C.Infeasible as e:
                report["bench_refinement"]["model_of_refined"] = {"infeasible": str(e)}
    rpath = args.report or (os.path.splitext(args.out)[0] + ".report.json")
    with open(rpath, "w", encoding="utf-8") as f:
        json.dump(report, f, indent=1)
    o = report["optimised"]
    if o:
        for name, ph in o["phases"].items():
            roles = list(ph["hip_peak_nm"])
            say("  %-14s hip peak %s %.1f / %s %.1f N m, RMS %.1f / %.1f N m"
                % (name, roles[0], ph["hip_peak_nm"][roles[0]], roles[1],
                   ph["hip_peak_nm"][roles[1]], ph["hip_rms_nm"][roles[0]],
                   ph["hip_rms_nm"][roles[1]]))
    say("  margins: " + ", ".join("%s %+.3g" % kv for kv in report["margins"].items()))
    if not converged:
        if refined is not None:
            why = problems[0] if problems else ("no set beat the default set on the bench: %s"
                                                % refined["stopped"])
        else:
            why = problems[0] if problems else ("constraints not met" if not sol["feasible"]
                                                else sol["message"])
        print("gait optimize: did not converge (%s, %d evaluations); no parameter file written; "
              "report %s" % (why, sol["iterations"], rpath), file=sys.stderr)
        return EXIT_NOT_CONVERGED  # an older file at --out is left as it was
    header = ["Optimised gait (host_tools gait optimize, docs/optimal_gaits.md)",
              "pilot %.3f m / %.1f kg; model hip RMS %.2f -> %.2f N m, peak %.1f -> %.1f N m"
              % (h, m, prob.baseline["hip_rms_nm"], o["hip_rms_nm"], prob.baseline["hip_peak_nm"],
                 o["hip_peak_nm"]),
              "COBYLA %d evaluations, %.1f s; report %s" % (sol["iterations"], sol["seconds"],
                                                            os.path.basename(rpath))]
    if refined is not None:
        b, r0 = refined["best"], refined["reference"]
        if not model_converged:
            header[1] = "pilot %.3f m / %.1f kg; the model did not converge (report)" % (h, m)
        header.append("bench-refined (default scenario, seed %d): bench hip RMS %.2f -> %.2f N m, "
                      "%d bench runs, %.0f s" % (refined["seed"], r0["hip_rms_nm"], b["hip_rms_nm"],
                                                 refined["bench_runs"], refined["seconds"]))
    paramfile.write(args.out, paramfile.dumps(new, header=header))
    if refined is not None:
        print("gait optimize: wrote %s (bench-refined: bench hip RMS %.2f -> %.2f N m on the default "
              "scenario, seed %d), report %s" % (args.out, refined["reference"]["hip_rms_nm"],
                                                  refined["best"]["hip_rms_nm"], refined["seed"],
                                                  rpath))
        return 0
    print("gait optimize: wrote %s (hip RMS %.2f -> %.2f N m in the model), report %s"
          % (args.out, prob.baseline["hip_rms_nm"], o["hip_rms_nm"], rpath))
    return 0


def cmd_reproduce(args):
    from host_tools.gaitopt import reproduce

    return reproduce.main(args.out, quick=args.quick, quiet=args.quiet)


def register(sub):
    p = sub.add_parser("gait", help="optimal gaits per pilot (seed Chapter 5)",
                       description="Optimal gaits per pilot (seed Chapter 5, docs/optimal_gaits.md).")
    gs = p.add_subparsers(dest="gait_command", required=True, metavar="SUBCOMMAND",
                          parser_class=type(p))
    o = gs.add_parser("optimize", help="optimise the walking parameters for a pilot",
                      description="Optimise the device's walking parameters (Table 4.2) for a "
                      "pilot on the seed's 5-link model; writes a parameter file that `params "
                      "push` accepts, and a JSON report.  Exit 1 (no file) if not converged.")
    o.add_argument("--pilot", metavar="FILE", help="parameter file with pilot_height_m, "
                   "pilot_mass_kg (and optional segment lengths)")
    o.add_argument("--height", type=float, metavar="M", help="pilot height (m)")
    o.add_argument("--mass", type=float, metavar="KG", help="pilot mass (kg)")
    o.add_argument("--step-length", type=float, metavar="M", help="step length (m); default "
                   "from Eq. 4.2")
    o.add_argument("--step-time", type=float, metavar="S", help="step time (s); default the "
                   "table's")
    o.add_argument("--torque-margin", type=float, default=0.0, metavar="NM",
                   help="keep hip peak and RMS this far below 152 / 41.9 N m (default 0)")
    o.add_argument("--clearance-margin", type=float, default=0.0, metavar="M",
                   help="toe clearance above the 2 cm minimum (default 0)")
    o.add_argument("--pilot-rms-max", type=float, default=None, metavar="NM",
                   help="bound on the pilot's RMS effort (default: the starting set's)")
    o.add_argument("--max-iter", type=int, default=300, metavar="N",
                   help="cap on the solver's cost evaluations (default 300; COBYLA uses at least "
                   "one per parameter + 2)")
    o.add_argument("--bench-refine", action="store_true",
                   help="refine the model's optimum on the bench (default-scenario runs on the "
                   "dynamic plant, derivative-free; docs/optimal_gaits.md)")
    o.add_argument("--bench-budget", type=float, default=300.0, metavar="S",
                   help="wall-time budget of the whole command with --bench-refine (default "
                   "300 s)")
    o.add_argument("--out", required=True, metavar="FILE.toml", help="parameter file to write")
    o.add_argument("--report", metavar="FILE.json", help="report (default FILE.report.json)")
    o.add_argument("--quiet", action="store_true", help="no progress output")
    o.set_defaults(func=cmd_optimize)
    r = gs.add_parser("reproduce", help="the seed's Chapter 5 runs and figures",
                      description="Reproduce seed Sec. 5.1 (parametric) and 5.2 (discretised): "
                      "figures and numbers into DIR.")
    r.add_argument("--out", default="out/gaitopt", metavar="DIR", help="output directory")
    r.add_argument("--quick", action="store_true", help="small problems (for tests)")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.set_defaults(func=cmd_reproduce)
