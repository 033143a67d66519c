"""A filterpy Kalman filter over autopilot telemetry: the state at an image's timestamp and at the command time.

Why: a depth frame is exposed 30-60 ms before the policy sees it, and the setpoint the MPC computes
acts a few ms after that; at 4 m/s^2 a 100 ms error is 0.4 m/s of velocity. The flight loop asks
`state_at(frame.stamp_s)` for the observation that goes with an image and `state_at(t_command)`
to compensate the latency of the command.

Model: position and velocity (constant velocity, `cv`) or position, velocity and acceleration
(constant acceleration, `ca`) per ENU axis, updated by LOCAL_POSITION_NED position + velocity.
Attitude is handled simply: the latest quaternion, carried to the requested time by
integrating the latest body rates. The filter keeps `history_s` of posteriors so a past time is
answered from the posterior just before it (causal: what the filter knew then, carried forward).

Time: the filter runs on the autopilot's own sample stamps (Telemetry.pos_boot_s / att_boot_s) when
they are known, so its dt agrees with the velocities the autopilot reports even when the autopilot's
clock runs at another rate than ours (PX4 SITL, the sim under load); a query on the flight clock is
moved onto that axis by the offset of the newest sample. Without boot stamps it runs on t_s.

An EKF reset on the autopilot (ODOMETRY.reset_counter changes, or a position innovation beyond
`reset_jump_m` that fails the chi-square gate) restarts the filter at the new measurement instead
of smoothing across the jump. `pop_reset_jump()` then says how far the position jumped (the new measurement
minus the old filter's prediction for its time): the autopilot's local frame moved by that much, so whatever
the flight holds in that frame (goal, geofence origin, hold points) must move with it (safety.Supervisor).
"""

from __future__ import annotations

import bisect
import math

import numpy as np
from filterpy.kalman import KalmanFilter

from mavrl_deploy import frames
from mavrl_deploy.config import EstimatorConfig
from mavrl_deploy.records import StateEstimate  # the estimator's output record; estimator.StateEstimate stays importable

# Chi-square gate for the 6-D (position + velocity) innovation, p = 1e-4.
GATE_CHI2_6DOF = 27.86
# An autopilot stamp that goes back by more than this is a reboot: the filter restarts.
BOOT_RESET_S = 1.0
# Initial acceleration uncertainty (CA model) when the filter starts or restarts.
INIT_ACCEL_STD_M_S2 = 3.0


class EstimatorNotReady(RuntimeError):
    """No position (or attitude) sample has reached the estimator yet."""


_NO_STD = np.full(3, np.nan)
_NO_STD.setflags(write=False)


