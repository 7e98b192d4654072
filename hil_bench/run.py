"""`python -m hil_bench run`: play a scenario on the bench and tell the user what happened.

Writes into --out (default out/): report.json, sd.img (the SD card image, decodable by
`python -m host_tools log decode`), can.asc, and PNG plots (report.py).
"""

import json
import math
import os
import sys
import time

import numpy as np

from firmware import params as P
from firmware.control import fsm as F
from hil_bench import scenario as S
from hil_bench.bench import Bench, LOG_FIRST_BLOCK

ACTIVE = set(s for s in range(12) if F.is_active(s))
# A knee "carries body weight" when its axial load exceeds this share of body weight.
LOADED_KNEE_BW = 0.25
# The swing foot has lifted off when its lowest point is this far above the floor.
SWING_OFF_M = 0.002


class Metrics:
    """Everything measured from the plant side (the firmware's own view is in its log)."""

    def __init__(self, bench, capacity):
        self.b = bench
        self.n = 0
        cols = ("t", "state", "swing", "ref_l", "ref_r", "hip_l", "hip_r", "knee_l", "knee_r",
                "lock_l", "lock_r", "pitch", "tau_l", "tau_r", "toe_l", "toe_r")
        self.cols = {c: np.full(capacity, np.nan, dtype=np.float64) for c in cols}
        self.cap = capacity
        self.visited = []
        self.transitions = []
        self.prev_state = None
        self.prev_engaged = [True, True]
        self.loaded_unlocks = []
        self.sitting_unlocks = 0
        self.toe_min = math.inf
        self.heel_speeds = []
        self.prev_foot = [None, None]
        self.bw = bench.anthro.body_weight_n if hasattr(bench.anthro, "body_weight_n") else 900.0
        self.single_entry = None
        self.swing_off = None
        # supervisor log word changes (t_s, tick, word): fault detection and its latency
        self.fault_events = []
        self._faults_word = 0

    def after_tick(self, _b=None):
        b = self.b
        plant = b.plant
        fsm = b.loop.fsm
        out = b.loop.out
        st = fsm.state
        # The time of the control cycle that just ran, as in the SD log: tick / 1000 (the
        # decoder's t_s).  b.t is already 1 ms further (the world step runs before the tick);
        # scenario at_s is b.t between ticks = the first tick that sees an injected fault.
        t = (b.loop.ticks - 1) / 1000.0
        w = b.loop.sup.faults_word()
        if w != self._faults_word:
            self.fault_events.append((t, b.scheduler.ticks, w))
            self._faults_word = w
        if st != self.prev_state:
            name = F.STATE_NAMES[st]
            if name not in self.visited:
                self.visited.append(name)
            if self.prev_state is not None:
                self.transitions.append((round(t, 3), F.STATE_NAMES[self.prev_state], name))
            if st == F.SINGLE_STANCE:
                self.single_entry = t
                self.swing_off = None
            if st == F.DOUBLE_STANCE and hasattr(plant, "foot_position_m"):
                v = self._foot_speed(fsm.swing)
                if v is not None:
                    self.heel_speeds.append(v)
            self.prev_state = st
        # foot velocity bookkeeping (dynamic plant only)
        if hasattr(plant, "foot_position_m"):
            for leg in range(2):
                self.prev_foot[leg] = (t, plant.foot_position_m(leg)) if self.prev_foot[leg] is None \
                    else (t, plant.foot_position_m(leg), self.prev_foot[leg][1])
        # mid-swing toe clearance of the swing foot: the middle half of the swing proper, from
        # lift-off to the end of single stance.  The FSM's single stance state begins with double
        # stance phase 2, where the back toe is on the ground by design (seed Sec. 4.6; Fig. 6.3:
        # toe-off "around 0.3" of the step), so a window on the state's own time would measure
        # the planted toe.  A foot that has not lifted by 75 % of the state counts with its
        # clearance then (a scuffing swing is not hidden).
        if st == F.SINGLE_STANCE and self.single_entry is not None:
            dur = fsm.plan.duration_ms[F.SINGLE_STANCE] / 1000.0
            c = plant.toe_clearance_m(fsm.swing)
            if self.swing_off is None and c > SWING_OFF_M:
                self.swing_off = t
            t_end = self.single_entry + dur
            if self.swing_off is not None and t_end > self.swing_off:
                frac = (t - self.swing_off) / (t_end - self.swing_off)
                if 0.25 <= frac <= 0.75:
                    self.toe_min = min(self.toe_min, c)
            elif dur > 0 and (t - self.single_entry) / dur >= 0.75:
                self.toe_min = min(self.toe_min, c)
        # loaded-knee unlock: the clutch lets go while the knee carries weight
        for leg in range(2):
            eng = bool(b.knee_twins[leg].clutch_engaged)
            if self.prev_engaged[leg] and not eng:
                load = plant.knee_load_n(leg)
                if load > LOADED_KNEE_BW * self.bw:
                    if st == F.SITTING_DOWN:
                        self.sitting_unlocks += 1   # the seed's design: see docs/bench.md
                    else:
                        self.loaded_unlocks.append({"t_s": round(t, 3), "leg": leg,
                                                    "state": F.STATE_NAMES[st],
                                                    "load_bw": round(load / self.bw, 3)})
            self.prev_engaged[leg] = eng
        if self.n < self.cap:
            c = self.cols
            i = self.n
            c["t"][i] = t
            c["state"][i] = st
            c["swing"][i] = fsm.swing
            c["ref_l"][i] = out[2] / 1000.0
            c["ref_r"][i] = out[3] / 1000.0
            c["hip_l"][i] = plant.hip_angle_deg(0)
            c["hip_r"][i] = plant.hip_angle_deg(1)
            c["knee_l"][i] = plant.knee_angle_deg(0)
            c["knee_r"][i] = plant.knee_angle_deg(1)
            c["lock_l"][i] = b.knee_twins[0].clutch_engaged
            c["lock_r"][i] = b.knee_twins[1].clutch_engaged
            c["pitch"][i] = plant.torso_pitch_deg()
            c["tau_l"][i] = out[0] / 1000.0
            c["tau_r"][i] = out[1] / 1000.0
            c["toe_l"][i] = plant.toe_clearance_m(0)
            c["toe_r"][i] = plant.toe_clearance_m(1)
            self.n += 1

    def _foot_speed(self, leg):
        p = self.prev_foot[leg]
        if p is None or len(p) < 3:
            return None
        t, (x1, z1), (x0, z0) = p
        dt = 0.001
        return math.hypot(x1 - x0, z1 - z0) / dt

    def arrays(self):
        return {k: v[: self.n] for k, v in self.cols.items()}

    def hip_rms_error_deg(self):
        a = self.arrays()
        mask = np.isin(a["state"], list(ACTIVE))
        if not mask.any():
            return 0.0
        e = np.concatenate([(a["ref_l"] - a["hip_l"])[mask], (a["ref_r"] - a["hip_r"])[mask]])
        return float(np.sqrt(np.mean(e * e)))


