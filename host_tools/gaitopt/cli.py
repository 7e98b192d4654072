"""`python -m host_tools gait optimize|reproduce` (docs/host_tools.md, docs/optimal_gaits.md).

    gait optimize (--pilot FILE | --height M --mass KG) [--step-length M] [--step-time S]
                  [--torque-margin NM] [--clearance-margin M] [--pilot-rms-max NM]
                  [--max-iter N] --out FILE.toml [--report FILE.json]
    gait reproduce [--out DIR] [--quick]      the seed's Chapter 5 runs and figures

optimize writes a parameter file that `params push` accepts (validated by firmware/params.py
validate, the same table) and a JSON report; it exits 1 and writes no parameter file when the
solver did not converge to a set that meets every constraint.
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
    from host_tools.gaitopt import cycle as C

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
    paramfile.write(args.out, paramfile.dumps(new, header=header))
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
