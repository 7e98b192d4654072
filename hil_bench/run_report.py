"""report.json of a bench run: build it, check the scenario's expectations, summarise it.

`build_report` gathers the scheduler's deadline figures, the FSM's path, the plant-side metrics
(hil_bench/metrics.py), the pilot model's effort, the faults injected and detected and the SD
log's completeness into one JSON-able dict; `summary_text` is what `python -m hil_bench run`
prints.  Plots are hil_bench/report.py.
"""

import json
import math
import os

from firmware.control import fsm as F
from hil_bench.bench import LOG_FIRST_BLOCK
from hil_bench.metrics import detections, walking_figures


def _decode_log(image):
    from host_tools import logfmt

    records, rep = logfmt.decode(image[LOG_FIRST_BLOCK * 512:], LOG_FIRST_BLOCK)
    return {"records": len(records), "bad_blocks": len(rep.bad), "seq_gaps": len(rep.seq_gaps),
            "torn_final": rep.torn_final, "error": None if rep.ok() else rep.summary()}


def build_report(sc, b, runner, m, image, plant, seed, realtime):
    sched = b.scheduler.summary()
    fallen, why, when = b.plant.fallen()
    effort = b.plant.pilot_effort()
    log = _decode_log(image)
    injected = runner.injected
    detected = detections(injected, m.fault_events)
    rep = {
        "scenario": sc.name,
        "scenario_file": sc.source,
        "plant": plant,
        "seed": seed,
        "realtime": realtime,
        "ticks": sched["ticks"],
        "sim_s": sched["sim_s"],
        "wall_s": sched["wall_s"],
        "realtime_factor": sched["realtime_factor"],
        "time_split_s": sched["time_split_s"],
        "deadline": sched["deadline"],
        "rt_policy": sched.get("rt_policy"),
        "fsm": {"visited": m.visited, "transitions": [list(x) for x in m.transitions],
                "final_state": b.state_name, "faults": int(b.loop.fault_bits)},
        "gait": {
            "steps": int(b.loop.fsm.steps),
            "falls": 1 if fallen else 0,
            "fall": {"reason": why, "t_s": when} if fallen else None,
            "min_toe_clearance_m": round(m.toe_min, 4) if math.isfinite(m.toe_min) else None,
            "heel_strike_speed_mps": {"max": round(max(m.heel_speeds), 3) if m.heel_speeds else None,
                                      "n": len(m.heel_speeds)},
            "hip_rms_error_deg": round(m.hip_rms_error_deg(), 3),
            "loaded_knee_unlocks": len(m.loaded_unlocks),
            "loaded_knee_unlock_events": m.loaded_unlocks[:20],
            "sitting_down_loaded_unlocks": m.sitting_unlocks,
            "chapter6": walking_figures(m.arrays()),
        },
        "pilot": {
            "crutch_impulse_bw_s": round(effort.get("crutch_impulse_bw_s", 0.0), 3),
            "torso_torque_rms_nm": round(effort.get("torso_torque_rms_nm", 0.0), 3),
            "detail": {k: v for k, v in effort.items() if k != "now"},
        },
        "faults": {"injected": injected, "detected": detected,
                   "fault_bits": int(b.loop.fault_bits), "sensor_flags": int(b.hw.sensor_flags)},
        "log": {"records": log.get("records", 0), "lost": int(b.hw.sd.lost),
                "appended": int(b.hw.sd.accepted()), "error": log.get("error")},
        "app": {"pushes": runner.pushes},
        "scenario_log": runner.log,
    }
    rep["deadline"]["board"] = board_deadline()
    rep["expectations"] = {"failed": check_expectations(sc, rep),
                           "warnings": expectation_warnings(sc, rep)}
    return rep


MCU_JSON = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        "bench", "mcu.json")


def board_deadline(path=MCU_JSON):
    """The deadline in board cycles, from the last Cortex-M measurement (`make mcu-bench`):
    the firmware share of the drivers-stack tick per board, against the 1 ms period.  Measured
    on the scripted session, not on this run: instructions are deterministic there, this run's
    host CPU time is not.  None when bench/mcu.json does not exist."""
    try:
        with open(path) as f:
            mcu = json.load(f)
    except (OSError, ValueError):
        return None
    out = {"source": "%s (%s)" % (os.path.relpath(path), mcu.get("generated_at")), "boards": {}}
    for key, e in mcu.get("estimates", {}).items():
        if "firmware_us" in e:
            out["boards"][key] = {"title": e["title"], "p99_us": e["firmware_us"]["p99"],
                                  "max_us": e["firmware_us"]["max"],
                                  "ticks_within_1ms": e["ticks_within_1ms"],
                                  "met": e["firmware_us"]["p99"] <= 1000.0}
    return out


def expectation_warnings(sc, rep):
    """Figures reported but not a verdict: in virtual time the deadline overruns are host CPU
    time of CPython running the firmware (they change with the host's load)."""
    e = sc.expect
    w = []
    d = rep["deadline"]
    if "max_overruns" in e and not rep["realtime"] and d["overruns"] > int(e["max_overruns"]):
        w.append("host CPU time over the %d us budget on %d ticks (virtual time: the host's "
                 "figure, not a verdict; the firmware's deterministic cost is make mcu-bench's)"
                 % (d["budget_us"], d["overruns"]))
    if "board_deadline" in e and not (d.get("board") or {}).get("boards"):
        w.append("board_deadline %s not checked: no bench/mcu.json (make mcu-bench)"
                 % e["board_deadline"])
    return w