def walking_figures(a):
    """What the seed's Chapter 6 shows about its walking, measured on the bench (docs/bench.md):
    per single stance of continuous walking, the step period (entry to entry), whether the
    stance knee stayed locked and straight-or-extending (Fig. 6.4: "The stance knee is locked
    throughout the entire single stance phase"), the time from the swing hip's peak velocity to
    the swing knee's peak flexion (Fig. 6.4: "The swing knee peaks around the point of maximum
    velocity for the swing hip"), and the R^2 of a straight line through the stance hip angle
    (Fig. 6.3: "The stance hip angle ... is roughly linear in single stance").  `a` are the
    Metrics arrays."""
    t, st, sw = a["t"], a["state"].astype(int), a["swing"].astype(int)
    if len(t) < 3:
        return {"n_single_stance": 0}
    hip = np.stack([a["hip_l"], a["hip_r"]])
    knee = np.stack([a["knee_l"], a["knee_r"]])
    lock = np.stack([a["lock_l"], a["lock_r"]])
    ss = st == F.SINGLE_STANCE
    edges = np.flatnonzero(np.diff(ss.astype(np.int8)) != 0) + 1
    starts = [int(i) for i in edges if ss[i]]
    ends = [int(i) for i in edges if not ss[i]]
    r2s, lags, peaks, locked, flex_rise = [], [], [], [], []
    for s0 in starts:
        later = [x for x in ends if x > s0]
        if not later or later[0] - s0 < 20:
            break
        s1 = later[0]
        w = sw[s0]
        k = 1 - w
        tt = t[s0:s1]
        sh = hip[k, s0:s1]
        fit = np.polyval(np.polyfit(tt, sh, 1), tt)
        var = float(np.sum((sh - sh.mean()) ** 2))
        r2s.append(1.0 - float(np.sum((sh - fit) ** 2)) / var if var > 0 else 0.0)
        v = np.gradient(hip[w, s0:s1], tt)
        lags.append(1000.0 * float(tt[int(np.argmax(knee[w, s0:s1]))] - tt[int(np.argmax(v))]))
        peaks.append(float(np.max(knee[w, s0:s1])))
        locked.append(float(np.mean(lock[k, s0:s1])))
        stk = knee[k, s0:s1]
        flex_rise.append(float(np.max(stk[1:] - np.minimum.accumulate(stk)[:-1])))
    periods = np.diff(t[starts]) if len(starts) > 1 else np.zeros(0)
    # continuous walking only: a pause in static split stance makes a longer period
    cont = periods[periods < 2.0 * float(np.median(periods))] if len(periods) else periods

    def stats(x, nd=3):
        return {"min": round(float(np.min(x)), nd), "mean": round(float(np.mean(x)), nd),
                "max": round(float(np.max(x)), nd)} if len(x) else None
    return {"n_single_stance": len(r2s),
            "step_period_s": stats(cont),
            "stance_knee_locked_fraction": round(min(locked), 4) if locked else None,
            "stance_knee_max_flexion_gain_deg": round(max(flex_rise), 2) if flex_rise else None,
            "swing_knee_peak_deg": stats(peaks, 1),
            "swing_knee_peak_after_hip_peak_velocity_ms": stats(lags, 0),
            "stance_hip_linear_r2": stats(r2s)}


