"""The whole walking cycle in the firmware's own parameters: optimise what the device will run.

The decision variables are parameters of the device's table (firmware/params.py, Table 4.2
ranges): max_hip_flexion_deg, max_hip_extension_deg, time_to_max_flexion_pct, torso_angle_deg,
front_ankle_flexion_deg (double_stance_pct is kept, and stance_start_deg no longer shapes the walk:
see DECISION).  The pilot (height, mass, segment lengths), the step time and the step length are
given.  For a candidate set the device's own generator (firmware/control/gait.build) makes the hip
splines of single stance and double stance exactly as the board will (the quantised coefficient
bank; point 5 from gait.stance_start), and this module asks what those hip trajectories cost on
the seed's 5-link model (model.py), with the feet of the plan's geometry (anthro_of):

* single stance (Sec. 4.6, Table 4.5): torso held at torso_angle by the pilot, stance knee locked,
  swing knee passive until the clutch locks at peak hip flexion (locked = no flexion; extension
  free; straight is a hard stop), simulated; the stance foot rolls from its heel (shank leaning
  back) to its toe (leaning forward): heel-pivot or toe-pivot model by the shank angle;
* double stance (the firmware's since issue 14, docs/gait.md §13): both knees locked, the front
  leg the stance leg from heel strike on, a straight inverted pendulum over its pinned heel; the
  torso held at torso_angle by the pilot; the two hip splines then fix every coordinate and the
  straight back leg swings with its hip: its toe leaves the floor (with both knees straight and
  both feet down the chain has no freedom);
* inverse dynamics at every 4 ms: hip torques, the pilot's trunk torque and crutch force, the
  locked clutches' torques, and (double stance) the front heel's ground force from Newton.

Cost: mean square hip torque over the cycle + pilot_weight x mean square pilot effort (Eq. 5.1
per unit time, the seed's second case: "minimizes both the input from the pilot and the
device").  Constraints (COBYLA inequalities, all scaled to O(1), Problem.margins): hip peak <= 152
N m and RMS <= 41.9 N m (the drive, DESIGN.md) minus margins; swing toe and heel >= 2 cm above the
floor in mid swing; the swing knee straight at heel strike (it locks there); continuity at heel
strike: the swing foot on the floor (within the knee gate's LIFT_MM) where double stance pins it,
and its heel no faster than the starting set's (the velocity the contact switch takes away);
double stance: the back foot never below the floor and LIFT_MM + 3 mm up at the end (the knee
gate's evidence that lets single stance start, fsm.LIFT_WAIT_MS); the front heel's ground force
inside the friction cone (no slip, mu = the bench floor's 0.9) and pushing; the pilot's trunk
torque within the bench pilot's 40 N m; the pilot's RMS effort and crutch impulse no more than the
starting set's (or --pilot-rms-max).  Joint ranges: the
decision bounds are Table 4.2's rows, and gait.build refuses nodes beyond the hip hard stops.
"""
import math
import time

import numpy as np
from scipy.optimize import minimize

from firmware import params as P
from firmware.control import gait as G
from firmware.control import knee_gate as KG
from firmware.control import spline as SP
from firmware.control.fsm import DOUBLE_STANCE, SINGLE_STANCE
from hil_bench.plant import anthropometry as ANTH
from host_tools.gaitopt import model as MD

HIP_PEAK_NM = 152.0        # drive peak (DESIGN.md, seed Ch. 2)
HIP_CONTINUOUS_NM = 41.9   # drive continuous
TOE_CLEARANCE_M = 0.02     # issue 15 / seed Sec. 5.3 "toe clearance"
FLOOR_MU = 0.9             # hil_bench/plant/mujoco_model.py FLOOR_FRICTION
# double stance (docs/gait.md §13): the back foot must be this far up at its end for the knee
# gate's evidence (knee_gate.LIFT_MM, with the 3 mm margin of the firmware's own kinematics test,
# tests/host/test_gait_kinematics.py), and never below the floor by more than the plan's rounding
BACK_TOE_LIFT_MM = KG.LIFT_MM + 3.0
BACK_TOE_FLOOR_TOL_MM = 0.5
KNEE_AT_STRIKE_DEG = 2.0
DT_MS = 4
SWING_WINDOW = (0.25, 0.75)  # part of single stance where the toe must clear the floor

