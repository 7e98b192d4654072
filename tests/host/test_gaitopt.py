"""host_tools/gaitopt (seed Chapter 5): the model, the constraints, the CLI.

Independent references: the firmware's own Appendix D solver for the spline basis; the analytic
model's forward dynamics (FiveLink, cross-checked against MuJoCo in tests/bench) and energy
conservation for the inverse dynamics; the Appendix C / Sec. 4.6 kinematics for the postures;
the firmware's params.validate for the output file.
"""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from firmware import params as P
from firmware.control import spline as SP
from host_tools.gaitopt import cycle as C
from host_tools.gaitopt import discretised as DZ
from host_tools.gaitopt import model as MD
from host_tools.gaitopt import poses as PS
from host_tools.gaitopt import quartic

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SEED = MD.seed_pilot()
T6 = math.radians(6.0)


def test_quartic_basis_matches_the_firmware_solver():
    t = [0.0, 0.25, 0.6]
    q, v0, vn = [0.1, 0.5, -0.2], 0.3, 0.0
    ts = np.linspace(0, 0.6, 37)
    b = quartic.Basis(t, ts)
    x = np.array(q + [v0, vn])
    pieces = SP.solve_quartic_angle([1000 * x for x in t], [1000 * x for x in q],
                                    1000 * v0, 1000 * vn)
    ref = np.array([SP.eval_pieces(pieces, 1000 * s) for s in ts]) / 1000.0
    assert np.allclose(b.Q @ x, ref[:, 0], atol=1e-9)
    assert np.allclose(b.V @ x, ref[:, 1], atol=1e-7)


@pytest.mark.parametrize("pivot", ["heel", "toe"])
def test_batched_appendix_b_equals_fivelink(pivot):
    m = MD.heel_pivot(SEED) if pivot == "heel" else MD.ToePivotFiveLink(SEED)
    th = np.random.default_rng(3).normal(size=(6, 5))
    D, H, G = MD.batched_DHG(m, th)
    for i in range(6):
        assert np.allclose(D[i], m.D(th[i])) and np.allclose(H[i], m.H(th[i]))
        assert np.allclose(G[i], m.G(th[i]))


def test_toe_pivot_keeps_the_toe_to_hip_length_of_appendix_c():
    m = MD.ToePivotFiveLink(SEED)
    q = np.array([0.1, -0.3, 0.0, 0.2, 0.0])          # knee straight
    hip = MD.points(m, q)["hip"]
    a = SEED
    l1 = math.hypot(a.foot_length_m, a.shank.length_m + a.thigh.length_m)   # Eq. C.4
    assert np.linalg.norm(hip) == pytest.approx(l1, rel=1e-9)


def test_postures_follow_the_seed_kinematics():
    m = MD.ToePivotFiveLink(SEED)
    L = PS.step_b(SEED)
    assert L == pytest.approx(0.3068, abs=5e-4)            # Sec. 4.6: 30.68 cm
    q = PS.ds1_end(m, L, T6, T6)
    # Sec. 4.6 / docs/gait.md: stance start (front hip at the end of DS phase 1) 17.82 deg
    assert math.degrees(q[MD.SW_HIP]) == pytest.approx(17.82, abs=0.05)
    q2 = PS.ds2_end(m, L, T6)
    # Eq. 4.2: with L = b the front leg is vertical at the end of double stance
    assert math.degrees(q2[MD.SW_HIP]) == pytest.approx(6.0, abs=1e-6)


def _motion(T=0.4, n=401):
    """A smooth single-stance motion (heel pivot, stance knee straight)."""
    t = np.linspace(0, T, n)
    s = t / T
    q = np.zeros((n, 5))
    q[:, 0] = T6 + 0.05 * np.sin(np.pi * s)
    q[:, 1] = T6 - 0.3 * s
    q[:, 3] = -0.2 + 0.6 * s ** 2 * (3 - 2 * s)
    q[:, 4] = 0.4 * np.sin(np.pi * s)
    dq = np.gradient(q, t, axis=0, edge_order=2)
    ddq = np.gradient(dq, t, axis=0, edge_order=2)
    return t, q, dq, ddq


