"""The seed's 5-link model in medical coordinates, and its inverse dynamics (Ch. 3, App. B, Sec. 5.1).

The dynamics are hil_bench.plant.analytic.FiveLink (Appendix B with its two corrected typos,
cross-checked against MuJoCo).  The optimisers work in the medical coordinates of seed Fig. 4.1,
q = [torso, st_hip, st_knee, sw_hip, sw_knee] (torso absolute, + forward; hips/knees relative,
+ flexion), because the firmware's splines, the knee locks and the device's torques live there:
with th = M q (analytic.MED_TO_ABS),

    D_q = M^T D M,   need_q = M^T (D M q'' + H (M q')^2 + G)   (Eq. 3.4 in q)

and a torque on joint j is the generalized force e_j in q.  The torso component is an external
torque on the torso alone (the pilot's, Sec. 5.2: "modeled simply as a torque input at the
torso"); the stance foot is a pin.

Two pivots:

* ``FiveLink`` (heel pivot): the stance shank ends at the heel, as in Appendix A/B.  Single
  stance.
* ``toe_pivot(anthro)``: the back leg rolls on its toe in double stance (Appendix C: l_1 = toe to
  hip with the knee straight, Eq. C.4).  Link 1 becomes toe -> knee, length sqrt(f^2 + s^2),
  rotated by delta = atan2(f, s) from the shank axis; its CoM is projected onto that line and its
  inertia keeps the true moment about the toe (docs/optimal_gaits.md, "Model").

Inverse dynamics (Sec. 5.1, "Premise"), per instant, for inputs B (columns e_j) and the phase's
constraint Jacobian J (rows in q):

* ``min_norm``       Eq. 5.5: [J^T B][lam; tau] = need_q, minimum-norm solution over (lam, tau);
* ``pseudo_jacobian``Eq. 5.3 + 5.4 stacked: (J D^-1 J^T) lam + J D^-1 tau = J D^-1 (need_q - D q'')
                     + (J q'' + J' q') terms, solved with the dynamics (least squares);
* ``tau_min``        lam free, tau of least norm: the generalized force the constraints cannot
                     carry is what the inputs must supply (no ground-force penalty).
"""
import math

import numpy as np

from hil_bench.plant import analytic as AN
from hil_bench.plant import anthropometry as ANTH

M = AN.MED_TO_ABS
NAMES = AN.MED_NAMES  # torso, st_hip, st_knee, sw_hip, sw_knee
TORSO, ST_HIP, ST_KNEE, SW_HIP, SW_KNEE = range(5)


def seed_pilot(height_m=1.75, mass_kg=80.7):
    """The seed's pilot-only model (Appendix A, no device mass; heel at the shank's end)."""
    return ANTH.from_height_mass(height_m, mass_kg, with_exo=False, heel_offset_m=0.0)


def heel_pivot(anthro):
    return AN.FiveLink(anthro)


class ToePivotFiveLink(AN.FiveLink):
    """FiveLink whose stance link 1 is toe -> knee (double stance, the back foot on its toe)."""

    def __init__(self, anthro, toe_m=None):
        super().__init__(anthro)
        f = anthro.foot_length_m - anthro.heel_offset_m if toe_m is None else float(toe_m)
        s = anthro.shank.length_m
        self.toe_m = f
        self.delta = math.atan2(f, s)
        l1 = math.hypot(f, s)
        # CoM of the shank (on its axis, d from the heel end) seen from the toe, projected onto
        # the toe->knee line; the inertia about the toe is kept exact.
        d_sh = anthro.shank.com_from_distal_m
        com = np.array([-f, d_sh])          # in (forward-perp, axis) coordinates from the toe
        knee = np.array([-f, s])
        u = knee / l1
        d1 = float(com @ u)
        r2 = float(com @ com)
        m1 = self.m[0]
        I_toe = anthro.shank.inertia_kgm2 + m1 * r2
        self.l = self.l.copy()
        self.d = self.d.copy()
        self.I = self.I.copy()
        self.l[0], self.d[0], self.I[0] = l1, d1, I_toe - m1 * d1 * d1
        self._recompute()

    def _recompute(self):
        m, l, d, I = self.m, self.l, self.d, self.I
        m1, m2, m3, m4, m5 = m
        l1, l2, _, l4, l5 = l
        d1, d2, d3, d4, d5 = d
        # Eq. B.1, B.2, B.4 terms that involve link 1
        self.p12 = m2 * d2 * l1 + (m3 + m4 + m5) * l1 * l2
        self.p13 = m3 * l1 * d3
        self.p14 = m4 * l1 * (l4 - d4) + m5 * l1 * l4
        self.p15 = m5 * l1 * (l5 - d5)
        self.D11 = I[0] + m1 * d1 ** 2 + (m2 + m3 + m4 + m5) * l1 ** 2
        self.g1 = (m1 * d1 + (m2 + m3 + m4 + m5) * l1) * self.g