# double_stance_pct stays at the starting set's value: double stance must outlast the knee
# clutch's unlock and relock (docs/bench.md; the table default 20 % of 1.2 s is the shortest
# that does), which this model has no clutch timing for.  A first proof run that let it drop to
# 18 % gave loaded-knee unlocks on the bench (docs/optimal_gaits.md).
# stance_start_deg is not one either: since issue 14 the firmware derives point 5
# (gait.stance_start, docs/gait.md §13) and the stored value changes nothing (a test checks it).
DECISION = (P.P_MAX_HIP_FLEXION_DEG, P.P_MAX_HIP_EXTENSION_DEG,
            P.P_TIME_TO_MAX_FLEXION_PCT, P.P_TORSO_ANGLE_DEG, P.P_FRONT_ANKLE_FLEXION_DEG)
DEG = math.pi / 180.0
# Who supplies the generalized force the motion needs: the two hip drives, the pilot's trunk
# torque and the pilot's crutch force at the shoulders (x, y), shared by least weighted norm
# (a crutch newton weighs like a newton-metre at CRUTCH_LEVER_M).  The lever is a calibration:
# with 1.4 m the model's hip torque RMS of the default set (42.1 N m for the 1.75 m / 80.7 kg
# pilot, locked double stance) matches what the bench measures for that set on this tree (42.2
# N m, hil_bench run, default scenario; docs/optimal_gaits.md "Who pushes").  It was 3.5 m for
# the free-knee double stance before issue 14.
CRUTCH_LEVER_M = 1.4
INPUTS = ("sw_hip", "st_hip", "torso", "crutch_x", "crutch_y")
WEIGHTS = (1.0, 1.0, 1.0, CRUTCH_LEVER_M, CRUTCH_LEVER_M)
PILOT_TORQUE_MAX_NM = 40.0  # hil_bench/plant/dynamic.py PilotModel: the trunk torque bound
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