def test_inverse_dynamics_reproduces_the_motion_in_forward_simulation():
    """Sec. 5.1's own test of an inverse-dynamics solution: plug the torques into the forward
    dynamics (Eq. 3.4 with the knee-lock constraint) and get the motion back."""
    m = MD.heel_pivot(SEED)
    inputs = ("torso", "st_hip", "sw_hip", "sw_knee")  # fully actuated in phase ss1
    t, q, dq, ddq = _motion()
    tau = np.array([MD.inverse_dynamics(m, "ss1", q[i], dq[i], ddq[i], inputs)[0]
                    for i in range(len(t))])
    res = [np.linalg.norm(MD.inverse_dynamics(m, "ss1", q[i], dq[i], ddq[i], inputs)[2])
           for i in range(len(t))]
    assert max(res) < 1e-8
    x, v = q[0].copy(), dq[0].copy()
    h = t[1] - t[0]
    for i in range(len(t) - 1):   # RK4 with the torques linear between samples
        def f(xx, vv, a):
            u = tau[i] * (1 - a) + tau[i + 1] * a
            return vv, MD.forward_dynamics(m, "ss1", xx, vv, u, inputs, baumgarte=20.0)[0]
        k1 = f(x, v, 0.0)
        k2 = f(x + h / 2 * k1[0], v + h / 2 * k1[1], 0.5)
        k3 = f(x + h / 2 * k2[0], v + h / 2 * k2[1], 0.5)
        k4 = f(x + h * k3[0], v + h * k3[1], 1.0)
        x = x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    assert np.max(np.abs(x - q[-1])) < math.radians(0.2)


def test_inverse_dynamics_torques_do_the_work_the_energy_says():
    m = MD.heel_pivot(SEED)
    inputs = ("torso", "st_hip", "sw_hip", "sw_knee")
    t, q, dq, ddq = _motion()
    tau = np.array([MD.inverse_dynamics(m, "ss1", q[i], dq[i], ddq[i], inputs)[0]
                    for i in range(len(t))])
    power = np.sum(tau * dq[:, [0, 1, 3, 4]], axis=1)   # the locked knee does no work
    work = np.trapezoid(power, t)
    e0 = sum(MD.energy(m, q[0], dq[0]))
    e1 = sum(MD.energy(m, q[-1], dq[-1]))
    assert work == pytest.approx(e1 - e0, rel=2e-3, abs=0.05)


def test_transcription_is_the_euler_step_of_the_constrained_forward_dynamics():
    """Eq. 5.8's rows hold, to rounding, on an explicit-Euler run of the analytic model's own
    constrained forward dynamics (KKT solve, model.forward_dynamics), and the closed chain holds
    on it to the Euler drift."""
    m = MD.ToePivotFiveLink(SEED)
    L = PS.step_b(SEED)
    N = 20
    inputs = ("st_hip", "sw_hip", "torso")
    tr = DZ.Transcription(m, "ds1", 0.3, N, PS.ds1_start(m, L, T6), PS.ds1_end(m, L, T6, T6),
                          inputs, step=L, end_joints=[4])
    Q = np.zeros((N + 1, 5))
    V = np.zeros((N + 1, 5))
    U = np.tile([10.0, -5.0, 3.0], (N, 1))
    Lm = np.zeros((N, 3))
    Q[0] = tr.q0
    for k in range(N):
        acc, lam = MD.forward_dynamics(m, "ds1", Q[k], V[k], U[k], inputs)
        Lm[k] = lam
        Q[k + 1] = Q[k] + V[k] * tr.dt
        V[k + 1] = V[k] + acc * tr.dt
    x = np.concatenate([Q.ravel(), V.ravel(), U.ravel(), Lm.ravel()])
    e = tr.eq(x)
    assert np.max(np.abs(e[:-1])) < 1e-9          # all rows but the end posture
    chain = max(np.linalg.norm(MD.swing_foot(m, q)[0] - [L, 0.0]) for q in Q)
    assert chain < 0.01                             # Euler drift, dt = 15 ms
    assert np.max(np.abs(Q[:, MD.ST_KNEE])) < 1e-12  # the back knee stays locked


def _ds(values):
    cm = C.CycleModel(values)
    r = cm.evaluate(values)
    return cm, r, r["ds"]