def integrate_attitude(q_enu_flu: np.ndarray, rates_flu_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
    """Carry a body->world quaternion forward by constant body rates for dt_s (exact for constant
    rates: q(t+dt) = q (x) exp(w dt / 2), the body-frame rotation applied on the right)."""
    wx, wy, wz = np.asarray(rates_flu_rad_s, dtype=float).tolist()
    rate = math.sqrt(wx * wx + wy * wy + wz * wz)
    angle = rate * dt_s
    if abs(angle) < 1e-12:
        return np.asarray(q_enu_flu, dtype=float)
    s = math.sin(angle / 2.0) / rate
    dq = np.array([math.cos(angle / 2.0), s * wx, s * wy, s * wz])
    return frames.quat_normalize(frames.quat_multiply(q_enu_flu, dq))


class Estimator:
    """Kalman filter over `Telemetry` (or raw samples); one thread calls it."""

    def __init__(self, cfg: EstimatorConfig | None = None) -> None:
        self.cfg = cfg or EstimatorConfig()
        self._n = 3 if self.cfg.model == "ca" else 2         # states per axis
        dim = 3 * self._n
        self._kf = KalmanFilter(dim_x=dim, dim_z=6)
        # where dt enters F and Q (per axis blocks), so _f/_q fill preallocated patterns (called every tick)
        n, blocks = self._n, range(0, dim, self._n)
        self._eye = np.eye(dim)
        dt_at = [(b + i, b + i + 1) for b in blocks for i in range(n - 1)]
        self._f_dt = tuple(np.array(dt_at).T)
        self._f_half_dt2 = tuple(np.array([(b, b + 2) for b in blocks]).T) if n == 3 else None
        self._q_blocks = tuple(np.array([(b + i, b + j) for b in blocks for i in range(n) for j in range(n)]).T)
        h = np.zeros((6, dim))
        for axis in range(3):
            h[axis, axis * self._n] = 1.0                      # position
            h[3 + axis, axis * self._n + 1] = 1.0              # velocity
        self._h = h
        self._h_pos = h[:3]
        self._r = np.diag([self.cfg.pos_noise_m ** 2] * 3 + [self.cfg.vel_noise_m_s ** 2] * 3)
        self._t: float | None = None                          # filter time (last measurement, autopilot axis)
        self._offset = 0.0                                    # flight clock - filter axis, newest position sample
        self._att_offset = 0.0                                # the same for the attitude samples
        self._hist_t: list[float] = []
        self._hist_x: list[np.ndarray] = []
        self._hist_p: list[np.ndarray] = []
        self._att: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._reset_counter = -1
        self.updates = 0
        self.resets = 0                                     # restarts after an autopilot EKF reset or a jump
        self._pre_reset: tuple[float, np.ndarray] | None = None   # (axis time, state) of the filter a reset ended
        self._jump: np.ndarray | None = None                # position jump of the newest restart, until popped
        self.rejected_out_of_order = 0

    # -- model -------------------------------------------------------------------------------------

    def _f(self, dt: float) -> np.ndarray:
        """State transition, per axis [[1, dt], [0, 1]] (cv) or [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]] (ca)."""
        f = self._eye.copy()
        f[self._f_dt] = dt
        if self._n == 3:
            f[self._f_half_dt2] = 0.5 * dt * dt
        return f

    def _q(self, dt: float) -> np.ndarray:
        """Process noise: the piecewise white-noise model, per axis var * g g^T with g = [dt^2/2, dt] (cv,
        white acceleration) or [dt^2/2, dt, 1] (ca, white jerk); the same matrix as filterpy's
        Q_discrete_white_noise (a test pins that), built without scipy's block_diag (~0.3 ms)."""
        dt = abs(dt)
        n = self._n
        if n == 2:
            g, var = np.array([0.5 * dt * dt, dt]), self.cfg.accel_noise_m_s2 ** 2
        else:
            g, var = np.array([0.5 * dt * dt, dt, 1.0]), self.cfg.jerk_noise_m_s3 ** 2
        q = np.zeros((3 * n, 3 * n))
        q[self._q_blocks] = np.tile((var * np.outer(g, g)).ravel(), 3)
        return q

    # -- input -------------------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        """True once both a position and an attitude sample have arrived."""
        return self._t is not None and bool(self._att)

    def reset(self) -> None:
        self._t = None
        self._hist_t.clear()
        self._hist_x.clear()
        self._hist_p.clear()
        self._att.clear()

    def update(self, tm) -> bool:
        """Feed one `Telemetry` snapshot; uses only samples newer than those already
        used. Returns True when it changed the estimate."""
        changed = False
        counter = int(getattr(tm, "reset_counter", -1))
        if counter != self._reset_counter:
            if self._reset_counter != -1 and self._t is not None:
                self._restart()
            self._reset_counter = counter
        pos_boot = getattr(tm, "pos_boot_s", math.nan)
        att_boot = getattr(tm, "att_boot_s", math.nan)
        pos_axis = pos_boot if math.isfinite(pos_boot) else tm.pos_t_s
        att_axis = att_boot if math.isfinite(att_boot) else tm.att_t_s
        if tm.pos_valid and (self._t is None or pos_axis != self._t):
            changed |= self.update_position(tm.pos_t_s, tm.pos_enu_m, tm.vel_enu_m_s, boot_s=pos_boot)
        if tm.att_valid and (not self._att or att_axis != self._att[-1][0]):
            changed |= self.update_attitude(tm.att_t_s, tm.q_enu_flu, tm.rates_flu_rad_s, boot_s=att_boot)
        return changed

    def update_position(self, t_s: float, pos_enu_m, vel_enu_m_s=None, boot_s: float | None = None) -> bool:
        """One position (+ velocity, if given and finite) measurement at t_s (flight clock), stamped
        boot_s by the autopilot if known."""
        pos = np.asarray(pos_enu_m, dtype=float)
        vel = None if vel_enu_m_s is None else np.asarray(vel_enu_m_s, dtype=float)
        if not np.all(np.isfinite(pos)) or not math.isfinite(t_s):
            return False
        if vel is not None and not np.all(np.isfinite(vel)):
            vel = None
        axis = boot_s if boot_s is not None and math.isfinite(boot_s) else t_s
        if self._t is not None and axis - self._t < -BOOT_RESET_S:
            self._restart()                      # the autopilot rebooted: its clock started again
        if self._t is None:
            self._offset = t_s - axis
            if self._pre_reset is not None:
                t_old, x_old = self._pre_reset
                self._pre_reset = None
                if 0.0 <= axis - t_old < BOOT_RESET_S:      # not after a reboot (its clock started again)
                    self._add_jump(pos - (self._f(axis - t_old) @ x_old)[0::self._n])
            self._start(axis, pos, vel)
            return True
        dt = axis - self._t
        if dt <= 0.0:
            self.rejected_out_of_order += 1
            return False
        self._offset = t_s - axis
        t_s = axis
        kf = self._kf
        kf.predict(F=self._f(dt), Q=self._q(dt))
        if vel is not None:
            z, h, r = np.concatenate([pos, vel]), self._h, self._r
        else:
            z, h, r = pos, self._h_pos, self._r[:3, :3]
        y = z - h @ kf.x
        s = h @ kf.P @ h.T + r
        d2 = float(y @ np.linalg.solve(s, y))
        if d2 > GATE_CHI2_6DOF and np.linalg.norm(y[:3]) > self.cfg.reset_jump_m:
            self._add_jump(y[:3])
            self._restart_at(t_s, pos, vel)
            return True
        kf.update(z, R=r, H=h)
        self._t = t_s
        self._record(t_s)
        self.updates += 1
        return True

    def update_attitude(self, t_s: float, q_enu_flu, rates_flu_rad_s, boot_s: float | None = None) -> bool:
        """One attitude sample at t_s (flight clock), stamped boot_s by the autopilot if known."""
        q = np.asarray(q_enu_flu, dtype=float)
        w = np.asarray(rates_flu_rad_s, dtype=float)
        if not (math.isfinite(t_s) and np.all(np.isfinite(q)) and np.all(np.isfinite(w))) or np.linalg.norm(q) < 1e-9:
            return False
        axis = boot_s if boot_s is not None and math.isfinite(boot_s) else t_s
        if self._att and axis - self._att[-1][0] < -BOOT_RESET_S:
            self._att.clear()
        if self._att and axis <= self._att[-1][0]:
            self.rejected_out_of_order += 1
            return False
        self._att_offset = t_s - axis
        self._att.append((axis, frames.quat_normalize(q), w.copy()))
        while len(self._att) > 2 and self._att[1][0] < axis - self.cfg.history_s:
            self._att.pop(0)
        return True

    def _start(self, t_s: float, pos: np.ndarray, vel: np.ndarray | None) -> None:
        x = np.zeros(3 * self._n)
        p = np.zeros(3 * self._n)
        for axis in range(3):
            x[axis * self._n] = pos[axis]
            p[axis * self._n] = self.cfg.pos_noise_m ** 2
            if vel is not None:
                x[axis * self._n + 1] = vel[axis]
                p[axis * self._n + 1] = self.cfg.vel_noise_m_s ** 2
            else:
                p[axis * self._n + 1] = 4.0     # unknown velocity: 2 m/s std
            if self._n == 3:
                p[axis * self._n + 2] = INIT_ACCEL_STD_M_S2 ** 2
        self._kf.x = x
        self._kf.P = np.diag(p)
        self._t = t_s
        self._hist_t.clear()
        self._hist_x.clear()
        self._hist_p.clear()
        self._record(t_s)
        self.updates += 1

    def _restart_at(self, t_s: float, pos: np.ndarray, vel: np.ndarray | None) -> None:
        self.resets += 1
        self._start(t_s, pos, vel)

    def _restart(self) -> None:
        """The autopilot reset its estimator: forget the old frame; the next sample starts afresh."""
        self.resets += 1
        if self._t is not None:
            self._pre_reset = (self._t, self._kf.x.copy())
        self._t = None
        self._hist_t.clear()
        self._hist_x.clear()
        self._hist_p.clear()

    def _record(self, t_s: float) -> None:
        self._hist_t.append(t_s)
        self._hist_x.append(self._kf.x.copy())
        self._hist_p.append(self._kf.P.copy())
        cut = bisect.bisect_left(self._hist_t, t_s - self.cfg.history_s)
        if cut > 1:     # keep one entry older than the window so its start is still answerable
            del self._hist_t[:cut - 1], self._hist_x[:cut - 1], self._hist_p[:cut - 1]

    def _add_jump(self, jump) -> None:
        """Jumps add up until popped (a gated jump and the reset counter can both fire for one EKF reset)."""
        j = np.array(jump, dtype=float)
        self._jump = j if self._jump is None else self._jump + j

    def pop_reset_jump(self) -> np.ndarray | None:
        """The ENU position jump (m) of the newest restart (EKF reset counter or gated jump) since the last
        call, or None: the new measurement minus what the old filter predicted for that time."""
        jump, self._jump = self._jump, None
        return jump

    # -- output ------------------------------------------------------------------------------------

    def state_at(self, t_s: float, covariance: bool = True) -> StateEstimate:
        """The state at t_s: from the posterior just before t_s carried forward by the model (or the
        newest one predicted ahead: latency compensation). Further than max_predict_s from any data
        is clamped to max_predict_s and flagged. Raises EstimatorNotReady before the first samples.
        covariance=False skips carrying the covariance (pos_std_m, vel_std_m_s are NaN): the flight loop's
        every-tick call for the MPC uses only the state."""
        if not self.ready:
            raise EstimatorNotReady("the estimator has no telemetry yet (position and attitude); wait for "
                                    "LOCAL_POSITION_NED and ATTITUDE[_QUATERNION]")
        limit = self.cfg.max_predict_s
        t_axis = t_s - self._offset
        i = bisect.bisect_right(self._hist_t, t_axis) - 1
        i = max(i, 0)
        t_e = self._hist_t[i]
        dt = t_axis - t_e
        clamped = abs(dt) > limit
        dt = min(max(dt, -limit), limit)
        f = self._f(dt)
        x = f @ self._hist_x[i]
        n = self._n
        pos = x[0::n]
        vel = x[1::n]
        acc = x[2::n] if n == 3 else np.zeros(3)
        if covariance:
            var = np.maximum(np.diag(f @ self._hist_p[i] @ f.T + self._q(dt)), 0.0)
            pos_std, vel_std = np.sqrt(var[0::n]), np.sqrt(var[1::n])
        else:
            pos_std = vel_std = _NO_STD

        t_att = t_s - self._att_offset
        times = [a[0] for a in self._att]
        j = max(bisect.bisect_right(times, t_att) - 1, 0)
        t_a, q, w = self._att[j]
        dta = t_att - t_a
        clamped = clamped or abs(dta) > limit
        dta = min(max(dta, -limit), limit)
        return StateEstimate(
            t_s=t_s, pos_enu_m=pos, vel_enu_m_s=vel, accel_enu_m_s2=acc,
            q_enu_flu=integrate_attitude(q, w, dta), rates_flu_rad_s=w.copy(),
            pos_std_m=pos_std, vel_std_m_s=vel_std,
            pos_age_s=t_axis - self._hist_t[-1], att_age_s=t_att - self._att[-1][0], clamped=clamped)

    @property
    def last_measurement_t_s(self) -> float | None:
        """Flight-clock time of the newest position measurement used (None before the first)."""
        return None if self._t is None else self._t + self._offset