def pilot_intent(fired, intent):
    """The pilot model's intent after the scenario's pilot did `fired` = (t, state, what):
    a pilot who presses forward while bent forward has decided to stand up (seed Sec. 4.4:
    bent forward "switches into the standing up state with a forward command") and pushes on
    the crutches when the hips start to extend; any backward press means staying seated.
    Releases, parameter pushes and fault injections leave the intent as it was."""
    _t, state, what = fired
    if what in ("click forward", "press forward"):
        if state == "bent_forward":
            return "stand_up"
        if state in ("static_split_stance", "standing"):
            # first step or walking on: the pilot leans into the progression and stays leaning
            # in the split stance that follows, preparing the next step (seed Sec. 6.2: the
            # pilot "is able to manipulate his or her body in the suit in order to prepare for
            # the next step")
            return "walk"
        return "stay"
    if what in ("click backward", "press backward"):
        # backward from split stance = feet together: weight onto the back foot (Sec. 4.5)
        return "feet_together" if state == "static_split_stance" else "stay"
    if what == "release forward":
        return "stay"
    return intent


def _progress(b, runner, metrics, every_s, wall0):
    def report(sched):
        if sched.ticks % int(every_s * 1000) == 0:
            wall = time.time() - wall0
            print("  t=%6.1f s  %-20s steps=%-3d falls=%d  x%.1f real time"
                  % (b.t, b.state_name, b.loop.fsm.steps, int(b.plant.fallen()[0]),
                     b.t / wall if wall > 0 else 0), file=sys.stderr, flush=True)
    return report


