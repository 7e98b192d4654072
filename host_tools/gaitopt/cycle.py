"""The whole walking cycle in the firmware's own parameters: optimise what the device will run.

The decision variables are parameters of the device's table (firmware/params.py, Table 4.2
ranges): max_hip_flexion_deg, max_hip_extension_deg, time_to_max_flexion_pct,
torso_angle_deg, front_ankle_flexion_deg (double_stance_pct is kept, see DECISION).  The pilot (height, mass,
segment lengths), the step time and the step length are given.  For a candidate set the device's
own generator (firmware/control/gait.build) makes the hip splines of single stance and double
stance exactly as the board will (the quantised coefficient bank), and this module asks what
those hip trajectories cost on the seed's 5-link model (model.py):

* single stance (Sec. 4.6, Table 4.5): torso held at torso_angle by the pilot, stance knee locked,
  swing knee passive until the clutch locks at peak hip flexion (locked = no flexion; extension
  free; straight is a hard stop), simulated; the stance foot rolls from its heel (shank leaning
  back) to its toe (leaning forward): heel-pivot or toe-pivot model by the shank angle;
* double stance phase 1 (the firmware's double stance state): back foot on its toe, back knee
  locked, front heel pinned (closed chain, no slip), front knee free; the two hip splines and the
  closed chain fix the torso and the front knee (solved per instant);
* inverse dynamics at every 4 ms: hip torques, the pilot's torque on the torso coordinate (trunk
  and crutches together, Sec. 5.2's "torque input at the torso"), constraint forces.

Cost: mean square hip torque over the cycle + pilot_weight x mean square pilot effort (Eq. 5.1
per unit time, the seed's second case: "minimizes both the input from the pilot and the
device").  Constraints (COBYLA inequalities, all scaled to O(1)): hip peak <= 152 N m and RMS <=
41.9 N m (the drive, DESIGN.md) minus margins; swing toe and heel >= 2 cm above the floor in mid
swing; the swing knee straight at heel strike (it locks there); the torso at the end of double
stance back at torso_angle within 5 deg (continuity into single stance, which holds it there:
the closed chain and the device's splines agree); the front heel's ground force inside the
friction cone (no slip, mu = the bench floor's 0.9) and pushing; the pilot's RMS effort and
crutch impulse no more than the starting set's (or --pilot-rms-max).  Joint ranges: the decision bounds are Table 4.2's
rows, and gait.build refuses nodes beyond the hip hard stops.
"""
import math
import time

import numpy as np
from scipy.optimize import minimize

from firmware import params as P
from firmware.control import gait as G
from firmware.control import spline as SP
from firmware.control.fsm import DOUBLE_STANCE, SINGLE_STANCE
from hil_bench.plant import anthropometry as ANTH
from host_tools.gaitopt import model as MD

HIP_PEAK_NM = 152.0        # drive peak (DESIGN.md, seed Ch. 2)
HIP_CONTINUOUS_NM = 41.9   # drive continuous
TOE_CLEARANCE_M = 0.02     # issue 15 / seed Sec. 5.3 "toe clearance"
FLOOR_MU = 0.9             # hil_bench/plant/mujoco_model.py FLOOR_FRICTION
TORSO_CONTINUITY_DEG = 5.0
KNEE_AT_STRIKE_DEG = 2.0
DT_MS = 4
SWING_WINDOW = (0.25, 0.75)  # part of single stance where the toe must clear the floor

# double_stance_pct stays at the starting set's value: double stance must outlast the knee
# clutch's unlock and relock (docs/bench.md; the table default 20 % of 1.2 s is the shortest
# that does), which this model has no clutch timing for.  A first proof run that let it drop to
# 18 % gave loaded-knee unlocks on the bench (docs/optimal_gaits.md).
# (stance_start_deg is not one: since issue 14 the firmware derives point 5, docs/gait.md §13)
DECISION = (P.P_MAX_HIP_FLEXION_DEG, P.P_MAX_HIP_EXTENSION_DEG,
            P.P_TIME_TO_MAX_FLEXION_PCT, P.P_TORSO_ANGLE_DEG, P.P_FRONT_ANKLE_FLEXION_DEG)
