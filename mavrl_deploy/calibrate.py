"""Calibration math and checks behind `mavrl calibrate`: the [camera] section from a device, the hover-thrust fit
from a flight log, and the physical sanity check of a calibration file (pure functions; I/O only where named).

Hover thrust (`fit_hover_thrust`). Along the body z axis the collective thrust T(u) of a quadrotor gives
    m (a_up + g) = T(u) cos(tilt) - m d_z v_up        (world-vertical component; d_z the linear body-z drag)
so with y = (a_up + g) / (g cos(tilt)) = T(u) / (m g) - d_z v_up / (g cos(tilt)) and PX4's thrust curve shape
T(u) / (m g) = a u + b u^2 (THR_MDL_FAC; through the origin), least squares over the airborne samples gives a,
b and d_z; the hover thrust is the u where a u + b u^2 = 1 (PX4 MPC_THR_HOVER) and a + b is the thrust-to-weight
at u = 1 (an extrapolation unless the flight reached high thrust). The quadratic term is kept only where the data
supports it: the commanded thrust must span at least `QUAD_MIN_SPAN` and b must be significant (|b| > 3 standard
errors) with a curve that rises on [0, 1]; otherwise the fit is linear (b = 0).

Inputs from an MCAP flight log (flightlog/): /setpoint thrust_norm (what was sent) held between setpoints and
passed through the motor lag (first order, airframe.motor_time_constant_s), and /telemetry velocity (world ENU)
and attitude; a_up is the central difference of the vertical velocity over its measurement times (pos_t_s).
Only airborne samples count (telemetry landed_state IN_AIR where the autopilot reports it, else higher than
0.3 m above the lowest point of the log).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.config import CameraConfig, ConfigError, DroneConfig
from mavrl_deploy.records import CameraIntrinsics

GRAVITY_M_S2 = 9.80665
QUAD_MIN_SPAN = 0.1          # thrust span (5th..95th percentile) needed before a curvature is believed
MIN_SAMPLES = 50
# The fit reads only attitude-controlled flight: telemetry inside a run of sent rate/attitude setpoints with
# thrust above FIT_MIN_THRUST (pre-arm and idle setpoints carry 0), no gap longer than SEGMENT_GAP_S, from
# SETTLE_S after the run began (the autopilot's position control, take-off or brake, hands over a moving vehicle).
FIT_MIN_THRUST = 0.05
SEGMENT_GAP_S = 0.25
SETTLE_S = 0.5
# The policy's action scale (paper §III): ax, ay, az (m/s^2), yaw rate (rad/s).
ACT_MAX = (4.0, 4.0, 1.0, 0.6)
TRAIN_HFOV_DEG = 70.0


class CalibrationError(ValueError):
    """A log or file that cannot give a calibration (names the file and what was missing)."""


# --- findings ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Finding:
    """One problem: level "error" (exit 1) or "warning", the key it concerns and a sentence on what to do."""

    level: str
    key: str
    message: str

    def __str__(self) -> str:
        return f"{self.level}: {self.key}: {self.message}"


def _err(key: str, msg: str) -> Finding:
    return Finding("error", key, msg)


def _warn(key: str, msg: str) -> Finding:
    return Finding("warning", key, msg)


# --- [camera] from the device --------------------------------------------------------------------


def camera_values(intr: CameraIntrinsics, fps_hz: int, serial: str) -> dict:
    """The [camera] keys a device determines (intrinsics, mode, serial), rounded as written to the file."""
    return {"serial": serial, "width_px": int(intr.width_px), "height_px": int(intr.height_px),
            "fx_px": round(float(intr.fx_px), 4), "fy_px": round(float(intr.fy_px), 4),
            "cx_px": round(float(intr.cx_px), 4), "cy_px": round(float(intr.cy_px), 4), "fps_hz": int(fps_hz)}


def compare_camera(cam: CameraConfig, values: dict, tol_px: float = 0.5) -> list[Finding]:
    """Where the file's [camera] differs from what the device reports (intrinsics beyond tol_px are errors)."""
    out = []
    for key, dev in values.items():
        have = getattr(cam, key)
        if key == "serial":
            if have and have != dev:
                out.append(_err("camera.serial", f"file says {have!r}, the device is {dev!r}"))
        elif isinstance(dev, int):
            if have != dev:
                out.append(_err(f"camera.{key}", f"file says {have}, the device streams {dev}"))
        elif abs(float(have) - dev) > tol_px:
            out.append(_err(f"camera.{key}", f"file says {have}, the device reports {dev} (differs by "
                                             f"{abs(float(have) - dev):.2f} px > {tol_px} px)"))
    return out


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def update_toml_section(text: str, table: str, values: dict) -> str:
    """TOML text with the keys in `values` set in [table] (comments and other tables kept; missing keys appended
    to the table; a missing table is added at the end)."""
    lines = text.splitlines(keepends=False)
    head = re.compile(r"^\s*\[" + re.escape(table) + r"\]\s*(#.*)?$")
    start = next((i for i, ln in enumerate(lines) if head.match(ln)), None)
    if start is None:
        body = ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        return "\n".join(lines + body) + "\n"
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"^\s*\[", lines[i])), len(lines))
    todo = dict(values)
    for i in range(start + 1, end):
        m = re.match(r"^(\s*)([A-Za-z0-9_]+)(\s*=\s*)([^#]*?)(\s*#.*)?$", lines[i])
        if m and m.group(2) in todo:
            lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{_toml_value(todo.pop(m.group(2)))}{m.group(5) or ''}"
    insert_at = end
    while insert_at > start + 1 and not lines[insert_at - 1].strip():
        insert_at -= 1
    lines[insert_at:insert_at] = [f"{k} = {_toml_value(v)}" for k, v in todo.items()]
    return "\n".join(lines) + "\n"