@pytest.mark.parametrize("pilot", [(1.75, 80.7), (1.52, 52.0), (1.88, 118.0)])
def test_cycle_double_stance_is_the_firmwares_locked_phase(pilot):
    """docs/gait.md s.13: both knees straight, the front heel the pivot, the device's hips; the
    back toe rises off the floor as the firmware's own heel-height formula (gait.heel_height, an
    independent forward kinematics with the back toe pinned) says for the same angles."""
    from firmware.control import gait as G
    v = C.pilot_values(*pilot)
    cm, r, ds = _ds(v)
    q = ds["q"]
    assert np.all(q[:, MD.ST_KNEE] == 0.0) and np.all(q[:, MD.SW_KNEE] == 0.0)
    assert np.all(ds["pivot"] == "heel")        # the front shank leans back all through
    assert ds["residual_max"] < 1e-8            # the inputs carry the whole motion
    plan = r["plan"]
    # the device's hips: front from point 4 to point 5 (stance_start), back from point 1 to 2
    nd = plan.nodes
    assert math.degrees(q[0, MD.ST_HIP]) == pytest.approx(nd[1 + 2 * 3] / 1000.0, abs=0.01)
    assert math.degrees(q[-1, MD.ST_HIP]) == pytest.approx(nd[1 + 2 * 4] / 1000.0, abs=0.01)
    assert math.degrees(q[0, MD.SW_HIP]) == pytest.approx(nd[1] / 1000.0, abs=0.01)
    assert math.degrees(q[-1, MD.SW_HIP]) == pytest.approx(nd[1 + 2] / 1000.0, abs=0.01)
    foot, shank, thigh = G.segment_lengths(v)
    torso = math.degrees(q[0, MD.TORSO])
    for i in range(0, len(ds["t_ms"]), 5):
        ref = -1000.0 * G.heel_height(math.degrees(q[i, MD.SW_HIP]), math.degrees(q[i, MD.ST_HIP]),
                                      torso, foot, shank, thigh)
        assert ds["back_toe_mm"][i] == pytest.approx(ref, abs=0.05)
    assert abs(ds["back_toe_mm"][0]) < 0.5             # heel strike: the triangle closes
    assert ds["back_toe_lift_end_mm"] >= C.BACK_TOE_LIFT_MM   # the knee gate's evidence
    assert np.all(np.diff(ds["back_toe_mm"]) >= 0.0)  # the toe only rises


def _com(m, q):
    """Mass-weighted sum of the link CoMs (2,) from the joint points (independent of the
    momentum formula in model.py)."""
    p = MD.points(m, q)
    l, d, mm = m.l, m.d, m.m
    c = [p["knee_st"] * d[0] / l[0],
         p["knee_st"] + (p["hip"] - p["knee_st"]) * d[1] / l[1],
         p["hip"] + (p["head"] - p["hip"]) * d[2] / l[2],
         p["hip"] + (p["knee_sw"] - p["hip"]) * (l[3] - d[3]) / l[3],
         p["knee_sw"] + (p["foot_sw"] - p["knee_sw"]) * (l[4] - d[4]) / l[4]]
    return sum(mi * ci for mi, ci in zip(mm, c))


def test_cycle_double_stance_balances_energy_and_momentum():
    """The locked phase's inverse dynamics against the analytic model: the inputs' work (hips,
    trunk, crutch force at the shoulder; the locked knees and the pinned heel do none) equals the
    change of kinetic + potential energy (FiveLink.energy), and the front heel's ground force plus
    the crutch force and gravity give the change of the body's momentum (CoMs from the joint
    points)."""
    v = C.pilot_values(1.75, 80.7)
    cm, r, ds = _ds(v)
    m = cm.heel
    t = ds["t_ms"] / 1000.0
    q, dq = ds["q"], ds["dq"]
    tau = np.column_stack([ds["hip_tau"][:, 1], ds["hip_tau"][:, 0], ds["pilot_tau"]])
    Js = MD.batched_shoulder_jacobian(m, q)
    power = (np.sum(tau * dq[:, [MD.SW_HIP, MD.ST_HIP, MD.TORSO]], axis=1)
             + np.einsum("nk,nkj,nj->n", ds["crutch"], Js, dq))
    work = np.trapezoid(power, t)
    e0, e1 = (sum(MD.energy(m, q[i], dq[i])) for i in (0, -1))
    assert abs(work) > 1.0
    assert work == pytest.approx(e1 - e0, rel=1e-3)
    mc = np.array([_com(m, qi) for qi in q])
    ac = np.gradient(np.gradient(mc, t, axis=0, edge_order=2), t, axis=0, edge_order=2)
    mg = float(np.sum(m.m)) * m.g
    ext = ds["heel_force"] + ds["crutch"] - np.array([0.0, mg])
    assert np.max(np.abs(ext[2:-2] - ac[2:-2])) < 1e-3 * mg   # finite differences: 1 ms^-2
    # the pilot and the front heel carry the weight between them; the heel does not slip
    assert np.all(ds["heel_force"][:, 1] > 0.0)
    assert ds["no_slip_margin_bw"] > 0.0


