"""Sec. 5.1, parametric optimisation: quartic-spline nodes per joint -> inverse dynamics -> Eq. 5.1.

Every medical joint q_j(t) is an Appendix D angle-defined quartic spline through `n_nodes`
equally spaced nodes (quartic.Basis); the decision variables are the interior node angles and
the two end velocities of each joint that the phase leaves free (start and end angles come from
the kinematics, poses.py; a locked knee is constant).  At `n_samples` instants the inverse
dynamics (model.inverse_dynamics, Eq. 5.5 minimum norm by default) gives the inputs, and the
cost is C = integral tau . tau dt (Eq. 5.1, trapezoidal rule).  The phase's kinematic
constraints (closed chain at the nodes, impactless heel strike, ground clearance) are SLSQP
constraints, as the seed's fmincon SQP run had them ("implemented as either linear or nonlinear
constraints").  Between the nodes the closed chain is not enforced: Sec. 5.1's own point ("it's
entirely possible for the trajectories to violate the constraints"), reported as
`max_chain_violation_m`.
"""
import time

import numpy as np
from scipy.optimize import minimize

from host_tools.gaitopt import model as MD
from host_tools.gaitopt import quartic


class Phase:
    """One phase problem.  `locked`: joints held constant at their start angle; `end_rest`:
    joints whose end velocity is zero; `heel_pinned_at`: (L, 0) the front heel stays at (closed
    chain, double stance); `impactless`: swing heel velocity zero at the end (single stance);
    `clearance`: swing heel and toe above the ground (m) at interior samples."""

    def __init__(self, model, phase, duration, q_start, q_end, inputs, n_nodes=3,
                 n_samples=61, locked=(), end_rest=(), heel_pinned_at=None, impactless=False,
                 clearance=None, method="min_norm", start_rest=(), vmax=4.0, ranges=None):
        self.model = model
        self.phase = phase
        self.T = float(duration)
        self.q0 = np.asarray(q_start, dtype=float)
        self.q1 = np.asarray(q_end, dtype=float)
        self.inputs = tuple(inputs)
        self.n_nodes = int(n_nodes)
        self.t_nodes = np.linspace(0.0, self.T, self.n_nodes)
        self.ts = np.linspace(0.0, self.T, int(n_samples))
        self.basis = quartic.Basis(self.t_nodes, self.ts)
        self.locked = set(locked)
        self.end_rest = set(end_rest)
        self.start_rest = set(start_rest)
        self.heel = heel_pinned_at
        self.impactless = impactless
        self.clearance = clearance
        self.method = method
        self.vmax = vmax
        # joint ranges {joint index: (lo, hi)} in rad, checked at every sample
        self.ranges = dict(ranges or {})
        # decision layout per free joint: interior angles (n-2), v0, vN
        self.free = [j for j in range(5) if j not in self.locked]
        self.nper = self.n_nodes - 2 + 2

    # -- decision vector <-> node data --------------------------------------------------------
    def node_data(self, x):
        """(5, n+3) node data [q_0..q_n, v_0, v_n] per joint."""
        X = np.zeros((5, self.n_nodes + 2))
        X[:, 0] = self.q0
        X[:, self.n_nodes - 1] = self.q1
        for j in self.locked:
            X[j, :self.n_nodes] = self.q0[j]
        x = np.asarray(x, dtype=float)
        for i, j in enumerate(self.free):
            seg = x[i * self.nper:(i + 1) * self.nper]
            X[j, 1:self.n_nodes - 1] = seg[:self.n_nodes - 2]
            X[j, self.n_nodes] = 0.0 if j in self.start_rest else seg[-2]
            X[j, self.n_nodes + 1] = 0.0 if j in self.end_rest else seg[-1]
        return X

    def initial_guess(self):
        """Sec. 5.1: 'a linear blend between the nodes from the starting position to the ending
        position' (velocities of the blend)."""
        x = []
        v = (self.q1 - self.q0) / self.T
        for j in self.free:
            mids = [self.q0[j] + (self.q1[j] - self.q0[j]) * k / (self.n_nodes - 1)
                    for k in range(1, self.n_nodes - 1)]
            x += mids + [v[j], v[j]]
        return np.array(x)

    def trajectories(self, x):
        X = self.node_data(x)
        b = self.basis
        return X @ b.Q.T, X @ b.V.T, X @ b.A.T  # each (5, n_samples)

    # -- dynamics along the trajectory --------------------------------------------------------
    def evaluate(self, x):
        q, dq, ddq = self.trajectories(x)
        if self.method == "pseudo_jacobian":
            n = q.shape[1]
            out = [MD.inverse_dynamics(self.model, self.phase, q[:, i], dq[:, i], ddq[:, i],
                                       self.inputs, self.method) for i in range(n)]
            tau = np.array([o[0] for o in out])
            lam = np.array([o[1] for o in out])
            res = np.array([np.linalg.norm(o[2]) for o in out])
        else:
            tau, lam, res = MD.batched_inverse_dynamics(self.model, self.phase, q.T, dq.T,
                                                        ddq.T, self.inputs, self.method)
        return {"t": self.ts, "q": q, "dq": dq, "ddq": ddq, "tau": tau, "lam": lam,
                "residual": res}

    def cost(self, x):
        tau = self.evaluate(x)["tau"]
        return float(np.trapezoid(np.sum(tau * tau, axis=1), self.ts))

    # -- constraints ---------------------------------------------------------------------------
    def _heel_at(self, x, which):
        q, dq, _ = self.trajectories(x)
        out = []
        for i in which:
            heel, toe, v = MD.swing_foot(self.model, q[:, i], dq[:, i])
            out.append((heel, toe, v))
        return out

    def eq_constraints(self, x):
        c = []
        n = len(self.ts)
        node_idx = [int(round(k * (n - 1) / (self.n_nodes - 1))) for k in range(self.n_nodes)]
        if self.heel is not None:
            # closed chain at the interior nodes (the end nodes are the kinematics' postures,
            # fixed), velocity level at the end nodes
            for k, (heel, _, v) in zip(node_idx, self._heel_at(x, node_idx)):
                if k in (0, n - 1):
                    c += list(v)
                else:
                    c += list(heel - np.asarray(self.heel))
        if self.impactless:
            heel, _, v = self._heel_at(x, [n - 1])[0]
            c += list(v)
        return np.array(c) if c else np.zeros(0)

    def ineq_constraints(self, x):
        c = []
        if self.ranges:
            q = self.trajectories(x)[0]
            for j, (lo, hi) in self.ranges.items():
                c += list(q[j] - lo) + list(hi - q[j])
        if self.clearance is not None:
            n = len(self.ts)
            inner = range(2, n - 2)
            for heel, toe, _ in self._heel_at(x, inner):
                c += [heel[1] - self.clearance, toe[1] - self.clearance]
        return np.array(c) if c else np.zeros(0)

    def max_chain_violation(self, x):
        if self.heel is None:
            return 0.0
        q, _, _ = self.trajectories(x)
        return float(max(np.linalg.norm(MD.swing_foot(self.model, q[:, i])[0]
                                        - np.asarray(self.heel)) for i in range(q.shape[1])))

    def solve(self, maxiter=200, ftol=1e-6):
        x0 = self.initial_guess()
        cons = []
        if len(self.eq_constraints(x0)):
            cons.append({"type": "eq", "fun": self.eq_constraints})
        if len(self.ineq_constraints(x0)):
            cons.append({"type": "ineq", "fun": self.ineq_constraints})
        bounds = []
        for j in self.free:
            bounds += [(-np.pi, np.pi)] * (self.n_nodes - 2) + [(-self.vmax, self.vmax)] * 2
        t0 = time.perf_counter()
        scale = 1e-3  # cost in kN^2 m^2 s: SLSQP's ftol is absolute
        sol = minimize(lambda x: self.cost(x) * scale, x0, method="SLSQP", constraints=cons,
                       bounds=bounds, options={"maxiter": maxiter, "ftol": ftol})
        sol.fun = sol.fun / scale
        out = self.evaluate(sol.x)
        out.update(x=sol.x, success=bool(sol.success), status=int(sol.status),
                   message=str(sol.message), iterations=int(sol.nit), cost=float(sol.fun),
                   seconds=time.perf_counter() - t0,
                   max_chain_violation_m=self.max_chain_violation(sol.x),
                   eq_violation=float(np.max(np.abs(self.eq_constraints(sol.x))))
                   if len(self.eq_constraints(sol.x)) else 0.0,
                   inputs=self.inputs)
        return out


def peaks(result):
    """Peak |tau| per input name (N m)."""
    return {n: float(np.max(np.abs(result["tau"][:, i]))) for i, n in enumerate(result["inputs"])}
