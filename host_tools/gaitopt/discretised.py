"""Sec. 5.2, discretised optimisation: Euler transcription of the constrained dynamics (Eq. 5.8).

Decision variables: the state q(k), q'(k) at k = 0..N and the inputs tau(k) and constraint
forces lam(k) at k = 0..N-1 (medical coordinates, model.py).  Equality constraints, Eq. 5.8 row
by row, with q''(k) = (q'(k+1) - q'(k)) / dt:

    q(k+1) = q(k) + q'(k) dt                                   (explicit Euler, Eq. 5.6)
    D(q(k)) q''(k) + H q'(k)^2 + G = B tau(k) + J(q(k))^T lam(k)   (Eq. 3.4 in q)
    J(q(k)) q''(k) + J'(q(k)) q'(k) = 0                        (Eq. 5.2, acceleration level)
    Phi(q(0)) = 0,  J(q(0)) q'(0) = 0                          (position and velocity level)

plus the boundary postures of poses.py and optional input bounds.  Cost: Eq. 5.9,
C = sum_k tau(k) . tau(k) dt^2.  Solver: SLSQP, as the seed's fmincon SQP.  Initial guess as in
the seed: "a linear blend from the start of the phase to the end with a constant velocity.  The
control inputs were all assumed to be 0."
"""
import time

import numpy as np
from scipy.optimize import minimize

from host_tools.gaitopt import model as MD