def knee_offset(model):
    """Medical stance-knee flexion at which link 1 and the thigh are collinear (0 for the heel
    pivot; delta for the toe pivot, where toe, knee and hip in line is Eq. 4.2's rear leg; the
    physical knee straight is q_st_knee = 0 in both)."""
    return getattr(model, "delta", 0.0)


def to_abs(model, q):
    """Absolute angles for medical q (..., 5): the toe-pivot link 1 is rotated by -delta."""
    th = np.asarray(q, dtype=float) @ M.T
    if getattr(model, "delta", 0.0):
        th = th.copy()
        th[..., 0] -= model.delta
    return th


def points(model, q):
    return model.points(to_abs(model, q))


def swing_foot(model, q, dq=None):
    """Swing sole point (x, y) (the shank's end, the pinned point of double stance) and the swing
    toe (x, y); with dq also the sole's velocity.  Heel and toe of the foot lie along the sole,
    heel_offset behind and foot - heel_offset ahead of the shank axis (Appendix A geometry)."""
    th = to_abs(model, q)
    p = model.points(th)
    sole = p["foot_sw"]
    t5 = th[4]
    a = model.anthro
    perp = np.array([math.cos(t5), math.sin(t5)])
    toe = sole + (a.foot_length_m - a.heel_offset_m) * perp
    if dq is None:
        return sole, toe
    J = foot_jacobian(model, q)
    return sole, toe, J @ np.asarray(dq, dtype=float)


def swing_heel(model, q):
    th = to_abs(model, q)
    t5 = th[4]
    return model.points(th)["foot_sw"] - model.anthro.heel_offset_m * np.array(
        [math.cos(t5), math.sin(t5)])


def foot_jacobian(model, q):
    """d(swing heel)/dq (2 x 5) in medical coordinates."""
    th = to_abs(model, q)
    s, c = np.sin(th), np.cos(th)
    l = model.l
    Jth = np.array([[l[0] * c[0], l[1] * c[1], 0.0, l[3] * c[3], l[4] * c[4]],
                    [-l[0] * s[0], -l[1] * s[1], 0.0, l[3] * s[3], l[4] * s[4]]])
    return Jth @ M


def constraint_rows(model, phase, q, dq):
    """(Phi, J, Jdot dq) in medical coordinates for a phase.

    'ss1': stance knee locked; 'ss2': both knees locked; 'ds1': front heel pinned + back knee
    locked; 'ds2': front heel pinned.  Phi of the heel rows is the heel position relative to the
    origin (the caller subtracts the step), of a knee row its angle."""
    q = np.asarray(q, dtype=float)
    dq = np.asarray(dq, dtype=float)
    rows, phis, jd = [], [], []
    if phase in ("ds1", "ds2"):
        th = to_abs(model, q)
        dth = dq @ M.T
        s, c = np.sin(th), np.cos(th)
        l = model.l
        x = l[0] * s[0] + l[1] * s[1] + l[3] * s[3] + l[4] * s[4]
        y = l[0] * c[0] + l[1] * c[1] - l[3] * c[3] - l[4] * c[4]
        Jq = foot_jacobian(model, q)
        w2 = dth ** 2
        jdx = -(l[0] * s[0] * w2[0] + l[1] * s[1] * w2[1] + l[3] * s[3] * w2[3]
                + l[4] * s[4] * w2[4])
        jdy = (-l[0] * c[0] * w2[0] - l[1] * c[1] * w2[1] + l[3] * c[3] * w2[3]
               + l[4] * c[4] * w2[4])
        rows += [Jq[0], Jq[1]]
        phis += [x, y]
        jd += [jdx, jdy]
    if phase in ("ss1", "ss2", "ds1"):
        e = np.zeros(5)
        e[ST_KNEE] = 1.0
        rows.append(e)
        phis.append(q[ST_KNEE])
        jd.append(0.0)
    if phase == "ss2":
        e = np.zeros(5)
        e[SW_KNEE] = 1.0
        rows.append(e)
        phis.append(q[SW_KNEE])
        jd.append(0.0)
    return np.array(phis), np.array(rows).reshape(len(rows), 5), np.array(jd)