# --- hover thrust --------------------------------------------------------------------------------


@dataclass(frozen=True)
class HoverSamples:
    """Airborne samples at telemetry times: lagged thrust command, vertical acceleration and velocity, tilt."""

    t_s: np.ndarray
    thrust_norm: np.ndarray
    accel_up_m_s2: np.ndarray
    vel_up_m_s: np.ndarray
    cos_tilt: np.ndarray

    @property
    def seconds(self) -> float:
        """Flight time the samples cover (gaps over 0.1 s, where samples were left out, do not count)."""
        dt = np.diff(np.asarray(self.t_s, dtype=float))
        return float(np.sum(dt[(dt > 0.0) & (dt <= 0.1)]))


@dataclass(frozen=True)
class HoverFit:
    """T(u)/(m g) = a u + b u^2; hover where it is 1."""

    hover_thrust: float
    model: str                   # "linear" (b = 0) or "quadratic"
    a: float
    b: float
    drag_z_per_s: float          # the fitted linear vertical drag (nuisance term)
    thrust_to_weight: float      # a + b: T(1) / (m g), extrapolated beyond the flown thrust range
    thrust_curve_quadratic: float  # PX4 THR_MDL_FAC k = b / (a + b)
    residual_rms_m_s2: float     # RMS of the acceleration residual
    n_samples: int
    thrust_range: tuple[float, float]   # 5th and 95th percentile of the flown thrust
    b_tstat: float               # b / its standard error in the quadratic fit
    seconds_used: float = math.nan   # attitude-controlled airborne flight the samples cover

    def describe(self) -> str:
        return (f"hover_thrust={self.hover_thrust:.4f} model={self.model} a={self.a:.4f} b={self.b:.4f} "
                f"thrust_to_weight={self.thrust_to_weight:.3f} thrust_curve_quadratic={self.thrust_curve_quadratic:.3f} "
                f"drag_z_per_s={self.drag_z_per_s:.3f} residual_rms_m_s2={self.residual_rms_m_s2:.4f} "
                f"n={self.n_samples} seconds_used={self.seconds_used:.1f} "
                f"thrust_range={self.thrust_range[0]:.3f}..{self.thrust_range[1]:.3f}")