def anthro_of(values, heel_offset_m=0.0):
    """The bench's pilot + device model for a parameter set (same rule as hil_bench.bench), with
    the feet of the plan's geometry by default: heel under the shank axis, toe foot_length ahead
    (Appendix A/C, gait.heel_strike), where the bench's feet have the heel 5 cm behind the axis
    (anthropometry.heel_offset_m; docs/optimal_gaits.md "Feet").  Masses and lengths are the
    bench's either way."""
    val = lambda pid: P.to_value(pid, values[pid])
    return ANTH.from_height_mass(val(P.P_PILOT_HEIGHT_M), val(P.P_PILOT_MASS_KG),
                                 thigh_length_m=val(P.P_THIGH_LENGTH_M),
                                 shank_length_m=val(P.P_SHANK_LENGTH_M),
                                 foot_length_m=val(P.P_FOOT_LENGTH_M),
                                 heel_offset_m=heel_offset_m)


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
        # The toe clearance is a matter of the real feet (the bench's: heel 5 cm behind the
        # ankle, toe foot - 5 cm ahead), for the stance foot (how high it holds the hip) and the
        # swing foot: the same angles on pivot models with those feet (kinematics only).
        real = anthro_of(values, heel_offset_m=ANTH.Anthropometry.heel_offset_m)
        self.foot_toe_m, self.foot_heel_m = real.toe_ahead_of_ankle_m, real.heel_offset_m
        self.real_heel = MD.ToePivotFiveLink(real, toe_m=-real.heel_offset_m)
        self.real_toe = MD.ToePivotFiveLink(real)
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
                m = self.real_heel if torso - Q[i, MD.ST_HIP] < 0.0 else self.real_toe
                clear.append(MD.swing_lowest(m, Q[i], self.foot_toe_m, self.foot_heel_m)[1])
        m_end = self._stance_model(torso - Q[-1, MD.ST_HIP])
        v_end = MD.swing_foot(m_end, Q[-1], dQ[-1])[2]
        return {"t_ms": ts, "q": Q, "dq": dQ, "hip_tau": tau[:, :2], "pilot_tau": tau[:, 2],
                "crutch": tau[:, 3:5], "clutch_tau": tau[:, 5],
                "toe_clearance_m": float(min(clear)) if clear else 0.0,
                "knee_at_strike_deg": float(Q[-1, MD.SW_KNEE] / DEG),
                # heel strike: where the swing foot's lowest point is at the end of single
                # stance (double stance pins it on the floor: continuity) and how fast the heel
                # moves then (the velocity the contact switch takes away: the impact)
                "strike_foot_mm": float(MD.swing_lowest(m_end, Q[-1])[1] * 1000.0),
                "strike_speed_m_s": float(np.linalg.norm(v_end))}

    # -- double stance (both knees locked, docs/gait.md §13) ----------------------------------
    def double_stance(self, plan, torso):
        """The firmware's double stance since issue 14: both knees locked, the front leg the
        stance leg from heel strike on.  The front foot is the pivot (heel pinned, no slip; the
        same heel-or-toe rule as single stance, by the front shank's lean), the torso is held at
        torso_angle by the pilot, the front hip follows the plan's role-0 spline (point 4 -> point
        5), the back hip its role-1 spline (point 1 -> point 2).  That fixes every coordinate: the
        straight back leg swings with the back hip and its toe leaves the floor (with both knees
        straight and both feet down the chain would have no freedom).  The back foot's lowest
        point must stay at or above the floor (a unilateral contact that never acts: margin
        back_toe_floor_mm) and be LIFT_MM + 3 mm up at the end (the knee gate's evidence for
        single stance, fsm.LIFT_WAIT_MS).  The front heel's ground force comes from the whole
        body's momentum rate (Newton), the two knees' clutch torques from the lock rows."""
        t_ds = plan.duration_ms[DOUBLE_STANCE]
        ts = np.arange(0, t_ds + 1e-9, DT_MS, dtype=float)
        if ts[-1] < t_ds:
            ts = np.append(ts, t_ds)
        front, dfront, ddfront = spline_samples(plan, DOUBLE_STANCE, 0, ts)
        back, dback, ddback = spline_samples(plan, DOUBLE_STANCE, 1, ts)
        n = len(ts)
        Q = np.zeros((n, 5))
        dQ = np.zeros((n, 5))
        ddQ = np.zeros((n, 5))
        Q[:, MD.TORSO] = torso
        Q[:, MD.ST_HIP], dQ[:, MD.ST_HIP], ddQ[:, MD.ST_HIP] = front, dfront, ddfront
        Q[:, MD.SW_HIP], dQ[:, MD.SW_HIP], ddQ[:, MD.SW_HIP] = back, dback, ddback
        heelm = (torso - front) < 0.0
        tau = np.zeros((n, 5))
        clutch = np.zeros((n, 2))
        force = np.zeros((n, 2))
        res = np.zeros(n)
        low = np.zeros(n)
        for mask, m in ((heelm, self.heel), (~heelm, self.toe)):
            if not mask.any():
                continue
            t_, lam, r_ = MD.batched_inverse_dynamics(m, "ss2", Q[mask], dQ[mask], ddQ[mask],
                                                      INPUTS, "tau_min", WEIGHTS)
            tau[mask], clutch[mask], res[mask] = t_, lam, r_
            force[mask] = MD.batched_pivot_force(m, Q[mask], dQ[mask], ddQ[mask], t_[:, 3:5])
            low[mask] = [MD.swing_lowest(m, q)[1] for q in Q[mask]]
        fx, fy = force[:, 0], force[:, 1]
        # plan roles: 0 = front (the swing role of the plan), 1 = back
        return {"t_ms": ts, "q": Q, "dq": dQ, "ddq": ddQ, "hip_tau": tau[:, [1, 0]],
                "pilot_tau": tau[:, 2], "crutch": tau[:, 3:5],
                "clutch_tau": clutch, "heel_force": force,
                "pivot": np.where(heelm, "heel", "toe"),
                "no_slip_margin_bw": float(np.min(FLOOR_MU * fy - np.abs(fx)) / self.bw),
                "back_toe_mm": low * 1000.0,
                "back_toe_lift_end_mm": float(low[-1] * 1000.0),
                "back_toe_min_mm": float(low.min() * 1000.0),
                "front_shank_deg": (float((torso - front).min() / DEG),
                                    float((torso - front).max() / DEG)),
                "residual_max": float(res.max())}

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
        # hip columns in the plan's roles: swing/stance in single stance, front/back in double
        for name, ph, roles in (("single_stance", ss, ("swing", "stance")),
                                ("double_stance", ds, ("front", "back"))):
            dur = ph["t_ms"][-1] / 1000.0
            ht = ph["hip_tau"]
            phases[name] = {
                "duration_s": dur,
                "hip_peak_nm": {r: float(np.max(np.abs(ht[:, j]))) for j, r in enumerate(roles)},
                "hip_rms_nm": {r: float(np.sqrt(np.trapezoid(ht[:, j] ** 2, ph["t_ms"] / 1000)
                                                / dur)) for j, r in enumerate(roles)},
                "pilot_peak_nm": float(np.max(np.abs(ph["pilot_tau"]))),
                "pilot_rms_nm": float(np.sqrt(np.trapezoid(ph["pilot_tau"] ** 2, ph["t_ms"] / 1000) / dur)),
            }
        peak = max(max(p["hip_peak_nm"].values()) for p in phases.values())
        pilot_peak = max(p["pilot_peak_nm"] for p in phases.values())
        return {"plan": plan, "ss": ss, "ds": ds, "phases": phases, "step_s": T, "bw_n": self.bw,
                "hip_rms_nm": math.sqrt(hip_ms), "hip_peak_nm": peak, "pilot_peak_nm": pilot_peak,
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
        self.strike_speed_max = (self.baseline["ss"]["strike_speed_m_s"] if self.baseline
                                 else 1e9)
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
            # continuity at heel strike: the swing foot is down (the knee gate would not see it
            # lifted) where double stance pins it
            "heel_strike_contact_mm": KG.LIFT_MM - abs(r["ss"]["strike_foot_mm"]),
            # double stance: the back foot never below the floor (the chain stays open) ...
            "back_toe_floor_mm": r["ds"]["back_toe_min_mm"] + BACK_TOE_FLOOR_TOL_MM,
            # ... and lifted enough at its end for the gate to let single stance start
            "back_toe_lift_mm": r["ds"]["back_toe_lift_end_mm"] - BACK_TOE_LIFT_MM,
            "heel_no_slip_bw": r["ds"]["no_slip_margin_bw"],
            # ... and in velocity: the heel's speed at the end of single stance is what the
            # contact switch takes away (the model has no impact dynamics): no faster than the
            # starting set's
            "heel_strike_speed_m_s": self.strike_speed_max - r["ss"]["strike_speed_m_s"],
            # the pilot's trunk torque within what the bench's pilot can give (seed Sec. 5.2's
            # bounded torso input; hil_bench/plant/dynamic.py PilotModel torque_max_nm)
            "pilot_torque_peak_nm": PILOT_TORQUE_MAX_NM - r["pilot_peak_nm"],
            "pilot_rms_nm": self.pilot_rms_max - r["pilot_rms_nm"],
            "crutch_impulse_bw_s": self.crutch_max - r["crutch_impulse_bw_s"],
        }

    SCALE = {"hip_peak_nm": 0.1, "hip_rms_nm": 0.1, "toe_clearance_m": 100.0,
             "knee_straight_at_strike_deg": 1.0, "heel_strike_contact_mm": 0.2,
             "back_toe_floor_mm": 0.2, "back_toe_lift_mm": 0.2,
             "heel_no_slip_bw": 10.0, "heel_strike_speed_m_s": 10.0, "pilot_torque_peak_nm": 0.1, "pilot_rms_nm": 0.1, "crutch_impulse_bw_s": 10.0}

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
        feasible = self.feasible(m)
        stopped = n[0] < int(maxiter)    # COBYLA ended on its own, not at the evaluation cap
        picked = "last iterate"
        if stopped and not feasible:
            # COBYLA's last iterate can sit a rounding step outside a constraint (the stored
            # ints make the margins a staircase): take its best evaluation that meets them all,
            # if that is better than the start (or the start misses a constraint itself)
            best = None
            for key, res in self._cache.items():
                if "infeasible" not in res and self.feasible(self.margins(res)) and (
                        best is None or res["cost"] < best[1]["cost"]):
                    best = (key, res)
            start_ok = self.baseline is not None and self.feasible(self.margins(self.baseline))
            if best is not None and (not start_ok or best[1]["cost"] < self.baseline["cost"]):
                values, r = list(best[0]), best[1]
                m, feasible = self.margins(r), True
                picked = "best feasible evaluation (the last iterate misses a constraint)"
        return {"values": values, "result": r, "margins": m, "success": bool(sol.success),
                "converged": bool(stopped and feasible and (sol.success or picked != "last iterate")),
                "picked": picked, "feasible": bool(feasible), "status": int(sol.status),
                "message": str(sol.message), "iterations": int(getattr(sol, "nfev", n[0])),
                "evaluations": self.evaluations, "seconds": time.perf_counter() - t0}

    def feasible(self, m):
        """Every constraint met (scaled margin >= -1e-3)."""
        return m is not None and min(m[k] * s for k, s in self.SCALE.items()) >= -1e-3