DEG = math.pi / 180.0
# Who supplies the generalized force the motion needs: the two hip drives, the pilot's trunk
# torque and the pilot's crutch force at the shoulders (x, y), shared by least weighted norm
# (a crutch newton weighs like a newton-metre at CRUTCH_LEVER_M).  The lever is a calibration:
# with 3 m the model's hip torque RMS of the default set (43 N m for the 1.75 m / 80.7 kg pilot)
# matches what the bench measures for that set (40 N m, docs/optimal_gaits.md "Model").
CRUTCH_LEVER_M = 3.5
INPUTS = ("sw_hip", "st_hip", "torso", "crutch_x", "crutch_y")
WEIGHTS = (1.0, 1.0, 1.0, CRUTCH_LEVER_M, CRUTCH_LEVER_M)
CRUTCH_CONE = math.tan(math.radians(30.0))  # PilotModel: a crutch leans at most 30 deg


def _row(pid):
    for r in P.TABLE:
        if r[0] == pid:
            return r
    raise KeyError(pid)


def pilot_values(height_m, mass_kg, step_length_m=None, step_time_s=None, base=None):
    """A full stored parameter list for a pilot (defaults elsewhere)."""
    v = list(P.defaults() if base is None else base)
    if height_m is not None:
        v[P.P_PILOT_HEIGHT_M] = P.from_value(P.P_PILOT_HEIGHT_M, height_m)
    if mass_kg is not None:
        v[P.P_PILOT_MASS_KG] = P.from_value(P.P_PILOT_MASS_KG, mass_kg)
    if step_length_m is not None:
        v[P.P_STEP_LENGTH_M] = P.from_value(P.P_STEP_LENGTH_M, step_length_m)
    if step_time_s is not None:
        v[P.P_STEP_TIME_S] = P.from_value(P.P_STEP_TIME_S, step_time_s)
    return v


def anthro_of(values):
    """The bench's pilot + device model for a parameter set (same rule as hil_bench.bench)."""
    val = lambda pid: P.to_value(pid, values[pid])
    return ANTH.from_height_mass(val(P.P_PILOT_HEIGHT_M), val(P.P_PILOT_MASS_KG),
                                 thigh_length_m=val(P.P_THIGH_LENGTH_M),
                                 shank_length_m=val(P.P_SHANK_LENGTH_M),
                                 foot_length_m=val(P.P_FOOT_LENGTH_M))


def spline_samples(plan, state, role, ts_ms):
    """Angle (rad), rate (rad/s), acceleration (rad/s^2) of the plan's quantised bank."""
    k = state * 2 + role
    off, n = plan.traj[2 * k], plan.traj[2 * k + 1]
    c = np.array(plan.coef, dtype=float)
    starts, durs, coefs = [], [], []
    t0 = 0.0
    for i in range(n):
        w = off + i * SP.PIECE_WORDS
        d = c[w]
        starts.append(t0)
        durs.append(d)
        coefs.append(c[w + 2:w + 7])
        t0 += d
    ts = np.asarray(ts_ms, dtype=float)
    idx = np.clip(np.searchsorted(np.array(starts), ts, side="right") - 1, 0, n - 1)
    q = np.zeros(len(ts))
    dq = np.zeros(len(ts))
    ddq = np.zeros(len(ts))
    for j, (i, t) in enumerate(zip(idx, ts)):
        d = durs[i]
        u = min(max((t - starts[i]) / d, 0.0), 1.0)
        a = coefs[i]
        q[j] = a[0] + u * (a[1] + u * (a[2] + u * (a[3] + u * a[4])))
        dq[j] = (a[1] + u * (2 * a[2] + u * (3 * a[3] + u * 4 * a[4]))) / (d / 1000.0)
        ddq[j] = (2 * a[2] + u * (6 * a[3] + u * 12 * a[4])) / (d / 1000.0) ** 2
    s = 1e-3 * DEG  # mdeg -> rad
    return q * s, dq * s, ddq * s


class Infeasible(ValueError):
    pass