def test_stance_start_deg_does_not_shape_the_model():
    """Since issue 14 the firmware derives point 5 (gait.stance_start): Table 4.2's
    stance_start_deg is stored but changes nothing, so it is no decision variable and the model
    does not see it."""
    v = C.pilot_values(1.75, 80.7)
    w = list(v)
    w[P.P_STANCE_START_DEG] = 5000
    assert P.P_STANCE_START_DEG not in C.DECISION
    a, b = C.CycleModel(v).evaluate(v), C.CycleModel(w).evaluate(w)
    assert a["cost"] == b["cost"] and list(a["plan"].coef) == list(b["plan"].coef)


def test_default_set_meets_the_continuity_and_double_stance_constraints():
    """The starting set is a consistent walk in the model: heel strike puts the swing foot on
    the floor where double stance pins it, the back toe stays above the floor and is up at the
    end of double stance."""
    prob = C.Problem(C.pilot_values(1.75, 80.7))
    m = prob.margins(prob.baseline)
    for k in ("heel_strike_contact_mm", "back_toe_floor_mm", "back_toe_lift_mm",
              "heel_no_slip_bw", "knee_straight_at_strike_deg", "heel_strike_speed_m_s"):
        assert m[k] >= 0.0, (k, m[k])


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "host_tools", "gait", *args], cwd=ROOT,
                          capture_output=True, text=True)


def test_cli_usage_errors_exit_2(tmp_path):
    p = _cli("optimize", "--height", "1.75", "--out", str(tmp_path / "x.toml"))
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = _cli("optimize", "--height", "3.5", "--mass", "80", "--out", str(tmp_path / "x.toml"))
    assert p.returncode == 2 and "outside" in p.stderr
    assert not (tmp_path / "x.toml").exists()


def test_cli_not_converged_writes_no_parameter_file(tmp_path):
    out = tmp_path / "p.toml"
    p = _cli("optimize", "--height", "1.75", "--mass", "80.7", "--max-iter", "3", "--quiet",
             "--out", str(out))
    assert p.returncode == 1, p.stderr
    assert "did not converge" in p.stderr
    assert not out.exists()
    rep = json.loads((tmp_path / "p.report.json").read_text())
    # COBYLA spends n + 2 evaluations on its first simplex whatever the cap
    assert rep["converged"] is False and rep["solver"]["evaluations"] <= len(C.DECISION) + 2


def test_cli_optimised_file_is_accepted_by_the_device_table(tmp_path):
    out = tmp_path / "p.toml"
    p = _cli("optimize", "--height", "1.62", "--mass", "64", "--max-iter", "120", "--quiet",
             "--out", str(out))
    rep = json.loads((tmp_path / "p.report.json").read_text())
    if p.returncode != 0:
        pytest.fail("optimiser did not converge: %s" % rep["solver"])
    v = subprocess.run([sys.executable, "-m", "host_tools", "params", "validate", str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    assert v.returncode == 0, v.stdout + v.stderr
    assert rep["optimised"]["hip_rms_nm"] <= rep["start"]["hip_rms_nm"]
    assert all(x >= -1e-3 for x in rep["margins"].values() if isinstance(x, float))
    assert rep["optimised"]["hip_peak_nm"] <= C.HIP_PEAK_NM


def test_single_stance_parametric_peak_is_the_seeds_within_10_percent():
    """Sec. 5.1: 0.6 s, three nodes, hips only, Eq. 5.5 minimum norm, the 80.7 kg pilot:
    'a peak torque of around 52.87 N m' (Figs. 5.2/5.3).  Tolerance 10 %."""
    from host_tools.gaitopt import parametric as PM
    from host_tools.gaitopt import reproduce as RP
    _, r = RP.ss1(n_samples=61, maxiter=200)
    assert r["success"], r["message"]
    peak = max(PM.peaks(r).values())
    assert peak == pytest.approx(RP.SEED_SS1_PEAK_NM, rel=0.10)
    # the heel strike is impactless (the constraint) and the stance knee never moved
    assert np.max(np.abs(r["q"][MD.ST_KNEE])) == 0.0
