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


def test_cycle_double_stance_is_a_closed_chain_with_the_devices_hips():
    v = C.pilot_values(1.75, 80.7)
    cm = C.CycleModel(v)
    r = cm.evaluate(v)
    ds = r["ds"]
    m = cm.toe
    for i in range(0, len(ds["t_ms"]), 5):
        sole = MD.swing_foot(m, ds["q"][i])[0]
        assert sole == pytest.approx([ds["step_length_m"], 0.0], abs=1e-9)
    # the device's hips: the back hip of the plan at the end of double stance is point 2
    assert math.degrees(ds["q"][-1, MD.ST_HIP]) == pytest.approx(
        r["plan"].nodes[1 + 2] / 1000.0, abs=0.01)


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


@pytest.mark.xfail(reason="the optimiser's double-stance model still has the seed's free front "
                   "knee (cycle.py); since issue 14 the firmware keeps it locked (docs/gait.md "
                   "s.13), so the starting set violates the model's torso continuity: the model "
                   "needs the new phase (issue 15, docs/optimal_gaits.md)", strict=False)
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