def dynamics_terms(model, q, dq, ddq=None):
    """(D_q, need_q) with need_q = M^T (D th'' + H th'^2 + G) (th'' = M q'', or 0)."""
    th = to_abs(model, q)
    dth = np.asarray(dq, dtype=float) @ M.T
    D = model.D(th)
    rhs = model.H(th) @ dth ** 2 + model.G(th)
    if ddq is not None:
        rhs = rhs + D @ (M @ np.asarray(ddq, dtype=float))
    return M.T @ D @ M, M.T @ rhs


# An ankle torque (ground on the stance shank, i.e. the centre of pressure moving along a foot)
# acts on the absolute shank angle th1 = torso - st_hip + st_knee: direction M^T e_1 in q.
ANKLE = M.T @ np.array([1.0, 0.0, 0.0, 0.0, 0.0])


def input_matrix(inputs):
    """5 x k matrix of generalized-force directions in q for named inputs (a medical joint
    name, or 'ankle')."""
    B = np.zeros((5, len(inputs)))
    for j, name in enumerate(inputs):
        if name == "ankle":
            B[:, j] = ANKLE
        else:
            B[NAMES.index(name), j] = 1.0
    return B


def inverse_dynamics(model, phase, q, dq, ddq, inputs, method="min_norm"):
    """(tau over `inputs`, lam, residual) realising the motion at one instant (Sec. 5.1)."""
    Dq, need = dynamics_terms(model, q, dq, ddq)
    B = input_matrix(inputs)
    if phase == "ss0":
        J, jd = np.zeros((0, 5)), np.zeros(0)
    else:
        _, J, jd = constraint_rows(model, phase, q, dq)
    k = J.shape[0]
    if method == "min_norm":
        A = np.hstack([J.T, B])
        x = np.linalg.lstsq(A, need, rcond=None)[0]
        lam, tau = x[:k], x[k:]
    elif method == "tau_min":
        if k:
            # lam takes every component it can: least squares in lam first on the part of need
            # the inputs cannot reach, then tau of least norm on the rest.
            A = np.hstack([J.T, B])
            # weight lam columns heavily (cheap) -> lam unpenalised in the limit
            W = np.concatenate([np.full(k, 1e3), np.ones(B.shape[1])])
            y = np.linalg.lstsq(A * W, need, rcond=None)[0]
            x = y * W
        else:
            x = np.linalg.lstsq(B, need, rcond=None)[0]
        lam, tau = x[:k], x[k:]
    elif method == "pseudo_jacobian":
        Dinv = np.linalg.inv(Dq)
        rhs_free = need - Dq @ np.asarray(ddq, dtype=float)  # H th'^2 + G in q
        top = np.hstack([J @ Dinv @ J.T, J @ Dinv @ B])
        bot = np.hstack([J.T, B])
        A = np.vstack([top, bot])
        b = np.concatenate([J @ Dinv @ rhs_free - jd, need])
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        lam, tau = x[:k], x[k:]
    else:
        raise ValueError("unknown inverse-dynamics method %r" % method)
    residual = need - J.T @ lam - B @ tau
    return tau, lam, residual


def pseudo_jacobian_rank(model, phase, q, dq):
    """Smallest singular value of J D^-1 J^T in q (Sec. 5.1: the pseudo-Jacobian loses rank)."""
    Dq, _ = dynamics_terms(model, q, dq)
    _, J, _ = constraint_rows(model, phase, q, dq)
    if J.shape[0] == 0:
        return float("inf")
    return float(np.linalg.svd(J @ np.linalg.inv(Dq) @ J.T, compute_uv=False)[-1])


def forward_dynamics(model, phase, q, dq, tau, inputs, baumgarte=0.0, step=0.0):
    """q'' and lam of Eq. 3.4 in q for input torques tau (the consistency check of Sec. 5.1)."""
    Dq, need0 = dynamics_terms(model, q, dq)
    rhs = input_matrix(inputs) @ np.asarray(tau, dtype=float) - need0
    if phase == "ss0":
        return np.linalg.solve(Dq, rhs), np.zeros(0)
    phi, J, jd = constraint_rows(model, phase, q, dq)
    if phase in ("ds1", "ds2"):
        phi = phi.copy()
        phi[0] -= step
    k = J.shape[0]
    A = np.zeros((5 + k, 5 + k))
    A[:5, :5] = Dq
    A[:5, 5:] = -J.T
    A[5:, :5] = J
    b = np.concatenate([rhs, -jd - 2 * baumgarte * (J @ dq) - baumgarte ** 2 * phi])
    sol = np.linalg.solve(A, b)
    return sol[:5], sol[5:]