class CycleModel:
    """Evaluate a parameter set on the 5-link model of one pilot."""

    def __init__(self, values, pilot_weight=0.1):
        self.base = list(values)
        self.anthro = anthro_of(values)
        self.heel = MD.heel_pivot(self.anthro)
        self.toe = MD.ToePivotFiveLink(self.anthro)
        self.pilot_weight = float(pilot_weight)
        self.bw = self.anthro.body_weight_n

    # -- single stance -------------------------------------------------------------------------
    def _stance_model(self, shank_angle):
        return self.heel if shank_angle < 0.0 else self.toe

    def single_stance(self, plan, torso):
        t_ss = plan.duration_ms[SINGLE_STANCE]
        t_lock = plan.nodes[G.NODE_TMAX_MS]
        ts = np.arange(0, t_ss + 1e-9, DT_MS, dtype=float)
        if ts[-1] < t_ss:
            ts = np.append(ts, t_ss)
        st, dst, ddst = spline_samples(plan, SINGLE_STANCE, 1, ts)
        sw, dsw, ddsw = spline_samples(plan, SINGLE_STANCE, 0, ts)
        n = len(ts)
        Q = np.zeros((n, 5))
        dQ = np.zeros((n, 5))
        ddQ = np.zeros((n, 5))
        Q[:, MD.TORSO] = torso
        Q[:, MD.ST_HIP], dQ[:, MD.ST_HIP], ddQ[:, MD.ST_HIP] = st, dst, ddst
        Q[:, MD.SW_HIP], dQ[:, MD.SW_HIP], ddQ[:, MD.SW_HIP] = sw, dsw, ddsw
        k, dk = 0.0, 0.0
        for i in range(n):
            Q[i, MD.SW_KNEE], dQ[i, MD.SW_KNEE] = k, dk
            m = self._stance_model(torso - Q[i, MD.ST_HIP])
            ddq = ddQ[i].copy()
            ddq[MD.SW_KNEE] = 0.0
            Dq, need = MD.dynamics_terms(m, Q[i], dQ[i], ddq)
            kdd = -need[MD.SW_KNEE] / Dq[MD.SW_KNEE, MD.SW_KNEE]
            if ts[i] >= t_lock and dk >= 0.0 and kdd > 0.0:
                kdd, dk = 0.0, 0.0     # clutch locked to flexion: no further flexion
            ddQ[i, MD.SW_KNEE] = kdd
            if i + 1 < n:
                h = (ts[i + 1] - ts[i]) / 1000.0
                dk = dk + kdd * h       # semi-implicit Euler
                k = k + dk * h
                if k < 0.0:             # straight: hard stop (inelastic)
                    k, dk = 0.0, max(dk, 0.0)
        heelm = (torso - Q[:, MD.ST_HIP]) < 0.0
        tau = np.zeros((n, 6))
        for mask, m in ((heelm, self.heel), (~heelm, self.toe)):
            if mask.any():
                t_, _, _ = MD.batched_inverse_dynamics(
                    m, "ss1", Q[mask], dQ[mask], ddQ[mask], INPUTS + ("sw_knee",), "tau_min",
                    WEIGHTS + (1e3,))
                tau[mask] = t_
        clear = []
        lo, hi = SWING_WINDOW
        for i in range(n):
            if lo * t_ss <= ts[i] <= hi * t_ss:
                m = self._stance_model(torso - Q[i, MD.ST_HIP])
                sole, toe = MD.swing_foot(m, Q[i])
                heel = MD.swing_heel(m, Q[i])
                clear.append(min(toe[1], heel[1], sole[1]))
        m_end = self._stance_model(torso - Q[-1, MD.ST_HIP])
        return {"t_ms": ts, "q": Q, "dq": dQ, "hip_tau": tau[:, :2], "pilot_tau": tau[:, 2],
                "crutch": tau[:, 3:5], "clutch_tau": tau[:, 5], "toe_clearance_m": float(min(clear)) if clear else 0.0,
                "knee_at_strike_deg": float(Q[-1, MD.SW_KNEE] / DEG),
                "heel_height_at_strike_m": float(MD.swing_foot(m_end, Q[-1])[0][1])}

    # -- double stance phase 1 ---------------------------------------------------------------
    def double_stance(self, plan, torso0):
        t_ds = plan.duration_ms[DOUBLE_STANCE]
        ts = np.arange(0, t_ds + 1e-9, DT_MS, dtype=float)
        if ts[-1] < t_ds:
            ts = np.append(ts, t_ds)
        back, dback, ddback = spline_samples(plan, DOUBLE_STANCE, 1, ts)
        front, dfront, ddfront = spline_samples(plan, DOUBLE_STANCE, 0, ts)
        m = self.toe
        q0 = np.array([torso0, back[0], 0.0, front[0], 0.0])
        sole0 = MD.swing_foot(m, q0)[0]
        target = np.array([sole0[0], 0.0])
        n = len(ts)
        Q = np.zeros((n, 5))
        Q[:, MD.TORSO] = torso0
        Q[:, MD.ST_HIP] = back
        Q[:, MD.SW_HIP] = front
        free = [MD.TORSO, MD.SW_KNEE]
        for _ in range(30):   # Newton on the closed chain, all instants at once
            th = MD.to_abs(m, Q)
            s, c = np.sin(th), np.cos(th)
            l = m.l
            x = l[0] * s[:, 0] + l[1] * s[:, 1] + l[3] * s[:, 3] + l[4] * s[:, 4]
            y = l[0] * c[:, 0] + l[1] * c[:, 1] - l[3] * c[:, 3] - l[4] * c[:, 4]
            r = np.stack([x - target[0], y - target[1]], axis=1)
            if np.max(np.abs(r)) < 1e-10:
                break
            J = MD.batched_heel_jacobian(m, Q)[:, :, free]
            Q[:, free] -= np.linalg.solve(J, r[:, :, None])[:, :, 0]
        else:
            raise Infeasible("double stance: the closed chain has no solution for these hips")
        Jall = MD.batched_heel_jacobian(m, Q)
        Jf, Jh = Jall[:, :, free], Jall[:, :, [MD.ST_HIP, MD.SW_HIP]]
        dQ = np.zeros((n, 5))
        dQ[:, MD.ST_HIP], dQ[:, MD.SW_HIP] = dback, dfront
        dQ[:, free] = -np.linalg.solve(Jf, np.einsum("nij,nj->ni", Jh, dQ[:, [1, 3]])[:, :, None])[:, :, 0]
        th = MD.to_abs(m, Q)
        dth = dQ @ MD.M.T
        s, c = np.sin(th), np.cos(th)
        l = m.l
        w2 = dth ** 2
        jd = np.stack([-(l[0] * s[:, 0] * w2[:, 0] + l[1] * s[:, 1] * w2[:, 1]
                         + l[3] * s[:, 3] * w2[:, 3] + l[4] * s[:, 4] * w2[:, 4]),
                       (-l[0] * c[:, 0] * w2[:, 0] - l[1] * c[:, 1] * w2[:, 1]
                        + l[3] * c[:, 3] * w2[:, 3] + l[4] * c[:, 4] * w2[:, 4])], axis=1)
        ddQ = np.zeros((n, 5))
        ddQ[:, MD.ST_HIP], ddQ[:, MD.SW_HIP] = ddback, ddfront
        rhs = -np.einsum("nij,nj->ni", Jh, ddQ[:, [1, 3]]) - jd
        ddQ[:, free] = np.linalg.solve(Jf, rhs[:, :, None])[:, :, 0]
        tau, lam, res = MD.batched_inverse_dynamics(m, "ds1", Q, dQ, ddQ, INPUTS, "tau_min",
                                                    WEIGHTS)
        fx, fy = lam[:, 0], lam[:, 1]
        return {"t_ms": ts, "q": Q, "dq": dQ, "hip_tau": tau[:, :2], "pilot_tau": tau[:, 2],
                "crutch": tau[:, 3:5], "heel_force": np.stack([fx, fy], axis=1),
                "no_slip_margin_bw": float(np.min(FLOOR_MU * fy - np.abs(fx)) / self.bw),
                "torso_end_deg": float(Q[-1, MD.TORSO] / DEG),
                "torso_range_deg": (float(Q[:, MD.TORSO].min() / DEG),
                                    float(Q[:, MD.TORSO].max() / DEG)),
                "front_knee_end_deg": float(Q[-1, MD.SW_KNEE] / DEG),
                "residual_max": float(res.max()), "step_length_m": float(target[0])}

    # -- one candidate -------------------------------------------------------------------------
    def evaluate(self, values):
        plan = G.GaitPlan()
        try:
            G.build(list(values), plan)
        except ValueError as e:
            raise Infeasible(str(e))
        torso = P.to_value(P.P_TORSO_ANGLE_DEG, values[P.P_TORSO_ANGLE_DEG]) * DEG
        ss = self.single_stance(plan, torso)
        ds = self.double_stance(plan, torso)
        T = (plan.duration_ms[SINGLE_STANCE] + plan.duration_ms[DOUBLE_STANCE]) / 1000.0

        def integral(ph, key):
            y = ph[key] ** 2
            y = y.sum(axis=1) if y.ndim == 2 else y
            return float(np.trapezoid(y, ph["t_ms"] / 1000.0))
        # each leg is swing/front in one step and stance/back in the next: per-leg mean square
        hip_ms = (integral(ss, "hip_tau") + integral(ds, "hip_tau")) / (2.0 * T)
        # the pilot's effort: trunk torque and crutch force (N m equivalent at 1 m)
        pilot_ms = (integral(ss, "pilot_tau") + integral(ds, "pilot_tau")
                    + integral(ss, "crutch") + integral(ds, "crutch")) / T
        crutch_impulse = sum(float(np.trapezoid(np.maximum(ph["crutch"][:, 1], 0.0),
                                                ph["t_ms"] / 1000.0)) for ph in (ss, ds))
        phases = {}
        for name, ph in (("single_stance", ss), ("double_stance", ds)):
            dur = ph["t_ms"][-1] / 1000.0
            ht = ph["hip_tau"]
            phases[name] = {
                "duration_s": dur,
                "hip_peak_nm": {"swing": float(np.max(np.abs(ht[:, 0]))),
                                "stance": float(np.max(np.abs(ht[:, 1])))},
                "hip_rms_nm": {"swing": float(np.sqrt(np.trapezoid(ht[:, 0] ** 2, ph["t_ms"] / 1000) / dur)),
                               "stance": float(np.sqrt(np.trapezoid(ht[:, 1] ** 2, ph["t_ms"] / 1000) / dur))},
                "pilot_peak_nm": float(np.max(np.abs(ph["pilot_tau"]))),
                "pilot_rms_nm": float(np.sqrt(np.trapezoid(ph["pilot_tau"] ** 2, ph["t_ms"] / 1000) / dur)),
            }
        peak = max(max(p["hip_peak_nm"].values()) for p in phases.values())
        return {"plan": plan, "ss": ss, "ds": ds, "phases": phases, "step_s": T,
                "hip_rms_nm": math.sqrt(hip_ms), "hip_peak_nm": peak,
                "pilot_rms_nm": math.sqrt(pilot_ms),
                "crutch_impulse_bw_s": crutch_impulse / self.bw,
                "cost": hip_ms + self.pilot_weight * pilot_ms}