def attitude_controlled(t_query_s: np.ndarray, t_sp_s: np.ndarray, mpc_kind: np.ndarray, thrust_norm: np.ndarray,
                        settle_s: float = SETTLE_S, gap_s: float = SEGMENT_GAP_S) -> np.ndarray:
    """Which query times lie in attitude-controlled flight: inside a run of consecutive sent setpoints that are all
    rate/attitude commands (`mpc_kind`) with thrust above FIT_MIN_THRUST and no gap over gap_s, at least settle_s
    after the run began and no later than its last setpoint. Any other setpoint (a position setpoint of the take-off
    or a brake, a zero-thrust pre-arm one) ends a run."""
    order = np.argsort(t_sp_s, kind="stable")
    t = np.asarray(t_sp_s, dtype=float)[order]
    good = np.asarray(mpc_kind, dtype=bool)[order] & (np.asarray(thrust_norm, dtype=float)[order] > FIT_MIN_THRUST)
    tq = np.asarray(t_query_s, dtype=float)
    out = np.zeros(len(tq), dtype=bool)
    i, n = 0, len(t)
    while i < n:
        if not good[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and good[j + 1] and t[j + 1] - t[j] <= gap_s:
            j += 1
        out |= (tq >= t[i] + settle_s) & (tq <= t[j])
        i = j + 1
    return out


def lagged_command(t_cmd_s: np.ndarray, u_cmd: np.ndarray, t_query_s: np.ndarray, tau_s: float) -> np.ndarray:
    """Zero-order-hold command passed through a first-order lag (exact per hold interval), read at t_query_s."""
    order = np.argsort(t_cmd_s, kind="stable")
    tc, uc = np.asarray(t_cmd_s, float)[order], np.asarray(u_cmd, float)[order]
    tq = np.asarray(t_query_s, float)
    if tau_s <= 0.0:
        idx = np.clip(np.searchsorted(tc, tq, side="right") - 1, 0, len(tc) - 1)
        return uc[idx]
    state = np.empty(len(tc))   # the lagged value at each command time, before that command applies
    x = uc[0]
    state[0] = x
    for i in range(1, len(tc)):
        x = uc[i - 1] + (x - uc[i - 1]) * math.exp(-(tc[i] - tc[i - 1]) / tau_s)
        state[i] = x
    idx = np.clip(np.searchsorted(tc, tq, side="right") - 1, 0, len(tc) - 1)
    dt = np.maximum(tq - tc[idx], 0.0)
    return uc[idx] + (state[idx] - uc[idx]) * np.exp(-dt / tau_s)


def hover_samples_from_log(path: str | Path, motor_time_constant_s: float = 0.03) -> HoverSamples:
    """Read /setpoint and /telemetry from an MCAP flight log into airborne `HoverSamples`."""
    from mavrl_deploy.flightlog.format import MPC_SETPOINT_KINDS
    from mavrl_deploy.flightlog.reader import FlightLogReader

    t_cmd, u_cmd, tm = [], [], []
    t_any, mpc_any, u_any = [], [], []     # every sent setpoint, for the attitude-controlled runs
    with FlightLogReader(path) as reader:
        for m in reader.messages(["/setpoint", "/telemetry"]):
            p = m.payload
            if m.topic == "/setpoint":
                if not p.get("sent", True):
                    continue
                t_sp = float(p["t_s"] if p.get("t_s") is not None else m.publish_time_s)
                is_mpc = p.get("kind") in MPC_SETPOINT_KINDS and p.get("thrust_norm") is not None
                t_any.append(t_sp)
                mpc_any.append(is_mpc)
                u_any.append(float(p["thrust_norm"]) if is_mpc else 0.0)
                if is_mpc:
                    t_cmd.append(t_sp)
                    u_cmd.append(float(p["thrust_norm"]))
            else:
                try:
                    # Velocity is measured at pos_t_s (LOCAL_POSITION_NED); t_s also moves with attitude messages.
                    t_vel = p.get("pos_t_s") if p.get("pos_t_s") is not None else p["t_s"]
                    tm.append((float(t_vel), float(p["vel_enu_m_s"][2]), float(p["pos_enu_m"][2]),
                               [float(x) for x in p["q_enu_flu"]], str(p.get("landed_state", ""))))
                except (KeyError, TypeError, ValueError, IndexError):
                    continue
    if len(t_cmd) < 2:
        raise CalibrationError(f"{path}: {len(t_cmd)} rate/thrust setpoints on /setpoint; expected a flight flown with "
                               "body-rate + thrust commands (PX4 offboard, or ArduPilot with GUID_OPTIONS bit 3)")
    if len(tm) < MIN_SAMPLES:
        raise CalibrationError(f"{path}: {len(tm)} /telemetry samples; expected at least {MIN_SAMPLES}")
    tm.sort(key=lambda r: r[0])
    t = np.array([r[0] for r in tm])
    vz = np.array([r[1] for r in tm])
    z = np.array([r[2] for r in tm])
    q = np.array([r[3] for r in tm])
    landed = np.array([r[4] for r in tm])
    keep_t = np.concatenate([[True], np.diff(t) > 1e-6])   # one sample per position measurement
    t, vz, z, q, landed = t[keep_t], vz[keep_t], z[keep_t], q[keep_t], landed[keep_t]
    # Central differences: a_i = (v_{i+1} - v_{i-1}) / (t_{i+1} - t_{i-1}).
    acc = np.full(len(t), np.nan)
    acc[1:-1] = (vz[2:] - vz[:-2]) / (t[2:] - t[:-2])
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, _ = qn.T
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)   # R[2, 2]: body z axis on world up
    if np.any(landed == "IN_AIR"):
        airborne = landed == "IN_AIR"
    else:
        airborne = z > np.nanmin(z) + 0.3
    in_cmd = attitude_controlled(t, np.array(t_any), np.array(mpc_any), np.array(u_any),
                                 settle_s=max(SETTLE_S, 5.0 * motor_time_constant_s))
    ok = airborne & in_cmd & np.isfinite(acc) & np.isfinite(vz) & (cos_tilt > math.cos(math.radians(60.0)))
    if ok.sum() < MIN_SAMPLES:
        raise CalibrationError(f"{path}: {int(ok.sum())} airborne samples in attitude-controlled flight (rate or "
                               f"attitude setpoints with thrust, settled {SETTLE_S} s); expected at least "
                               f"{MIN_SAMPLES} (a hover of a few seconds)")
    u = lagged_command(np.array(t_cmd), np.array(u_cmd), t[ok], motor_time_constant_s)
    return HoverSamples(t[ok], u, acc[ok], vz[ok], cos_tilt[ok])


