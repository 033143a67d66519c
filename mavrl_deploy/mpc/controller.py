"""`AccelMpc`: one real-time iteration per tick, with its fallback, events and counters."""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mavrl_deploy.config import AirframeConfig, MpcConfig
from mavrl_deploy.frames import rates_flu_to_frd, rates_frd_to_flu
from mavrl_deploy.mpc.codegen import CompiledRti, build_solver
from mavrl_deploy.mpc.fallback import geometric_command, hover_command, valid_action, valid_quat, valid_vec3
from mavrl_deploy.mpc.layout import (
    FALLBACK_REASONS,
    GRAVITY_M_S2,
    IP_AREF,
    IP_DT,
    IP_VREF,
    IP_YR,
    IX_Q,
    IX_T,
    IX_V,
    IX_W,
    NP,
    NU,
    NX,
)
from mavrl_deploy.mpc.limits import thrust_newton_to_norm, thrust_norm_to_newton
from mavrl_deploy.mpc.records import MpcEvent, MpcResult, MpcState
from mavrl_deploy.mpc.reference import shape_reference
from mavrl_deploy.records import PolicyAction, RateThrustCommand

log = logging.getLogger(__name__)

# --- the controller ------------------------------------------------------------------------------------


class AccelMpc:
    """Acceleration + yaw-rate reference -> FRD body rates + thrust 0..1, one RTI step per `solve` call.

    Contract: `solve` is called at the setpoint rate (50-100 Hz) with the latest state estimate and the
    latest policy action; it always returns a finite command within the airframe's thrust and rate limits
    and never raises. Non-nominal ticks are counted by reason in `counters`, kept in `events` (the last
    256) and logged (the 1st of each reason, every 10th up to 100, then the 1000th, 10000th, ...).
    Not thread-safe: one caller.
    Build cost: the first instance for a configuration compiles C (tens of seconds, once per machine;
    cached under $MAVRL_CACHE_DIR or ~/.cache/mavrl/mpc, or `codegen_dir`); later ones load it.
    """

    def __init__(self, airframe: AirframeConfig, mpc: MpcConfig, codegen_dir: str | Path | None = None,
                 timer: Callable[[], float] = time.perf_counter) -> None:
        self.airframe, self.config = airframe, mpc
        self.problem, self._rti_fn, so_path, self.backend_note = build_solver(airframe, mpc, codegen_dir)
        self.limits = self.problem.limits
        self.N = self.problem.N
        self._t_grid = self.problem.t_grid
        self._timer = timer
        self._compiled: CompiledRti | None = None
        if so_path is not None:
            try:
                self._compiled = CompiledRti(so_path, self._rti_fn.name(),
                                              [(self.N + 1, NX), (self.N, NU), (self.N + 1, NP)],
                                              [self._rti_fn.sparsity_out(i).nnz() for i in range(self._rti_fn.n_out())])
            except (OSError, AttributeError, RuntimeError) as exc:
                self.backend_note = f"interpreted: cannot load {so_path}: {exc}"
                log.warning("mpc: %s", self.backend_note)
        self.backend = "compiled" if self._compiled is not None else "interpreted"
        if self._compiled is not None:
            self._x_in, self._u_in, self._p_in = self._compiled.inputs
        else:
            self._x_in, self._u_in, self._p_in = np.zeros((self.N + 1, NX)), np.zeros((self.N, NU)), np.zeros((self.N + 1, NP))
        self._dt_col = np.r_[self.problem.dt_grid, 0.0]
        self._shift_cache: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.counters: collections.Counter[str] = collections.Counter()
        self.events: collections.deque[MpcEvent] = collections.deque(maxlen=256)
        self.reset()

    # --- state ------------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the warm start, the thrust and rate estimates, the velocity anchor and the last command."""
        self._x_guess: np.ndarray | None = None
        self._u_guess: np.ndarray | None = None
        self._last_now: float | None = None
        self._thrust_est = GRAVITY_M_S2
        self._rates_est = np.zeros(3)
        self._last_cmd_u = np.array([GRAVITY_M_S2, 0.0, 0.0, 0.0])
        self._anchor_vel: np.ndarray | None = None
        self._anchor_t = 0.0
        self._anchor_action: tuple[float, ...] | None = None

    @property
    def fallback_count(self) -> int:
        return sum(n for r, n in self.counters.items() if r in FALLBACK_REASONS)

    def _record(self, t_s: float, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        self.events.append(MpcEvent(float(t_s) if math.isfinite(t_s) else math.nan, reason, detail))
        n = self.counters[reason]
        if n == 1 or math.log10(n).is_integer() or (n < 100 and n % 10 == 0):
            log.warning("mpc: %s (%d so far) at t=%.3f s: %s", reason, n, t_s, detail)

    # --- the tick ---------------------------------------------------------------------------------------

    def solve(self, state: MpcState, action: PolicyAction, now_s: float) -> MpcResult:
        """One control tick; never raises (see the class contract)."""
        t_start = self._timer()
        try:
            return self._solve(state, action, float(now_s), t_start)
        except Exception as exc:  # the drone must get a command whatever happened
            self._x_guess = None
            self._record(now_s if isinstance(now_s, (int, float)) else math.nan, "error", repr(exc))
            try:
                cmd = geometric_command(state, action, self.airframe, self.config)
            except Exception:
                cmd = hover_command(self.airframe, 0.0)
            return MpcResult(self._finite_command(cmd), (self._timer() - t_start) * 1e3, True, "error")

    def _finite_command(self, cmd: RateThrustCommand) -> RateThrustCommand:
        rates = np.asarray(cmd.rates_frd_rad_s, dtype=float)
        lim = self.limits
        bound = np.array([lim.max_rate_rad_s, lim.max_rate_rad_s, lim.max_yaw_rate_rad_s])
        if rates.shape != (3,) or not np.all(np.isfinite(rates)) or not math.isfinite(cmd.thrust_norm):
            return hover_command(self.airframe, cmd.stamp_s if math.isfinite(cmd.stamp_s) else 0.0)
        return RateThrustCommand(np.clip(rates, -bound, bound), min(max(float(cmd.thrust_norm), 0.0), 1.0), cmd.stamp_s)

    def _fallback(self, state, action, now_s: float, t_start: float, reason: str, detail: str) -> MpcResult:
        self._record(now_s, reason, detail)
        cmd = self._finite_command(geometric_command(state, action, self.airframe, self.config, now_s))
        self._remember_command(cmd, now_s)
        return MpcResult(cmd, (self._timer() - t_start) * 1e3, True, reason)

    def _remember_command(self, cmd: RateThrustCommand, now_s: float) -> None:
        thrust_n = thrust_norm_to_newton(self.airframe, cmd.thrust_norm)
        rates_flu = rates_frd_to_flu(np.asarray(cmd.rates_frd_rad_s, dtype=float))
        self._last_cmd_u = np.array([thrust_n / self.limits.mass_kg, *rates_flu])
        self._last_now = now_s

    def _advance_time(self, now_s: float) -> float:
        """Seconds since the last tick (0 for the first tick or a clock that did not move forward)."""
        if self._last_now is None or not math.isfinite(now_s):
            return 0.0
        return min(max(now_s - self._last_now, 0.0), 1.0)

    def _solve(self, state: MpcState, action: PolicyAction, now_s: float, t_start: float) -> MpcResult:
        lim = self.limits
        if not math.isfinite(now_s):
            now_s = self._last_now if self._last_now is not None else 0.0
        elapsed = self._advance_time(now_s)
        # Our estimates of the thrust and body rates now: the last command through the model's lags (used
        # when the state does not carry a measurement).
        tau_t, tau_w = lim.motor_time_constant_s, self.config.rate_time_constant_s
        decay = math.exp(-elapsed / tau_t) if tau_t > 0.0 else 0.0
        self._thrust_est = self._last_cmd_u[0] + (self._thrust_est - self._last_cmd_u[0]) * decay
        decay = math.exp(-elapsed / tau_w) if tau_w > 0.0 else 0.0
        self._rates_est = self._last_cmd_u[1:4] + (self._rates_est - self._last_cmd_u[1:4]) * decay

        q = valid_quat(getattr(state, "q_enu_flu", None))
        vel = valid_vec3(getattr(state, "vel_enu_m_s", None))
        if q is None or vel is None:
            self._x_guess = None
            self._anchor_vel = None
            detail = f"q_enu_flu={getattr(state, 'q_enu_flu', None)!r} vel_enu_m_s={getattr(state, 'vel_enu_m_s', None)!r}"
            return self._fallback(state, action, now_s, t_start, "bad_state", detail)
        thrust_meas = getattr(state, "thrust_n", None)
        if thrust_meas is not None and isinstance(thrust_meas, (int, float)) and math.isfinite(thrust_meas):
            self._thrust_est = min(max(float(thrust_meas) / lim.mass_kg, 0.0), lim.thrust_max_m_s2)
        rates_meas = getattr(state, "rates_flu_rad_s", None)
        rates_meas = None if rates_meas is None else valid_vec3(rates_meas)
        if rates_meas is not None:
            self._rates_est = np.clip(rates_meas, -20.0, 20.0)

        reasons: list[tuple[str, str]] = []
        act = valid_action(action)
        if act is None:
            reasons.append(("bad_reference", f"action {action!r}; flying zero acceleration and yaw rate"))
            act = (np.zeros(3), 0.0)
        ref = shape_reference(act[0], act[1], q, vel, lim)
        if ref.clipped:
            reasons.append(("reference_clipped", f"accel_heading {act[0].tolist()} yaw_rate {act[1]:.3f} -> world "
                                                 f"{np.round(ref.accel_enu_m_s2, 3).tolist()} yaw_rate {ref.yaw_rate_rad_s:.3f}"))

        # Implied-velocity reference: integrate the reference from the velocity measured when it arrived.
        key = (*act[0].tolist(), act[1])
        if (self._anchor_vel is None or key != self._anchor_action
                or now_s - self._anchor_t >= self.config.reference_period_s or now_s < self._anchor_t):
            self._anchor_vel, self._anchor_t, self._anchor_action = vel.copy(), now_s, key
        t_since = now_s - self._anchor_t

        x_meas = np.empty(NX)
        x_meas[IX_V], x_meas[IX_Q], x_meas[IX_T], x_meas[IX_W] = vel, q, self._thrust_est, self._rates_est
        self._warm_start(x_meas, elapsed)
        p = self._p_in
        p[:, IP_AREF] = ref.accel_enu_m_s2
        p[:, IP_YR] = ref.yaw_rate_rad_s
        p[:, IP_VREF] = self._anchor_vel + np.outer(t_since + self._t_grid, ref.accel_enu_m_s2)
        p[:, IP_DT] = self._dt_col

        ok, detail = self._run_rti()
        if not ok:
            self._x_guess = None
            return self._fallback(state, action, now_s, t_start, "qp_failed", detail)
        x_new, u_new = self._solution()
        if not (np.all(np.isfinite(x_new)) and np.all(np.isfinite(u_new))):
            self._x_guess = None
            return self._fallback(state, action, now_s, t_start, "non_finite_solution", "RTI step returned NaN/inf")
        self._x_guess, self._u_guess = x_new.copy(), u_new.copy()
        solve_ms = (self._timer() - t_start) * 1e3
        if solve_ms > self.config.solve_deadline_ms:
            # The solution stays as next tick's warm start; this tick is flown by the fallback.
            return self._fallback(state, action, now_s, t_start, "deadline",
                                  f"solve took {solve_ms:.2f} ms > {self.config.solve_deadline_ms} ms")
        u0 = u_new[0]
        thrust = min(max(float(u0[0]), lim.thrust_min_m_s2), lim.thrust_max_m_s2)
        rates_flu = np.clip(u0[1:4], [-lim.max_rate_rad_s, -lim.max_rate_rad_s, -lim.max_yaw_rate_rad_s],
                            [lim.max_rate_rad_s, lim.max_rate_rad_s, lim.max_yaw_rate_rad_s])
        cmd = RateThrustCommand(rates_flu_to_frd(rates_flu), thrust_newton_to_norm(self.airframe, lim.mass_kg * thrust), now_s)
        self._last_cmd_u = np.array([thrust, *rates_flu])
        self._last_now = now_s
        reason = "ok"
        for r, d in reasons:
            self._record(now_s, r, d)
            reason = r if reason == "ok" or r == "bad_reference" else reason
        if reason == "ok":
            self.counters["ok"] += 1
        return MpcResult(cmd, (self._timer() - t_start) * 1e3, False, reason)

    def _shift_weights(self, elapsed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For the grid shifted by `elapsed`: node interpolation (index, fraction) and interval lookup index."""
        elapsed = round(elapsed, 6)  # ticks come at a fixed rate: one cache entry, whatever the float noise
        if self._shift_cache is None or self._shift_cache[0] != elapsed:
            t_new = np.minimum(self._t_grid + elapsed, self._t_grid[-1])
            idx = np.clip(np.searchsorted(self._t_grid, t_new, side="right") - 1, 0, self.N - 1)
            frac = (t_new - self._t_grid[idx]) / (self._t_grid[idx + 1] - self._t_grid[idx])
            self._shift_cache = (elapsed, idx, frac[:, None], idx[:-1])
        return self._shift_cache[1], self._shift_cache[2], self._shift_cache[3]

    def _warm_start(self, x_meas: np.ndarray, elapsed: float) -> None:
        """Previous solution shifted by the time since the last tick: states interpolated between nodes,
        inputs held over their intervals (the new grid starts `elapsed` later on the old one)."""
        xg, ug = self._x_in, self._u_in
        if self._x_guess is None:
            xg[:] = x_meas
            ug[:] = 0.0
            ug[:, 0] = x_meas[IX_T]
            ug[:, 1:4] = x_meas[IX_W]
        else:
            idx, frac, uidx = self._shift_weights(elapsed)
            xs, us = self._x_guess, self._u_guess
            xg[:] = xs[idx] + frac * (xs[idx + 1] - xs[idx])
            ug[:] = us[uidx]
            # q and -q are the same attitude: keep the measured one on the side the trajectory linearised at.
            if float(x_meas[IX_Q] @ xg[0, IX_Q]) < 0.0:
                x_meas = x_meas.copy()
                x_meas[IX_Q] = -x_meas[IX_Q]
            xg[0] = x_meas
            np.maximum(ug[:, 4], 0.0, out=ug[:, 4])

    def _run_rti(self) -> tuple[bool, str]:
        if self._compiled is not None:
            rc = self._compiled()
            return (rc == 0, "" if rc == 0 else f"HPIPM/QP returned failure (code {rc})")
        try:
            out = self._rti_fn(self._x_in.T, self._u_in.T, self._p_in.T)
        except RuntimeError as exc:
            return False, f"QP failed: {str(exc).strip().splitlines()[-1][:200]}"
        self._interp_out = (np.asarray(out[0]).T, np.asarray(out[1]).T)
        return True, ""

    def _solution(self) -> tuple[np.ndarray, np.ndarray]:
        if self._compiled is not None:
            out = self._compiled.outputs
            return out[0].reshape(self.N + 1, NX), out[1].reshape(self.N, NU)
        return self._interp_out

    # --- introspection for tests, logs and the bench ----------------------------------------------------

    @property
    def predicted_states(self) -> np.ndarray | None:
        """(N+1, NX) predicted [v(3), q(4), thrust] trajectory of the last successful solve."""
        return None if self._x_guess is None else self._x_guess.copy()

    @property
    def predicted_inputs(self) -> np.ndarray | None:
        """(N, NU) planned [thrust m/s^2, rates FLU (3), tilt slack] of the last successful solve."""
        return None if self._u_guess is None else self._u_guess.copy()

    @property
    def last_parameters(self) -> np.ndarray:
        """(N+1, NP) stage parameters of the last solve (the bench hands them to the IPOPT baseline)."""
        return self._p_in.copy()

    @property
    def last_initial_state(self) -> np.ndarray:
        """(NX,) the state the last solve started from (measured v, q and the thrust estimate)."""
        return self._x_in[0].copy()