def run(scenario, plant=None, seed=None, realtime=False, out="out", ble=None, can_log=True,
        can_interface=None, duration=None, quiet=False, values=None, progress_s=5.0, wired=None,
        listeners=(), plots=True):
    """Run `scenario` (a Scenario); returns the report dict (also written to out/).
    listeners: callables f(bench) run after every tick (campaigns watch or act through them)."""
    plant = plant or scenario.plant
    seed = scenario.seed if seed is None else seed
    os.makedirs(out, exist_ok=True)
    vals = values if values is not None else P.defaults()
    for name, v in scenario.params.items():
        pid = P.by_name(name)
        if pid < 0:
            raise S.ScenarioError("%s: unknown parameter %r in [params]" % (scenario.source, name))
        vals[pid] = P.from_value(pid, v)
    bad = P.validate(vals)
    if bad:
        raise S.ScenarioError("%s: [params] rejected: %s" % (scenario.source, ", ".join(
            "%s (%s)" % (P.TABLE[pid][1] if pid >= 0 else "set", P.REASON_NAMES[r]) for pid, r in bad)))
    can_path = os.path.join(out, "can.asc") if can_log else None
    b = Bench(plant=plant, seed=seed, values=vals, realtime=realtime, can_log=can_path,
              can_interface=can_interface)
    runner = S.Runner(scenario, b)
    max_s = duration if duration is not None else scenario.max_s
    metrics = Metrics(b, int(max_s * 1000) + 10)
    bridge = None
    if ble:
        from hil_bench import links
        port = links.open_port(ble)
        bridge = links.AppBridge(b.ble_twin, port)
        b.tick_listeners.append(bridge.pump)
        print("bench: BLE app channel on %s" % port.describe(), file=sys.stderr, flush=True)
        key_path = _write_bench_key(b, out)
        print("bench: the bench device's app key is in %s (host tools: --key %s)"
              % (key_path, key_path), file=sys.stderr, flush=True)

    pilot = getattr(b.plant, "pilot", None)
    if pilot is not None:
        pilot.intent = "stay"
    n_fired = [0]
    for fn in listeners:
        b.tick_listeners.append(fn)

    if wired:
        print("bench: wired provisioning UART on %s" % b.expose_wired(wired), file=sys.stderr,
              flush=True)

    def after():
        runner.after_tick()
        if pilot is not None and len(runner.log) != n_fired[0]:
            n_fired[0] = len(runner.log)
            pilot.intent = pilot_intent(runner.log[-1], pilot.intent)
            if runner.log[-1][1:] == ("standing", "click backward") and \
                    hasattr(b.plant, "place_chair_behind"):
                b.plant.place_chair_behind()   # the therapist brings the wheelchair
        metrics.after_tick()

    b.scheduler.after_tick = after
    wall0 = time.time()
    end_after = scenario.end_after_s

    def stop():
        if b.plant.fallen()[0] and duration is None:
            return True
        if duration is not None:
            return False
        return runner.done_at is not None and b.t >= runner.done_at + end_after

    if not quiet:
        print("bench: scenario %r, %s plant, %s time, seed %d"
              % (scenario.name, plant, "real" if realtime else "virtual", seed), file=sys.stderr)
    try:
        b.run(int(max_s * 1000), stop=stop,
              progress=None if quiet else _progress(b, runner, metrics, progress_s, wall0),
              )
    except KeyboardInterrupt:
        print("bench: interrupted at t=%.1f s" % b.t, file=sys.stderr)
    finally:
        if bridge is not None:
            bridge.port.close()
    # drain the log: seal the partial block and write everything to the card
    for _ in range(200):
        if b.hw.sd.close() == 0:
            break
        b.sd_twin.advance(10000) if b.sd_twin._clock is None else None
        b.t += 0.01
    b.close()
    image = b.sd_image()
    with open(os.path.join(out, "sd.img"), "wb") as f:
        f.write(image)
    report = build_report(scenario, b, runner, metrics, image, plant, seed, realtime)
    with open(os.path.join(out, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    try:
        from hil_bench import report as R
        if plots:
            R.plot_all(metrics.arrays(), out, b.loop.plans[b.loop.active_plan])
    except Exception as e:  # plots are a convenience: never lose the report over them
        print("bench: plots failed: %s" % e, file=sys.stderr)
    return report


def _write_bench_key(b, out):
    """The bench device is provisioned with the documented test key (docs/security.md); write
    it as a host key file (mode 0600, the format of `host_tools key generate`)."""
    path = os.path.join(out, "bench.key")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("# Phoenix bench device key (documented test key, docs/security.md)\n")
        f.write(b.app_key.hex() + "\n")
    os.chmod(path, 0o600)
    return path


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
                "appended": int(b.hw.sd.records), "error": log.get("error")},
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


def detections(injected, fault_events):
    """For each injected fault: the first supervisor trip or warning bit that appeared after it
    (not set when it was injected), with the latency in ms.  Returns the detected ones."""
    from firmware.control import supervisor as SV

    out = []
    for f in injected:
        t0 = f["at_s"]
        before = 0
        for t, _tick, w in fault_events:
            if t <= t0:
                before = w
        for t, _tick, w in fault_events:
            if t <= t0:
                continue
            new = (w & ~before) & ((1 << SV.FIRST_SHIFT) - 1)
            if new:
                trips, warns, _ = SV.faults_names(new)
                out.append(dict(f, latency_ms=int(round((t - t0) * 1000)), trips=trips,
                                warnings=warns))
                break
    return out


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