def _lstsq(cols: list[np.ndarray], y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    A = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - A @ coef
    dof = max(len(y) - len(cols), 1)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.pinv(A.T @ A)
    return coef, np.sqrt(np.maximum(np.diag(cov), 0.0)), float(np.sqrt(np.mean(r * r)))


def fit_hover_thrust(s: HoverSamples) -> HoverFit:
    """Least-squares thrust curve and hover thrust from airborne samples (see the module docstring)."""
    n = len(s.t_s)
    if n < MIN_SAMPLES:
        raise CalibrationError(f"hover-thrust fit: {n} samples; expected at least {MIN_SAMPLES}")
    u = s.thrust_norm
    y = (s.accel_up_m_s2 + GRAVITY_M_S2) / (GRAVITY_M_S2 * s.cos_tilt)
    v = s.vel_up_m_s / (GRAVITY_M_S2 * s.cos_tilt)
    lo, hi = (float(x) for x in np.percentile(u, [5.0, 95.0]))
    if hi - lo < 1e-4:
        raise CalibrationError(f"hover-thrust fit: the thrust command hardly varies ({lo:.4f}..{hi:.4f}); the fit "
                               "needs climbs and descents around hover (vary altitude during the flight)")
    (qa, qb, qc), qse, q_rms = _lstsq([u, u * u, v], y)
    tstat = float(qb / qse[1]) if qse[1] > 0 else math.inf
    monotonic = qa >= 0.0 and qa + 2.0 * qb >= 0.0
    use_quad = (hi - lo) >= QUAD_MIN_SPAN and abs(tstat) > 3.0 and monotonic
    if use_quad:
        a, b, c, rms = qa, qb, qc, q_rms
        hover = (-a + math.sqrt(a * a + 4.0 * b)) / (2.0 * b) if abs(b) > 1e-12 else 1.0 / a
        model = "quadratic"
    else:
        (a, c), _, rms = _lstsq([u, v], y)
        b = 0.0
        if a <= 0.0:
            raise CalibrationError(f"hover-thrust fit: thrust does not raise acceleration (slope {a:.3f}); check that "
                                   "the log's /setpoint thrust is what the autopilot applied")
        hover = 1.0 / a
        model = "linear"
    ttw = a + b
    return HoverFit(float(hover), model, float(a), float(b), float(-c), float(ttw),
                    float(b / ttw) if ttw > 0 else math.nan, rms * GRAVITY_M_S2, n, (lo, hi), tstat, s.seconds)


def plot_hover_fit(s: HoverSamples, fit: HoverFit, path: str | Path) -> Path:
    """Scatter of thrust/weight vs command with the fitted curve and the hover point (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = (s.accel_up_m_s2 + GRAVITY_M_S2) / (GRAVITY_M_S2 * s.cos_tilt) \
        + fit.drag_z_per_s * s.vel_up_m_s / (GRAVITY_M_S2 * s.cos_tilt)
    uu = np.linspace(min(s.thrust_norm.min(), fit.hover_thrust) * 0.95, max(s.thrust_norm.max(), fit.hover_thrust) * 1.05, 200)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(s.thrust_norm, y, ".", ms=2, alpha=0.4, label=f"samples (n={fit.n_samples})")
    ax.plot(uu, fit.a * uu + fit.b * uu * uu, "-", lw=2, label=f"{fit.model} fit, rms {fit.residual_rms_m_s2:.3f} m/s²")
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.axvline(fit.hover_thrust, color="C3", lw=1, label=f"hover thrust {fit.hover_thrust:.3f}")
    ax.set_xlabel("normalised thrust command (lagged)")
    ax.set_ylabel("thrust / weight (drag removed)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# A fitted vertical drag below this (1/s) is not noise around zero but a fit that explains the data wrongly.
MIN_FIT_DRAG_PER_S = -0.05


def fit_problems(fit: HoverFit) -> list[str]:
    """Why a fit cannot describe a drone that flies (empty if it can): hover outside (0, 1), thrust-to-weight
    below 1, drag pushing along the velocity, or [airframe] values the schema itself rejects."""
    from mavrl_deploy.config import AirframeConfig, from_dict

    problems = []
    if not 0.0 < fit.hover_thrust < 1.0:
        problems.append(f"hover_thrust = {fit.hover_thrust:.4f} is outside (0, 1): no command in the log's range "
                        "hovers (is /setpoint thrust what the autopilot applied, normalised 0..1?)")
    if fit.model == "quadratic" and not fit.thrust_to_weight >= 1.0:
        problems.append(f"thrust_to_weight = {fit.thrust_to_weight:.3f} is below 1: this drone could not hover at "
                        "full thrust, yet it flew")
    if not fit.drag_z_per_s >= MIN_FIT_DRAG_PER_S:
        problems.append(f"drag_z_per_s = {fit.drag_z_per_s:.3f} is negative: drag would push the drone along its "
                        "velocity (the log's velocity and thrust disagree)")
    if not problems:
        try:
            from_dict(AirframeConfig, airframe_values(fit), where="the fitted [airframe]")
        except ConfigError as exc:
            problems.append(str(exc))
    return problems


# A fitted curve factor k this close outside [0, 1] is the fit's noise around a linear (0) or pure-square (1) curve.
THRUST_CURVE_TOLERANCE = 0.05


def airframe_values(fit: HoverFit) -> dict:
    """The [airframe] keys the fit determines (thrust_to_weight only from a quadratic fit); k within
    THRUST_CURVE_TOLERANCE of [0, 1] is reported at the bound, further out it is left for fit_problems to refuse."""
    vals = {"hover_thrust": round(fit.hover_thrust, 4)}
    if fit.model == "quadratic":
        k = fit.thrust_curve_quadratic
        if -THRUST_CURVE_TOLERANCE <= k < 0.0 or 1.0 < k <= 1.0 + THRUST_CURVE_TOLERANCE:
            k = min(max(k, 0.0), 1.0)
        vals["thrust_to_weight"] = round(fit.thrust_to_weight, 3)
        vals["thrust_curve_quadratic"] = round(k, 4)
    return vals


# --- physical sanity -----------------------------------------------------------------------------


def check_config(cfg: DroneConfig, train_hfov_deg: float = TRAIN_HFOV_DEG, valid_vfov_deg: float = 58.0) -> list[Finding]:
    """Physical sanity of a schema-valid calibration: thrust model, tilt/rate limits vs what the policy asks,
    camera field of view vs the network's, safety and MPC numbers that contradict each other."""
    from mavrl_deploy.thrust_curve import thrust_curve_coeffs

    out: list[Finding] = []
    af, cam = cfg.airframe, cfg.camera
    try:
        a, b = thrust_curve_coeffs(af)
        k = b / (a + b)
        if abs(k - af.thrust_curve_quadratic) > 0.05:
            out.append(_warn("airframe.thrust_curve_quadratic",
                             f"{af.thrust_curve_quadratic} disagrees with hover_thrust = {af.hover_thrust} and "
                             f"thrust_to_weight = {af.thrust_to_weight}, which imply {k:.3f}; the MPC and sim use the "
                             "implied curve: set it, or re-measure with `mavrl calibrate hover-thrust`"))
    except ValueError as exc:
        out.append(_err("airframe.hover_thrust", str(exc).removeprefix("airframe: ")))
    tilt = math.radians(af.max_tilt_deg)
    if af.thrust_to_weight * math.cos(tilt) < 1.0:
        out.append(_err("airframe.thrust_to_weight",
                        f"{af.thrust_to_weight} cannot hold altitude at max_tilt_deg = {af.max_tilt_deg} "
                        f"(needs >= 1/cos(tilt) = {1 / math.cos(tilt):.2f}); lower the tilt limit"))
    need_tilt = math.degrees(math.atan2(math.hypot(ACT_MAX[0], ACT_MAX[1]), GRAVITY_M_S2 - ACT_MAX[2]))
    if af.max_tilt_deg - cfg.mpc.tilt_margin_deg < math.degrees(math.atan2(ACT_MAX[0], GRAVITY_M_S2)):
        out.append(_err("airframe.max_tilt_deg",
                        f"{af.max_tilt_deg} minus the MPC margin {cfg.mpc.tilt_margin_deg} is below the "
                        f"{math.degrees(math.atan2(ACT_MAX[0], GRAVITY_M_S2)):.1f} deg the policy's 4 m/s^2 needs"))
    elif af.max_tilt_deg - cfg.mpc.tilt_margin_deg < need_tilt:
        out.append(_warn("airframe.max_tilt_deg",
                         f"{af.max_tilt_deg} (minus margin {cfg.mpc.tilt_margin_deg}) clips the policy's diagonal "
                         f"4+4 m/s^2 while descending, which needs {need_tilt:.1f} deg"))
    peak_n = math.hypot(math.hypot(ACT_MAX[0], ACT_MAX[1]), GRAVITY_M_S2 + ACT_MAX[2]) / GRAVITY_M_S2
    if af.thrust_to_weight < 1.2 * peak_n:
        out.append(_warn("airframe.thrust_to_weight",
                         f"{af.thrust_to_weight} leaves under 20% headroom over the {peak_n:.2f} x weight the "
                         "policy's largest action asks for"))
    if af.max_yaw_rate_rad_s < ACT_MAX[3]:
        out.append(_err("airframe.max_yaw_rate_rad_s",
                        f"{af.max_yaw_rate_rad_s} is below the policy's yaw-rate range {ACT_MAX[3]} rad/s"))
    if af.max_rate_rad_s < 1.0:
        out.append(_warn("airframe.max_rate_rad_s",
                         f"{af.max_rate_rad_s} rad/s makes tilting to brake slow (> 0.5 s to 30 deg)"))
    from mavrl_deploy.airframe_limits import deliverable_rate_rad_s, hover_angular_accel_rad_s2

    tau_w = cfg.mpc.rate_time_constant_s
    try:
        rate_ok = tau_w <= 0.0 or af.max_rate_rad_s <= deliverable_rate_rad_s(af, tau_w)
    except ValueError:  # no monotonic thrust curve: reported above
        rate_ok = True
    if not rate_ok:
        out.append(_err("airframe.max_rate_rad_s",
                        f"{af.max_rate_rad_s} rad/s is more than the airframe can deliver: its motors give "
                        f"{hover_angular_accel_rad_s2(af):.0f} rad/s^2 at hover (thrust, arm_length_m, inertia_kg_m2 or "
                        f"max_angular_accel_rad_s2), and swinging the rate from +limit to -limit within the rate loop's "
                        f"{tau_w} s (mpc.rate_time_constant_s) needs {2.0 * af.max_rate_rad_s / tau_w:.0f}: the motors "
                        f"saturate and the vehicle sinks; set it to at most {deliverable_rate_rad_s(af, tau_w):.2f}"))
    if cfg.mpc.min_thrust_norm >= af.hover_thrust:
        out.append(_err("mpc.min_thrust_norm", f"{cfg.mpc.min_thrust_norm} is not below hover_thrust = "
                                               f"{af.hover_thrust}: the drone could not descend"))
    # Camera: the network sees a 70 deg square view cropped from the intrinsics (depth.py).
    k = CameraIntrinsics.from_config(cam)
    if k.hfov_deg < train_hfov_deg:
        out.append(_err("camera.fx_px", f"horizontal field {k.hfov_deg:.1f} deg (width {cam.width_px} px, fx "
                                        f"{cam.fx_px}) is narrower than the model's {train_hfov_deg:.0f} deg training view"))
    if k.vfov_deg < valid_vfov_deg:
        out.append(_err("camera.fy_px", f"vertical field {k.vfov_deg:.1f} deg is narrower than the {valid_vfov_deg:.0f} "
                                        "deg band the network reads (depth.py valid_vfov_deg)"))
    if not (0.0 < cam.cx_px < cam.width_px) or not (0.0 < cam.cy_px < cam.height_px):
        out.append(_err("camera.cx_px", f"principal point ({cam.cx_px}, {cam.cy_px}) lies outside the "
                                        f"{cam.width_px}x{cam.height_px} image"))
    elif abs(cam.cx_px - cam.width_px / 2) > 0.1 * cam.width_px or abs(cam.cy_px - cam.height_px / 2) > 0.1 * cam.height_px:
        out.append(_warn("camera.cx_px", f"principal point ({cam.cx_px}, {cam.cy_px}) is far from the image centre; "
                                         "are width/height from another mode? run `mavrl calibrate camera`"))
    if abs(cam.fx_px - cam.fy_px) > 0.05 * cam.fx_px:
        out.append(_warn("camera.fy_px", f"fx {cam.fx_px} and fy {cam.fy_px} differ by more than 5%; "
                                         "a depth camera has near-square pixels"))
    if cam.fps_hz * cfg.flight.policy_period_s < 1.0:
        out.append(_err("camera.fps_hz", f"{cam.fps_hz} Hz gives under one frame per policy step "
                                         f"({cfg.flight.policy_period_s} s)"))
    if cfg.safety.depth_stale_s < 1.5 / cam.fps_hz:
        out.append(_err("safety.depth_stale_s", f"{cfg.safety.depth_stale_s} s is shorter than 1.5 frame periods "
                                                f"at {cam.fps_hz} Hz: every frame would look stale"))
    if abs(cam.rpy_body_deg[1]) > 30.0:
        out.append(_warn("camera.rpy_body_deg", f"camera pitch {cam.rpy_body_deg[1]} deg: the network was trained "
                                                "with a level camera"))
    if cam.depth_min_m >= cam.depth_max_m:
        out.append(_err("camera.depth_min_m", f"{cam.depth_min_m} is not below depth_max_m = {cam.depth_max_m}"))
    s, fl = cfg.safety, cfg.flight
    if not (s.geofence_min_alt_m < fl.mission_altitude_m < s.geofence_max_alt_m):
        out.append(_err("flight.mission_altitude_m", f"{fl.mission_altitude_m} is outside the geofence altitude band "
                                                     f"({s.geofence_min_alt_m}, {s.geofence_max_alt_m})"))
    if cfg.mavlink.signing_key_file and not Path(cfg.mavlink.signing_key_file).is_file():
        out.append(_warn("mavlink.signing_key_file", f"{cfg.mavlink.signing_key_file} does not exist here"))
    return out


def check_file(path: str | Path) -> tuple[DroneConfig | None, list[Finding]]:
    """Schema (load_drone_config) then physics; a schema failure is one error finding and no config."""
    from mavrl_deploy.config import load_drone_config

    try:
        cfg = load_drone_config(path)
    except ConfigError as exc:
        return None, [_err("schema", str(exc))]
    return cfg, check_config(cfg)