class Problem:
    """COBYLA over the DECISION parameters, normalised to [0, 1] over their table ranges."""

    def __init__(self, values, torque_margin_nm=0.0, clearance_margin_m=0.0,
                 pilot_rms_max_nm=None, pilot_weight=0.1):
        self.values = list(values)
        self.cm = CycleModel(values, pilot_weight)
        self.lo = np.array([_row(p)[4] for p in DECISION], dtype=float)
        self.hi = np.array([_row(p)[5] for p in DECISION], dtype=float)
        self.torque_margin = float(torque_margin_nm)
        self.clearance_margin = float(clearance_margin_m)
        try:
            self.baseline = self.cm.evaluate(self.values)
        except Infeasible:
            self.baseline = None
        if pilot_rms_max_nm is None:
            pilot_rms_max_nm = self.baseline["pilot_rms_nm"] if self.baseline else 1e9
        self.pilot_rms_max = float(pilot_rms_max_nm)
        self.crutch_max = self.baseline["crutch_impulse_bw_s"] if self.baseline else 1e9
        self._cache = {}
        self.evaluations = 0

    def to_values(self, z):
        v = list(self.values)
        for pid, lo, hi, zi in zip(DECISION, self.lo, self.hi, z):
            v[pid] = int(round(lo + (hi - lo) * min(max(float(zi), 0.0), 1.0)))
        return v

    def to_z(self, values):
        return np.array([(values[p] - lo) / (hi - lo) for p, lo, hi in
                         zip(DECISION, self.lo, self.hi)])

    def _eval(self, z):
        key = tuple(self.to_values(z))
        if key not in self._cache:
            self.evaluations += 1
            try:
                self._cache[key] = self.cm.evaluate(list(key))
            except Infeasible as e:
                self._cache[key] = {"infeasible": str(e)}
            if len(self._cache) > 4096:
                self._cache.clear()
        return self._cache[key]

    def cost(self, z):
        r = self._eval(z)
        return 1e6 if "infeasible" in r else r["cost"] / 1000.0

    def margins(self, r):
        """Constraint margins (>= 0 is satisfied) in their own units, by name."""
        if "infeasible" in r:
            return None
        return {
            "hip_peak_nm": HIP_PEAK_NM - self.torque_margin - r["hip_peak_nm"],
            "hip_rms_nm": HIP_CONTINUOUS_NM - self.torque_margin - r["hip_rms_nm"],
            "toe_clearance_m": r["ss"]["toe_clearance_m"] - TOE_CLEARANCE_M - self.clearance_margin,
            "knee_straight_at_strike_deg": KNEE_AT_STRIKE_DEG - abs(r["ss"]["knee_at_strike_deg"]),
            "torso_continuity_deg": TORSO_CONTINUITY_DEG - abs(
                r["ds"]["torso_end_deg"] - r["ss"]["q"][0, MD.TORSO] / DEG),
            "heel_no_slip_bw": r["ds"]["no_slip_margin_bw"],
            "pilot_rms_nm": self.pilot_rms_max - r["pilot_rms_nm"],
            "crutch_impulse_bw_s": self.crutch_max - r["crutch_impulse_bw_s"],
        }

    SCALE = {"hip_peak_nm": 0.1, "hip_rms_nm": 0.1, "toe_clearance_m": 100.0,
             "knee_straight_at_strike_deg": 1.0, "torso_continuity_deg": 1.0,
             "heel_no_slip_bw": 10.0, "pilot_rms_nm": 0.1, "crutch_impulse_bw_s": 10.0}

    def constraints(self, z):
        m = self.margins(self._eval(z))
        if m is None:
            return -np.ones(len(self.SCALE))
        return np.array([m[k] * s for k, s in self.SCALE.items()])

    def solve(self, maxiter=300, progress=None):
        """COBYLA (scipy.optimize) from the given set: derivative-free, because the cost is not
        smooth in these variables (stored ints, the clutch's lock event, the stance foot's
        heel-to-toe switch); SLSQP's finite-difference line search stalls on it
        (docs/optimal_gaits.md "Solver").  maxiter caps the cost evaluations."""
        z0 = np.clip(self.to_z(self.values), 0.0, 1.0)
        t0 = time.perf_counter()
        n = [0]

        def cost(z):
            n[0] += 1
            c = self.cost(z)
            if progress and n[0] % 20 == 0:
                progress(n[0], self._eval(z))
            return c
        sol = minimize(cost, z0, method="COBYLA", bounds=[(0.0, 1.0)] * len(z0),
                       constraints=[{"type": "ineq", "fun": self.constraints}],
                       options={"maxiter": int(maxiter), "rhobeg": 0.15, "tol": 1e-4})
        values = self.to_values(sol.x)
        r = self._eval(sol.x)
        m = self.margins(r)
        feasible = m is not None and min(m[k] * s for k, s in self.SCALE.items()) >= -1e-3
        return {"values": values, "result": r, "margins": m, "success": bool(sol.success),
                "feasible": bool(feasible), "status": int(sol.status),
                "message": str(sol.message), "iterations": int(getattr(sol, "nfev", n[0])),
                "evaluations": self.evaluations, "seconds": time.perf_counter() - t0}
