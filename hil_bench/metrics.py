"""Plant-side measurements of a bench run: what the pilot + Phoenix did, tick by tick.

`Metrics` is called after every bench tick (hil_bench/run.py, hil_bench/campaign.py,
hil_bench/walk_campaign.py) and keeps per-tick arrays plus event lists: states visited, loaded
knee unlocks (the plant's knee load when a clutch lets go), mid-swing toe clearance, heel-strike
speed, supervisor log-word changes.  `walking_figures` turns the arrays into the seed's Chapter 6
figures; `detections` matches injected faults with the supervisor bits that followed them.
The firmware's own view of the same run is its SD log.
"""

import math

import numpy as np

from firmware.control import fsm as F
from firmware.control import loop as L

ACTIVE = set(s for s in range(12) if F.is_active(s))
# A knee "carries body weight" when its axial load exceeds this share of body weight.
LOADED_KNEE_BW = 0.25
# The swing foot has lifted off when its lowest point is this far above the floor.
SWING_OFF_M = 0.002
# Standing "holds still" (issue 14): within 1 deg of the set point from 1 s after the transition.
STAND_SETTLE_MS = 1000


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
        # per swing (one entry per single stance): its mid-swing minimum toe clearance
        self.toe_steps = []
        # standing: the largest |reference - hip| once standing has lasted STAND_SETTLE_MS
        self.standing_err_max_deg = 0.0
        # ... and how much the hips moved there: the largest peak-to-peak hip angle of one
        # standing episode from STAND_SETTLE_MS on (a still hold has ~0, whatever its offset)
        self.standing_sway_deg = 0.0
        self._stand_lo = [math.inf, math.inf]
        self._stand_hi = [-math.inf, -math.inf]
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
                self.toe_steps.append(math.inf)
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
                    self.toe_steps[-1] = min(self.toe_steps[-1], c)
            elif dur > 0 and (t - self.single_entry) / dur >= 0.75:
                self.toe_min = min(self.toe_min, c)
                self.toe_steps[-1] = min(self.toe_steps[-1], c)
        if st == F.STANDING and fsm.changed:
            self._stand_lo = [math.inf, math.inf]
            self._stand_hi = [-math.inf, -math.inf]
        if st == F.STANDING and fsm.t_ms >= STAND_SETTLE_MS:
            for leg in range(2):
                q = plant.hip_angle_deg(leg)
                e = abs(out[L.O_REF_L + leg] / 1000.0 - q)
                if e > self.standing_err_max_deg:
                    self.standing_err_max_deg = e
                self._stand_lo[leg] = min(self._stand_lo[leg], q)
                self._stand_hi[leg] = max(self._stand_hi[leg], q)
                self.standing_sway_deg = max(self.standing_sway_deg,
                                             self._stand_hi[leg] - self._stand_lo[leg])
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
                                                    "after": F.STATE_NAMES[fsm.prev_state],
                                                    "load_bw": round(load / self.bw, 3)})
            self.prev_engaged[leg] = eng
        if self.n < self.cap:
            c = self.cols
            i = self.n
            c["t"][i] = t
            c["state"][i] = st
            c["swing"][i] = fsm.swing
            c["ref_l"][i] = out[L.O_REF_L] / 1000.0
            c["ref_r"][i] = out[L.O_REF_R] / 1000.0
            c["hip_l"][i] = plant.hip_angle_deg(0)
            c["hip_r"][i] = plant.hip_angle_deg(1)
            c["knee_l"][i] = plant.knee_angle_deg(0)
            c["knee_r"][i] = plant.knee_angle_deg(1)
            c["lock_l"][i] = b.knee_twins[0].clutch_engaged
            c["lock_r"][i] = b.knee_twins[1].clutch_engaged
            c["pitch"][i] = plant.torso_pitch_deg()
            c["tau_l"][i] = out[L.O_TAU_L] / 1000.0
            c["tau_r"][i] = out[L.O_TAU_R] / 1000.0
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