def check_expectations(sc, rep):
    e = sc.expect
    failed = []
    want = e.get("states")
    if want is not None:
        names = list(F.STATE_NAMES[:12]) if want == "all" else list(want)
        missing = [s for s in names if s not in rep["fsm"]["visited"]]
        if missing:
            failed.append("states not visited: %s" % ", ".join(missing))
    if "min_steps" in e and rep["gait"]["steps"] < int(e["min_steps"]):
        failed.append("steps %d < %d" % (rep["gait"]["steps"], int(e["min_steps"])))
    if e.get("no_falls") and rep["gait"]["falls"]:
        failed.append("fall: %s at t=%s s" % (rep["gait"]["fall"]["reason"], rep["gait"]["fall"]["t_s"]))
    if "max_overruns" in e and rep["realtime"] and rep["deadline"]["overruns"] > int(e["max_overruns"]):
        failed.append("deadline overruns %d > %d" % (rep["deadline"]["overruns"], int(e["max_overruns"])))
    board = (rep["deadline"].get("board") or {}).get("boards", {}).get(e.get("board_deadline"))
    if board is not None and not board["met"]:
        failed.append("board deadline: %s p99 %.0f us > 1000 us (bench/mcu.json)"
                      % (board["title"], board["p99_us"]))
    if "loaded_knee_unlocks" in e and rep["gait"]["loaded_knee_unlocks"] > int(e["loaded_knee_unlocks"]):
        failed.append("loaded knee unlocks %d" % rep["gait"]["loaded_knee_unlocks"])
    if "max_log_lost" in e and rep["log"]["lost"] > int(e["max_log_lost"]):
        failed.append("log records lost %d" % rep["log"]["lost"])
    if "final_state" in e and rep["fsm"]["final_state"] != e["final_state"]:
        failed.append("final state %s, expected %s" % (rep["fsm"]["final_state"], e["final_state"]))
    if e.get("faults_detected"):
        missed = len(rep["faults"]["injected"]) - len(rep["faults"]["detected"])
        if missed:
            failed.append("%d injected fault(s) not detected" % missed)
    if rep["log"]["records"] != rep["ticks"]:
        failed.append("SD image decodes to %d records for %d ticks" % (rep["log"]["records"], rep["ticks"]))
    return failed


def summary_text(rep):
    g = rep["gait"]
    d = rep["deadline"]
    lines = [
        "scenario     %s (%s plant, seed %d)" % (rep["scenario"], rep["plant"], rep["seed"]),
        "time         %.1f s simulated in %.1f s wall (x%.1f real time)" % (rep["sim_s"], rep["wall_s"], rep["realtime_factor"]),
        "states       %d of 12 visited: %s" % (len([s for s in rep["fsm"]["visited"] if s != "fault"]), ", ".join(rep["fsm"]["visited"])),
        "steps        %d   falls %d%s" % (g["steps"], g["falls"], (" (%s at %s s)" % (g["fall"]["reason"], g["fall"]["t_s"])) if g["fall"] else ""),
        "tracking     hip RMS error %.2f deg in active states" % g["hip_rms_error_deg"],
        "toe          min mid-swing toe clearance %s m; max heel-strike speed %s m/s" % (g["min_toe_clearance_m"], g["heel_strike_speed_mps"]["max"]),
        "knees        loaded-knee unlocks %d (sitting down, by design: %d)" % (g["loaded_knee_unlocks"], g["sitting_down_loaded_unlocks"]),
        "deadline     firmware p50 %.0f us, p99 %.0f us, max %.0f us; overruns %d (budget %d us)" % (d["firmware_us"]["p50"], d["firmware_us"]["p99"], d["firmware_us"]["max"], d["overruns"], d["budget_us"]),
    ]
    if "jitter_us" in d:
        lines.append("jitter       start jitter p99 %.0f us, max %.0f us" % (d["jitter_us"]["p99"], d["jitter_us"]["max"]))
    lines += [
        "pilot        crutch impulse %.2f BW*s, torso torque RMS %.1f N*m" % (rep["pilot"]["crutch_impulse_bw_s"], rep["pilot"]["torso_torque_rms_nm"]),
        "faults       injected %d, detected %d" % (len(rep["faults"]["injected"]), len(rep["faults"]["detected"])),
        "log          %d records on the SD image for %d ticks, %d lost" % (rep["log"]["records"], rep["ticks"], rep["log"]["lost"]),
    ]
    bd = d.get("board")
    if bd and bd["boards"]:
        lines.append("board        firmware p99 per tick on a Cortex-M (%s): %s" % (bd["source"], "; ".join(
            "%s %.0f us" % (k, v["p99_us"]) for k, v in bd["boards"].items())))
    failed = rep["expectations"]["failed"]
    for w in rep["expectations"].get("warnings", []):
        lines.append("warning      %s" % w)
    lines.append("expectations %s" % ("all met" if not failed else "FAILED: " + "; ".join(failed)))
    return "\n".join(lines)