def energy(model, q, dq):
    """(kinetic, potential) J of the analytic model at medical (q, dq)."""
    th = to_abs(model, q)
    return model.energy(th, np.asarray(dq, dtype=float) @ M.T)


# --- batched Appendix B (the optimisers evaluate many instants at once) -----------------------
def batched_DHG(model, th):
    """D (n,5,5), H (n,5,5), G (n,5) of Appendix B for absolute angles th (n,5); the same
    formulas as FiveLink.D/H/G (tests compare them), vectorised over instants."""
    th = np.atleast_2d(th)
    n = th.shape[0]
    t1, t2, t3, t4, t5 = th.T
    md = model
    D = np.zeros((n, 5, 5))
    D[:, 0, 0], D[:, 1, 1], D[:, 2, 2], D[:, 3, 3], D[:, 4, 4] = (md.D11, md.D22, md.D33,
                                                                  md.D44, md.D55)
    H = np.zeros((n, 5, 5))
    pairs = ((0, 1, md.p12, t1 - t2, 1), (0, 2, md.p13, t1 - t3, 1), (0, 3, md.p14, t1 + t4, -1),
             (0, 4, md.p15, t1 + t5, -1), (1, 2, md.p23, t2 - t3, 1), (1, 3, md.p24, t2 + t4, -1),
             (1, 4, md.p25, t2 + t5, -1), (3, 4, md.p45, t4 - t5, 1))
    for i, j, p, ang, sg in pairs:
        c = p * np.cos(ang)
        D[:, i, j] = c
        D[:, j, i] = c
        s = p * np.sin(ang)
        # Eq. B.3 (h52 corrected): h_ij = sg * p sin(ang), h_ji = -p sin(ang) for the
        # difference pairs and -p sin(ang) for both of the sum pairs
        if sg > 0:
            H[:, i, j] = s
            H[:, j, i] = -s
        else:
            H[:, i, j] = -s
            H[:, j, i] = -s
    if md.hip_armature:
        D = D + md._armature
    s = np.sin(th)
    G = np.stack([-md.g1 * s[:, 0], -md.g2 * s[:, 1], -md.g3 * s[:, 2], md.g4 * s[:, 3],
                  md.g5 * s[:, 4]], axis=1)
    return D, H, G


def batched_need(model, q, dq, ddq):
    """(D_q (n,5,5), need_q (n,5)) for medical q, dq, ddq of shape (n,5)."""
    th = to_abs(model, q)
    dth = dq @ M.T
    D, H, G = batched_DHG(model, th)
    rhs = np.einsum("nij,nj->ni", H, dth ** 2) + G + np.einsum("nij,nj->ni", D, ddq @ M.T)
    return np.einsum("ji,njk,kl->nil", M, D, M), rhs @ M


def batched_heel_jacobian(model, q):
    th = to_abs(model, q)
    s, c = np.sin(th), np.cos(th)
    l = model.l
    n = th.shape[0]
    J = np.zeros((n, 2, 5))
    J[:, 0] = np.stack([l[0] * c[:, 0], l[1] * c[:, 1], 0 * c[:, 0], l[3] * c[:, 3],
                        l[4] * c[:, 4]], axis=1)
    J[:, 1] = np.stack([-l[0] * s[:, 0], -l[1] * s[:, 1], 0 * c[:, 0], l[3] * s[:, 3],
                        l[4] * s[:, 4]], axis=1)
    return J @ M


def batched_shoulder_jacobian(model, q):
    """d(shoulder)/dq (n, 2, 5): where the pilot's crutch forces act (seed Sec. 5.2's pilot,
    hil_bench/plant/dynamic.py PilotModel: shoulder_above_hip along the torso)."""
    th = to_abs(model, q)
    s, c = np.sin(th), np.cos(th)
    l = model.l
    h = model.anthro.shoulder_above_hip_m
    z = 0 * c[:, 0]
    J = np.zeros((th.shape[0], 2, 5))
    J[:, 0] = np.stack([l[0] * c[:, 0], l[1] * c[:, 1], h * c[:, 2], z, z], axis=1)
    J[:, 1] = np.stack([-l[0] * s[:, 0], -l[1] * s[:, 1], -h * s[:, 2], z, z], axis=1)
    return J @ M


