"""Boundary postures of the optimised phases, from the Chapter 3 / Appendix C kinematics.

All postures are medical q = [torso, st_hip, st_knee, sw_hip, sw_knee] in radians for a model of
model.py.  Double stance uses the toe-pivot model (origin at the back toe, front heel at
(L, 0) with L the Eq. 4.2 step b, 30.68 cm for the seed's pilot); single stance the heel-pivot
model (origin at the stance heel).

    ds1_start  heel strike: both knees straight, front heel on the ground (Fig. 4.17)
    ds1_end    front ankle flexed by `ankle` (Sec. 4.6: 6 deg), back knee straight (four-bar)
    ds2_end    back toe, knee and hip in line (Eq. 4.2: "the rear knee in line"), front knee
               straight; with L = b the front leg is vertical
    ss1_start  the same posture seen from the new stance heel: stance leg straight and vertical,
               swing toe on the ground b behind it
    ss1_end    heel strike seen from the stance heel: both legs straight, heels b + foot apart
               (Eq. 4.3 as printed, 53.43 cm), the stance foot still flat (point feet cannot roll)
"""
import math

import numpy as np
from scipy.optimize import least_squares

from firmware.control import gait as G
from host_tools.gaitopt import model as MD


def _solve(model, q0, free, residual):
    q0 = np.array(q0, dtype=float)

    def f(x):
        q = q0.copy()
        q[free] = x
        return residual(q)
    sol = least_squares(f, q0[free], xtol=1e-14, ftol=1e-14, gtol=1e-14)
    q = q0.copy()
    q[free] = sol.x
    if np.max(np.abs(residual(q))) > 1e-9:
        raise ValueError("posture has no solution (kinematics, docs/optimal_gaits.md)")
    return q


def step_b(anthro):
    """Eq. 4.2's b: back toe to front heel at the end of double stance (m)."""
    return G.step_length_eq43(anthro.foot_length_m, anthro.shank.length_m,
                              anthro.thigh.length_m)[0]


def ds1_start(toe_model, L, torso):
    a = toe_model.anthro
    front, back = G.heel_strike(L, a.foot_length_m, a.shank.length_m, a.thigh.length_m, torso)
    q0 = [torso, back, 0.0, front, 0.0]
    return _solve(toe_model, q0, [1, 3], lambda q: MD.swing_foot(toe_model, q)[0] - [L, 0.0])


def ds1_end(toe_model, L, torso, ankle):
    a = toe_model.anthro
    kin = G.loop_closure(L, a.foot_length_m, a.shank.length_m, a.thigh.length_m, torso,
                         math.pi / 2 - ankle)
    q0 = [torso, kin[1], 0.0, kin[0], kin[2]]

    def r(q):
        th5 = MD.to_abs(toe_model, q)[4]
        return np.concatenate([MD.swing_foot(toe_model, q)[0] - [L, 0.0], [th5 + ankle]])
    return _solve(toe_model, q0, [1, 3, 4], r)


def ds2_end(toe_model, L, torso):
    q0 = [torso, torso - 0.2, MD.knee_offset(toe_model), torso, 0.0]
    return _solve(toe_model, q0, [1, 3], lambda q: MD.swing_foot(toe_model, q)[0] - [L, 0.0])


def ss1_start(heel_model, torso):
    """Stance leg vertical from its heel; swing toe on the ground b behind, knee in line."""
    a = heel_model.anthro
    b = step_b(a)
    hip = np.array([0.0, a.shank.length_m + a.thigh.length_m])
    u = (np.array([-b, 0.0]) - hip)
    u /= np.linalg.norm(u)
    th4 = math.atan2(u[0], -u[1])
    delta = math.atan2(a.foot_length_m, a.shank.length_m)
    return np.array([torso, torso, 0.0, th4 + torso, delta])


def ss1_end(heel_model, torso, heel_to_heel=None):
    a = heel_model.anthro
    D = step_b(a) + a.foot_length_m if heel_to_heel is None else heel_to_heel
    leg = a.shank.length_m + a.thigh.length_m
    alpha = math.asin(D / 2.0 / leg)
    return np.array([torso, torso - alpha, 0.0, torso + alpha, 0.0])
