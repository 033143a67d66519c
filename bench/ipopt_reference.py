"""The MPC's problem solved to convergence by IPOPT: the benchmark's baseline (bench/mpc.py) and
tests/test_mpc.py's check that the real-time iteration converges to the optimum of the problem it claims to solve."""

from __future__ import annotations

import numpy as np

from mavrl_deploy.mpc.layout import IP_DT, IX_T, NP, NU, NX
from mavrl_deploy.mpc.problem import MpcProblem, import_casadi


class IpoptReference:
    """The same NLP written with CasADi Opti and solved to convergence by IPOPT: the benchmark's baseline and
    the tests' check that the real-time iteration converges to the optimum of the problem it claims to solve."""

    def __init__(self, problem: MpcProblem) -> None:
        ca = import_casadi()
        self.problem = problem
        N = problem.N
        opti = ca.Opti()
        self._X = opti.variable(NX, N + 1)
        self._U = opti.variable(NU, N)
        self._P = opti.parameter(NP, N + 1)
        self._x0 = opti.parameter(NX)
        cost = 0
        for k in range(N):
            xk, uk, pk = self._X[:, k], self._U[:, k], self._P[:, k]
            cost += 0.5 * ca.sumsqr(problem.stage_residual(xk, uk, pk)) + problem.slack_l1 * uk[4]
            opti.subject_to(self._X[:, k + 1] == problem.dynamics(xk, uk, pk[IP_DT]))
            opti.subject_to(opti.bounded(problem.u_lb[:4], uk[:4], problem.u_ub[:4]))
            opti.subject_to(uk[4] >= 0)
            if k > 0:
                opti.subject_to(problem.tilt(xk, uk) <= problem.tilt_bound)
            # the torque-authority rows (problem.path rows 1..4) hold at every stage
            opti.subject_to(opti.bounded(problem.path_lb[1:], problem.path(xk, uk)[1:], problem.path_ub[1:]))
        cost += 0.5 * ca.sumsqr(problem.terminal_residual(self._X[:, N], self._P[:, N]))
        opti.subject_to(self._X[:, 0] == self._x0)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self._opti = opti

    def solve(self, x0: np.ndarray, params: np.ndarray, x_init: np.ndarray | None = None,
              u_init: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """(X (N+1, NX), U (N, NU), converged) from initial state x0 and stage parameters (N+1, NP)."""
        opti = self._opti
        opti.set_value(self._x0, x0)
        opti.set_value(self._P, params.T)
        opti.set_initial(self._X, (np.tile(x0, (self.problem.N + 1, 1)) if x_init is None else x_init).T)
        if u_init is not None:
            opti.set_initial(self._U, u_init.T)
        else:
            u0 = np.zeros((self.problem.N, NU))
            u0[:, 0] = x0[IX_T]
            opti.set_initial(self._U, u0.T)
        try:
            sol = opti.solve()
            ok = True
        except RuntimeError:  # not converged: report the last iterate
            sol, ok = opti.debug, False
        x = np.asarray(sol.value(self._X)).reshape(NX, -1).T
        u = np.asarray(sol.value(self._U)).reshape(NU, -1).T
        return x, u, ok
