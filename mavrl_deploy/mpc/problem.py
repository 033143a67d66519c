"""The optimal control problem (CasADi): dynamics, residuals, constraints, the RTI step as one function."""

from __future__ import annotations

import logging
import math

import numpy as np

from mavrl_deploy.airframe_limits import hover_angular_accel_rad_s2, rate_step_per_thrust
from mavrl_deploy.config import AirframeConfig, MpcConfig
from mavrl_deploy.mpc.layout import GRAVITY_M_S2, IP_AREF, IP_DT, IP_VREF, IP_YR, IX_Q, IX_T, IX_V, IX_W, NG, NP, NU, NX
from mavrl_deploy.mpc.limits import mpc_limits

log = logging.getLogger(__name__)

# --- the optimal control problem (CasADi) --------------------------------------------------------------


def import_casadi():
    import casadi  # heavy import kept out of module import (the CLI and tests import this module cheaply)

    return casadi


def _rot_sym(ca, q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def time_grid(horizon_s: float, steps: int, first_step_s: float) -> np.ndarray:
    """Shooting interval lengths (steps,): uniform, or growing geometrically from first_step_s to fill horizon_s.

    A short first interval resolves what the next few 10 ms ticks do (the command is re-planned every tick)
    while a few long ones still see past the next policy step; the same idea as acados' non-uniform grids.
    """
    uniform = horizon_s / steps
    if first_step_s <= 0.0 or abs(first_step_s - uniform) < 1e-12:
        return np.full(steps, uniform)
    if first_step_s > uniform:
        raise ValueError(f"mpc.first_step_s = {first_step_s} is longer than horizon_s / horizon_steps = {uniform:.4f}; "
                         "expected a first interval no longer than the mean (or 0 for a uniform grid)")
    lo, hi = 1.0, 1000.0  # ratio r with first * (r^steps - 1) / (r - 1) = horizon (bisection; monotonic in r)
    for _ in range(200):
        r = 0.5 * (lo + hi)
        total = first_step_s * (r ** steps - 1.0) / (r - 1.0)
        lo, hi = (r, hi) if total < horizon_s else (lo, r)
    dts = first_step_s * r ** np.arange(steps)
    return dts * (horizon_s / dts.sum())


class MpcProblem:
    """The NLP's pieces as CasADi functions, shared by the real-time iteration and the IPOPT baseline.

    Stage k (0 <= k < N) has states x_k (NX), inputs u_k (NU) and parameters p_k (NP: reference
    acceleration, yaw rate, implied velocity at t_k, interval length);
    the terminal node x_N has parameters p_N. Cost = sum_k 0.5 |r_k|^2 + slack_l1 * s_k, plus 0.5 |r_N|^2.
    """

    def __init__(self, airframe: AirframeConfig, mpc: MpcConfig) -> None:
        ca = import_casadi()
        self.airframe, self.mpc = airframe, mpc
        self.limits = mpc_limits(airframe, mpc)
        self.N = mpc.horizon_steps
        self.dt_grid = time_grid(mpc.horizon_s, mpc.horizon_steps, mpc.first_step_s)
        self.t_grid = np.r_[0.0, np.cumsum(self.dt_grid)]
        lim = self.limits
        self.u_lb = np.array([lim.thrust_min_m_s2, -lim.max_rate_rad_s, -lim.max_rate_rad_s, -lim.max_yaw_rate_rad_s, 0.0])
        self.u_ub = np.array([lim.thrust_max_m_s2, lim.max_rate_rad_s, lim.max_rate_rad_s, lim.max_yaw_rate_rad_s, np.inf])
        # qx^2 + qy^2 = sin^2(tilt / 2) = (1 - cos(tilt)) / 2 for an attitude q.
        self.tilt_bound = (1.0 - math.cos(lim.tilt_limit_rad)) / 2.0
        self.slack_l1 = mpc.weight_tilt_slack
        # Rate change per unit of mass-normalised thrust headroom the motors allow (rad/s per m/s^2).
        tau_rate_s = mpc.rate_time_constant_s if mpc.rate_time_constant_s > 0.0 else float(self.dt_grid[0])
        self.authority_rate_per_thrust = rate_step_per_thrust(airframe, tau_rate_s)
        k_t_max = self.authority_rate_per_thrust * lim.thrust_max_m_s2
        # Path rows per stage: tilt, then the four authority rows (see __init__ below).
        self.path_lb = np.array([-np.inf, -k_t_max, 0.0, -k_t_max, 0.0])
        self.path_ub = np.array([self.tilt_bound, 0.0, k_t_max, 0.0, k_t_max])
        drag = ca.DM(lim.drag_per_s)
        g_vec = ca.DM([0.0, 0.0, GRAVITY_M_S2])

        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        xn = ca.SX.sym("xn", NX)
        p = ca.SX.sym("p", NP)

        def accel(v, q, thrust):
            rot = _rot_sym(ca, q)
            return rot[:, 2] * thrust - g_vec - rot @ (drag * (rot.T @ v))

        def qdot(q, w):
            return 0.5 * ca.vertcat(-q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
                                    q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                                    q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                                    q[0] * w[2] + q[1] * w[1] - q[2] * w[0])

        def lag(x0, target, dt, tau):
            """Exact first-order lag x(dt) = target + (x0 - target) exp(-dt / tau); tau = 0 is no lag."""
            return target + (x0 - target) * ca.exp(-dt / tau) if tau > 0.0 else target + 0.0 * x0

        # RK4 on (v, q) with the thrust and body rates following their commands through exact first-order
        # lags (motor time constant; the autopilot's closed rate loop) sampled at the RK4 times. Exact and
        # stable for any lag, where an explicit step on a 30 ms lag would not be at 50 ms intervals.
        dt = p[IP_DT]
        tau_t, tau_w = lim.motor_time_constant_s, mpc.rate_time_constant_s
        v0, q0, t0, w0, c, wc = x[IX_V], x[IX_Q], x[IX_T], x[IX_W], u[0], u[1:4]
        t_half, t_end = lag(t0, c, 0.5 * dt, tau_t), lag(t0, c, dt, tau_t)
        w_half, w_end = lag(w0, wc, 0.5 * dt, tau_w), lag(w0, wc, dt, tau_w)
        k1v, k1q = accel(v0, q0, t0), qdot(q0, w0)
        k2v, k2q = accel(v0 + 0.5 * dt * k1v, q0 + 0.5 * dt * k1q, t_half), qdot(q0 + 0.5 * dt * k1q, w_half)
        k3v, k3q = accel(v0 + 0.5 * dt * k2v, q0 + 0.5 * dt * k2q, t_half), qdot(q0 + 0.5 * dt * k2q, w_half)
        k4v, k4q = accel(v0 + dt * k3v, q0 + dt * k3q, t_end), qdot(q0 + dt * k3q, w_end)
        x_next = ca.vertcat(v0 + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v),
                            q0 + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q), t_end, w_end)
        dt_sym = ca.SX.sym("dt")
        x_next_dt = ca.substitute(x_next, p, ca.vertcat(ca.DM.zeros(IP_DT), dt_sym))
        self.dynamics = ca.Function("mpc_dynamics", [x, u, dt_sym], [x_next_dt], ["x", "u", "dt"], ["x_next"])

        rot0 = _rot_sym(ca, q0)
        yaw_rate = (rot0[2, 1] * w0[1] + rot0[2, 2] * w0[2]) / (rot0[2, 1] ** 2 + rot0[2, 2] ** 2)
        a0 = accel(v0, q0, t0)
        sw = math.sqrt
        track = ca.vertcat(sw(mpc.weight_accel) * (a0 - p[IP_AREF]), sw(mpc.weight_vel) * (v0 - p[IP_VREF]),
                           sw(mpc.weight_yaw_rate) * (yaw_rate - p[IP_YR]))
        r_stage = ca.vertcat(
            track,
            sw(mpc.weight_rate) * wc[0:2],
            # Input smoothness through the lags: (c - T) / tau_t is the thrust slew and (w_cmd - w) / tau_w the
            # angular acceleration; stage-local, so the QP keeps HPIPM's block structure.
            sw(mpc.weight_smooth) * (c - t0) / GRAVITY_M_S2,
            sw(mpc.weight_smooth) * (wc - w0),
            # The same angular acceleration against the airframe's own: a small quad's motors give several times
            # a large one's, so the plan's aggressiveness follows the torque authority.
            sw(mpc.weight_authority) * (wc[0:2] - w0[0:2]) / (tau_rate_s * hover_angular_accel_rad_s2(airframe)),
            sw(mpc.weight_tilt_slack) * u[4],
        )
        tilt = q0[1] ** 2 + q0[2] ** 2 - u[4]
        # Torque authority: the rate loop asks for (w_cmd - w) / tau_w of angular acceleration, and a roll plus a
        # pitch demand share the same motors (|roll| + |pitch| <= headroom: the diamond |dx + dy|, |dx - dy|).
        # The motors' headroom around the thrust T is min(T, T_max - T) in mass-normalised units, so each
        # combination s obeys |s| <= k T and |s| <= k (T_max - T): the rows s - k T in [-k T_max, 0] and
        # s + k T in [0, k T_max] (linear, so exact in the QP). Airframe_limits.py derives k.
        k_auth = self.authority_rate_per_thrust
        d_rate = wc[0:2] - w0[0:2]
        s1, s2 = d_rate[0] + d_rate[1], d_rate[0] - d_rate[1]
        path = ca.vertcat(tilt, s1 - k_auth * t0, s1 + k_auth * t0, s2 - k_auth * t0, s2 + k_auth * t0)
        self.stage_residual = ca.Function("mpc_stage_residual", [x, u, p], [r_stage])
        self.terminal_residual = ca.Function("mpc_terminal_residual", [x, p], [track])
        self.tilt = ca.Function("mpc_tilt", [x, u], [tilt])
        self.path = ca.Function("mpc_path", [x, u], [path])
        self.accel = ca.Function("mpc_accel", [x], [a0])
        self.yaw_rate = ca.Function("mpc_yaw_rate", [x], [yaw_rate])

        # Gauss-Newton stage data: H = J^T J (+ a tiny regularisation), g = J^T r (+ the slack's L1 weight).
        xu = ca.vertcat(x, u)
        jac = ca.jacobian(r_stage, xu)
        reg = 1e-8 * ca.DM.eye(NX + NU)
        lin = ca.DM.zeros(NX + NU)
        lin[NX + 4] = self.slack_l1
        self.stage_data = ca.Function(
            "mpc_stage_data", [x, u, xn, p],
            [jac.T @ jac + reg, jac.T @ r_stage + lin, x_next - xn, ca.jacobian(x_next, xu), path, ca.jacobian(path, xu)])
        jac_n = ca.jacobian(track, x)
        self.terminal_data = ca.Function("mpc_terminal_data", [x, p], [jac_n.T @ jac_n + 1e-8 * ca.DM.eye(NX), jac_n.T @ track])

    def objective(self, x: np.ndarray, u: np.ndarray, params: np.ndarray) -> float:
        """The NLP cost of a trajectory (x: (N+1, NX), u: (N, NU), params: (N+1, NP)); for tests and the bench."""
        total = 0.0
        for k in range(self.N):
            r = np.asarray(self.stage_residual(x[k], u[k], params[k])).ravel()
            total += 0.5 * float(r @ r) + self.slack_l1 * float(u[k, 4])
        r = np.asarray(self.terminal_residual(x[self.N], params[self.N])).ravel()
        return total + 0.5 * float(r @ r)

    def build_rti(self):
        """One RTI step as an MX function (X, U, P) -> (X_new, U_new, ...), with the QP solver inside.

        Variables are ordered [x0 u0 x1 u1 ... xN] and constraints [gap0 path0 gap1 path1 ...] (path: the tilt
        and the torque-authority rows), the layout HPIPM's CasADi interface requires (its documentation). x0 is
        fixed through its bounds; the caller puts the measured state in X[:, 0].
        """
        ca = import_casadi()
        N, nxu = self.N, NX + NU
        X = ca.MX.sym("X", NX, N + 1)
        U = ca.MX.sym("U", NU, N)
        P = ca.MX.sym("P", NP, N + 1)
        stage = self.stage_data.map(N, "serial")
        h_all, g_all, gap_all, ab_all, tilt_all, dtilt_all = stage(X[:, :N], U, X[:, 1:], P[:, :N])
        h_n, g_n = self.terminal_data(X[:, N], P[:, N])
        h_blocks = ca.horzsplit(h_all, nxu)
        ab_blocks = ca.horzsplit(ab_all, nxu)
        dtilt_blocks = ca.horzsplit(dtilt_all, nxu)
        hess = ca.diagcat(*h_blocks, h_n)
        grad = ca.vertcat(ca.vec(g_all), g_n)
        a_stages = ca.diagcat(*[ca.vertcat(ab_blocks[k], dtilt_blocks[k]) for k in range(N)])
        minus_eye = ca.DM(N * (NX + NG), N * nxu + NX)
        for k in range(N):
            for i in range(NX):
                minus_eye[k * (NX + NG) + i, (k + 1) * nxu + i] = -1.0
        a_mat = ca.horzcat(a_stages, ca.MX(N * (NX + NG), NX)) + minus_eye
        w = ca.vertcat(ca.vec(ca.vertcat(X[:, :N], U)), X[:, N])
        lb_rest = np.concatenate([np.r_[self.u_lb, np.full(NX, -np.inf)]] * N)[:-NX]
        ub_rest = np.concatenate([np.r_[self.u_ub, np.full(NX, np.inf)]] * N)[:-NX]
        lb_rest = np.r_[lb_rest, np.full(NX, -np.inf)]
        ub_rest = np.r_[ub_rest, np.full(NX, np.inf)]
        lbx = ca.vertcat(ca.DM.zeros(NX), ca.DM(lb_rest) - w[NX:])
        ubx = ca.vertcat(ca.DM.zeros(NX), ca.DM(ub_rest) - w[NX:])
        # The tilt row is soft from stage 1 on (stage 0's attitude is measured); the authority rows hold at every stage.
        path_lb = np.tile(self.path_lb.reshape(NG, 1), (1, N))
        path_ub = np.tile(self.path_ub.reshape(NG, 1), (1, N))
        path_ub[0, 0] = np.inf
        lba = ca.vec(ca.vertcat(-gap_all, ca.DM(path_lb) - tilt_all))
        uba = ca.vec(ca.vertcat(-gap_all, ca.DM(path_ub) - tilt_all))
        qp = self._qp_solver(hess.sparsity(), a_mat.sparsity())
        sol = qp(h=hess, g=grad, a=a_mat, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        w_new = w + sol["x"]
        stages = ca.reshape(w_new[:N * nxu], nxu, N)
        x_new = ca.horzcat(stages[:NX, :], w_new[N * nxu:])
        u_new = stages[NX:, :]
        # Every output of the QP is wired to an output here: CasADi 3.7's HPIPM runtime writes its
        # multipliers without checking for a null output pointer.
        return ca.Function("mavrl_mpc_rti", [X, U, P], [x_new, u_new, sol["cost"], sol["lam_a"], sol["lam_x"]],
                           ["X", "U", "P"], ["X_new", "U_new", "qp_cost", "lam_a", "lam_x"])

    def _qp_solver(self, h_sp, a_sp):
        ca = import_casadi()
        N = self.N
        # speed_abs: HPIPM's fastest IPM variant (absolute formulation, no residuals on exit); an RTI step
        # needs the QP's solution, not its certificate. mu0 = 100 (default 10) starts the barrier at the
        # scale of this cost (weights up to 1e4 on the slack) and saves about a third of the iterations
        # (measured: 0.55 vs 0.85 ms per compiled step on this problem). iter_max 30 (default 15): the rare
        # hard tick (after fallback ticks, far from the warm start) converges instead of failing; easy
        # ticks stop after ~5 iterations either way.
        opts = {"N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [NG] * N + [0],
                "hpipm": {"mode": "speed_abs", "mu0": 100.0, "iter_max": 30}, "error_on_fail": True}
        return ca.conic("mavrl_mpc_qp", "hpipm", {"h": h_sp, "a": a_sp}, opts)