def batched_momentum_rate(model, q, dq, ddq):
    """d/dt of the whole body's linear momentum (n, 2) for medical q, dq, ddq (n, 5): each link's
    direction enters the mass-weighted CoM sum with the coefficient of its gravity term
    (g_k / g of Appendix B: links 1-3 point up from the pivot, 4-5 down from the hip)."""
    th = to_abs(model, q)
    dth = dq @ M.T
    ddth = ddq @ M.T
    C = np.array([model.g1, model.g2, model.g3, model.g4, model.g5]) / model.g
    s, c = np.sin(th), np.cos(th)
    w2 = dth ** 2
    ax = (C * (c * ddth - s * w2)).sum(axis=1)
    up = np.array([1.0, 1.0, 1.0, -1.0, -1.0])  # y of a link's direction: +cos up, -cos down
    ay = (C * up * (-s * ddth - c * w2)).sum(axis=1)
    return np.stack([ax, ay], axis=1)


def batched_pivot_force(model, q, dq, ddq, crutch):
    """Ground force on the stance pivot (n, 2), N: Newton for the whole body, with the pilot's
    crutch force at the shoulder (n, 2) the only other external force besides gravity (torques
    on the torso are internal to this balance)."""
    mg = float(np.sum(model.m)) * model.g
    return batched_momentum_rate(model, q, dq, ddq) + np.array([0.0, mg]) - crutch


def swing_lowest(model, q, toe_m=None, heel_m=None):
    """Lowest point (x, y) of the swing foot (its sole point under the shank, its toe, its
    heel): the foot's contact candidate with the floor, y = 0 at the stance pivot.  The foot is
    at right angles to the shank, its toe toe_m ahead of and its heel heel_m behind the shank's
    end (default: the model's anthropometry)."""
    a = model.anthro
    toe_m = a.foot_length_m - a.heel_offset_m if toe_m is None else toe_m
    heel_m = a.heel_offset_m if heel_m is None else heel_m
    th = to_abs(model, q)
    sole = model.points(th)["foot_sw"]
    perp = np.array([math.cos(th[4]), math.sin(th[4])])
    return min((sole, sole + toe_m * perp, sole - heel_m * perp), key=lambda p: p[1])


def batched_inverse_dynamics(model, phase, q, dq, ddq, inputs, method="min_norm",
                             weights=None):
    """inverse_dynamics for n instants at once (min_norm and tau_min); returns tau (n,k),
    lam (n,c), residual norm (n,).  Inputs 'crutch_x', 'crutch_y' are the pilot's crutch force
    (N) at the shoulder; `weights` scale each input's share of the norm (larger = cheaper)."""
    Dq, need = batched_need(model, q, dq, ddq)
    n = q.shape[0]
    B = np.broadcast_to(input_matrix([i if not i.startswith("crutch") else "torso"
                                      for i in inputs]), (n, 5, len(inputs))).copy()
    if any(i.startswith("crutch") for i in inputs):
        Js = batched_shoulder_jacobian(model, q)
        for j, name in enumerate(inputs):
            if name == "crutch_x":
                B[:, :, j] = Js[:, 0]
            elif name == "crutch_y":
                B[:, :, j] = Js[:, 1]
    rows = []
    if phase in ("ds1", "ds2"):
        Jh = batched_heel_jacobian(model, q)
        rows += [Jh[:, 0], Jh[:, 1]]
    for j, ph in ((ST_KNEE, ("ss1", "ss2", "ds1")), (SW_KNEE, ("ss2",))):
        if phase in ph:
            e = np.zeros((n, 5))
            e[:, j] = 1.0
            rows.append(e)
    k = len(rows)
    cols = [np.stack(rows, axis=2)] if k else []
    cols.append(B)
    A = np.concatenate(cols, axis=2)
    wi = np.ones(len(inputs)) if weights is None else np.asarray(weights, dtype=float)
    if method == "tau_min" and k:
        W = np.concatenate([np.full(k, 1e3), wi])
    elif method in ("min_norm", "tau_min"):
        W = np.concatenate([np.ones(k), wi])
    else:
        raise ValueError("batched inverse dynamics: method %r" % method)
    Aw = A * W
    # minimum-norm least squares per instant via the pseudo-inverse
    x = np.einsum("nij,nj->ni", np.linalg.pinv(Aw), need) * W
    res = need - np.einsum("nij,nj->ni", A, x)
    return x[:, k:], x[:, :k], np.linalg.norm(res, axis=1)


CRUTCH_LEVER_M = 1.0  # a crutch newton costs like a torque newton-metre at 1 m