class Transcription:
    def __init__(self, model, phase, duration, n_steps, q_start, q_end, inputs, step=0.0,
                 end_joints=None, input_bounds=None):
        self.model = model
        self.phase = phase
        self.N = int(n_steps)
        self.dt = float(duration) / self.N
        self.q0 = np.asarray(q_start, dtype=float)
        self.q1 = np.asarray(q_end, dtype=float)
        self.inputs = tuple(inputs)
        self.nu = len(self.inputs)
        self.step = float(step)
        self.B = MD.input_matrix(self.inputs)
        _, J, _ = MD.constraint_rows(model, phase, self.q0, np.zeros(5))
        self.nc = J.shape[0]
        # which absolute angles are fixed at the end (default: all joints' medical angles)
        self.end_abs = end_joints
        self.input_bounds = input_bounds or {}

    # layout: Q (N+1,5) | V (N+1,5) | U (N,nu) | L (N,nc)
    def split(self, x):
        N, nu, nc = self.N, self.nu, self.nc
        a = 0
        Q = x[a:a + (N + 1) * 5].reshape(N + 1, 5); a += (N + 1) * 5
        V = x[a:a + (N + 1) * 5].reshape(N + 1, 5); a += (N + 1) * 5
        U = x[a:a + N * nu].reshape(N, nu); a += N * nu
        L = x[a:a + N * nc].reshape(N, nc)
        return Q, V, U, L

    def initial_guess(self):
        s = np.linspace(0.0, 1.0, self.N + 1)[:, None]
        Q = self.q0 + s * (self.q1 - self.q0)
        V = np.tile((self.q1 - self.q0) / (self.N * self.dt), (self.N + 1, 1))
        return np.concatenate([Q.ravel(), V.ravel(), np.zeros(self.N * (self.nu + self.nc))])

    def cost(self, x):
        U = self.split(x)[2]
        return float(np.sum(U * U)) * self.dt ** 2

    def _rows(self, Q, V):
        n = Q.shape[0]
        rows, jd = [], []
        if self.phase in ("ds1", "ds2"):
            J = MD.batched_heel_jacobian(self.model, Q)
            th = MD.to_abs(self.model, Q)
            dth = V @ MD.M.T
            s, c = np.sin(th), np.cos(th)
            l = self.model.l
            w2 = dth ** 2
            rows += [J[:, 0], J[:, 1]]
            jd += [-(l[0] * s[:, 0] * w2[:, 0] + l[1] * s[:, 1] * w2[:, 1]
                     + l[3] * s[:, 3] * w2[:, 3] + l[4] * s[:, 4] * w2[:, 4]),
                   (-l[0] * c[:, 0] * w2[:, 0] - l[1] * c[:, 1] * w2[:, 1]
                    + l[3] * c[:, 3] * w2[:, 3] + l[4] * c[:, 4] * w2[:, 4])]
        for j, ph in ((MD.ST_KNEE, ("ss1", "ss2", "ds1")), (MD.SW_KNEE, ("ss2",))):
            if self.phase in ph:
                e = np.zeros((n, 5))
                e[:, j] = 1.0
                rows.append(e)
                jd.append(np.zeros(n))
        return np.stack(rows, axis=1), np.stack(jd, axis=1)

    def eq(self, x):
        Q, V, U, L = self.split(x)
        dt = self.dt
        A = (V[1:] - V[:-1]) / dt
        Qk, Vk = Q[:-1], V[:-1]
        Dq, need = MD.batched_need(self.model, Qk, Vk, A)
        J, jd = self._rows(Qk, Vk)
        dyn = need - U @ self.B.T - np.einsum("nci,nc->ni", J, L)
        acc = np.einsum("nci,ni->nc", J, A) + jd
        kin = Q[1:] - Q[:-1] - Vk * dt
        J0, _ = self._rows(Q[:1], V[:1])
        out = [kin.ravel(), dyn.ravel() / 100.0, acc.ravel(), (Q[0] - self.q0),
               (J0[0] @ V[0])]
        if self.end_abs is None:
            out.append(Q[-1] - self.q1)
        else:
            th_end = MD.to_abs(self.model, Q[-1:])[0]
            th_goal = MD.to_abs(self.model, self.q1[None])[0]
            out.append(th_end[self.end_abs] - th_goal[self.end_abs])
        return np.concatenate(out)

    def eq_jacobian(self, x, h=1e-7):
        """Forward-difference Jacobian of eq() using its band structure: the rows of step m
        depend only on the variables of steps m and m+1, so all even (odd) steps are perturbed
        at once (25 evaluations instead of one per variable)."""
        N, nu, nc = self.N, self.nu, self.nc
        f0 = self.eq(x)
        nv = len(x)
        Jac = np.zeros((len(f0), nv))
        ne = len(f0) - (N * 10 + N * nc + 5 + nc)
        # row index -> step it belongs to (None for rows of step 0/N boundaries)
        step_of = np.concatenate([np.repeat(np.arange(N), 5), np.repeat(np.arange(N), 5),
                                  np.repeat(np.arange(N), nc)])
        nb = len(step_of)
        q0_rows = np.arange(nb, nb + 5 + nc)
        end_rows = np.arange(nb + 5 + nc, nb + 5 + nc + ne)
        state_idx = lambda k, j: (k * 5 + j) if j < 5 else ((N + 1) * 5 + k * 5 + (j - 5))
        for c in (0, 1):
            ks = np.arange(c, N + 1, 2)
            for j in range(10):
                xp = x.copy()
                cols = np.array([state_idx(k, j) for k in ks])
                xp[cols] += h
                df = (self.eq(xp) - f0) / h
                var_step = np.where(step_of % 2 == c, step_of, step_of + 1)
                ok = var_step <= N
                rows = np.flatnonzero(ok)
                Jac[rows, [state_idx(k, j) for k in var_step[ok]]] = df[rows]
                if c == 0:
                    Jac[q0_rows, state_idx(0, j)] = df[q0_rows]
                if N % 2 == c:
                    Jac[end_rows, state_idx(N, j)] = df[end_rows]
        off = (N + 1) * 10
        for j in range(nu + nc):
            xp = x.copy()
            if j < nu:
                cols = off + np.arange(N) * nu + j
            else:
                cols = off + N * nu + np.arange(N) * nc + (j - nu)
            xp[cols] += h
            df = (self.eq(xp) - f0) / h
            Jac[np.arange(nb), cols[step_of]] = df[:nb]
        return Jac

    def cost_grad(self, x):
        g = np.zeros_like(x)
        off = (self.N + 1) * 10
        g[off:off + self.N * self.nu] = 2.0 * x[off:off + self.N * self.nu] * self.dt ** 2
        return g

    def solve(self, maxiter=300, ftol=1e-8):
        x0 = self.initial_guess()
        n = len(x0)
        bounds = [(None, None)] * n
        off = (self.N + 1) * 10
        for j, name in enumerate(self.inputs):
            if name in self.input_bounds:
                lo, hi = self.input_bounds[name]
                for k in range(self.N):
                    bounds[off + k * self.nu + j] = (lo, hi)
        t0 = time.perf_counter()
        sol = minimize(self.cost, x0, jac=self.cost_grad, method="SLSQP", bounds=bounds,
                       constraints=[{"type": "eq", "fun": self.eq, "jac": self.eq_jacobian}],
                       options={"maxiter": maxiter, "ftol": ftol})
        Q, V, U, L = self.split(sol.x)
        t = np.arange(self.N + 1) * self.dt
        phi = [np.linalg.norm(MD.swing_foot(self.model, q)[0] - [self.step, 0.0])
               for q in Q] if self.phase in ("ds1", "ds2") else [0.0]
        return {"t": t, "q": Q, "dq": V, "tau": U, "lam": L, "inputs": self.inputs,
                "success": bool(sol.success), "message": str(sol.message),
                "iterations": int(sol.nit), "cost": float(sol.fun),
                "eq_violation": float(np.max(np.abs(self.eq(sol.x)))),
                "max_chain_violation_m": float(max(phi)),
                "seconds": time.perf_counter() - t0}
