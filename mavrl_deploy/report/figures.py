"""The report's plots: matplotlib figures rendered to inline SVG strings, time axes with the phases as bands."""

from __future__ import annotations

import io
import math

import numpy as np

from mavrl_deploy.report.data import Event, FlightData, Series
from mavrl_deploy.report.summary import Summary

G_M_S2 = 9.81
MAX_POINTS = 2500                 # per line: SVG size stays small, the shape does not change
MAP_MIN_ASPECT = 0.8              # the top view's shorter side is at least this share of the longer one
GAP_S = 0.25                      # a series with no sample for this long is drawn broken there (not joined)
ACCEL_SMOOTH_S = 0.1              # the achieved acceleration: velocity differences over this span
PHASE_COLORS = {"preflight": "#bdbdbd", "arm": "#9e9e9e", "takeoff": "#64b5f6", "avoid": "#81c784",
                "goal_reached": "#4db6ac", "hover": "#aed581", "brake": "#ffb74d", "land": "#ba68c8",
                "done": "#e0e0e0", "released": "#e57373", "aborted": "#e57373"}
SETPOINT_STYLE = dict(color="#d62728", lw=1.0, alpha=0.85)
ACTUAL_STYLE = dict(color="#1f77b4", lw=1.2)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"svg.fonttype": "none", "font.size": 9, "axes.grid": True, "grid.alpha": 0.3,
                         "axes.spines.top": False, "axes.spines.right": False})
    return plt


def to_svg(fig) -> str:
    """The figure as an inline <svg> element (no XML prologue), then closed."""
    plt = _plt()
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    text = buf.getvalue()
    return text[text.index("<svg"):]


def _thin(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At most MAX_POINTS samples, with a NaN wherever the series has a gap (so the line breaks there)."""
    step = max(1, len(t) // MAX_POINTS)
    t, v = np.asarray(t[::step], dtype=float), np.asarray(v[::step], dtype=float)
    gaps = np.nonzero(np.diff(t) > max(GAP_S, 2.0 * step * float(np.median(np.diff(t))) if len(t) > 2 else GAP_S))[0]
    if len(gaps):
        t = np.insert(t, gaps + 1, t[gaps] + 1e-6)
        v = np.insert(v, gaps + 1, np.nan, axis=0)
    return t, v


def phase_spans(events: list[Event], t_end_s: float) -> list[tuple[float, float, str]]:
    """(start, end, phase) for each phase the supervisor was in, from its transitions."""
    spans, phase, start = [], "preflight", events[0].t_s if events else 0.0
    for e in events:
        if e.is_transition:
            spans.append((start, e.t_s, phase))
            phase, start = e.to_phase, e.t_s
    spans.append((start, max(t_end_s, start), phase))
    return [s for s in spans if s[1] > s[0] or s[2] == phase]


def _bands(ax, d: FlightData, t_end: float) -> None:
    for t0, t1, phase in phase_spans(d.events, t_end):
        ax.axvspan(t0, t1, color=PHASE_COLORS.get(phase, "#eeeeee"), alpha=0.18, lw=0)
    for e in d.events:
        if e.fault:
            ax.axvline(e.t_s, color="#c62828", lw=0.8, ls="--", alpha=0.8)


def _legend(ax, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _t_end(d: FlightData) -> float:
    ends = [s.t_s[-1] for s in (d.pos_enu_m, d.tick_ms) if len(s)] + [e.t_s for e in d.events[-1:]]
    return max(ends) if ends else 1.0


def _empty(text: str, size=(9, 1.2)) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=size)
    ax.axis("off")
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=11, color="#555555", transform=ax.transAxes)
    return to_svg(fig)


# --- path and altitude ------------------------------------------------------------------------------


def path_figure(d: FlightData, s: Summary) -> str:
    """From above: the obstacle map (when the log holds the world), the path coloured by horizontal speed."""
    plt = _plt()
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    p, v = d.pos_enu_m.values, d.vel_enu_m_s.values
    ok = np.all(np.isfinite(p), axis=1) if len(p) else np.zeros(0, bool)
    if ok.sum() < 2:
        return _empty("no position in the log")
    fig, ax = plt.subplots(figsize=(7.5, 7.0))
    if d.world is not None:
        from sim_bridge.world.plot import draw_world

        draw_world(ax, d.world)
    pts = p[ok][:, :2]
    speed = np.linalg.norm(v[ok][:, :2], axis=1) if len(v) == len(p) else np.zeros(len(pts))
    segs = np.stack([pts[:-1], pts[1:]], axis=1)
    lc = LineCollection(segs, cmap="viridis", linewidths=2.4)
    lc.set_array(0.5 * (speed[:-1] + speed[1:]))
    ax.add_collection(lc)
    fig.colorbar(lc, ax=ax, label="horizontal speed (m/s)", shrink=0.75)
    ax.plot(*pts[0], "^", color="#1565c0", ms=11, label="take-off", zorder=5)
    ax.plot(*pts[-1], "s", color="#424242", ms=8, label="end", zorder=5)
    extent = [pts.min(axis=0), pts.max(axis=0)]
    goal = d.mission.goal_enu_m
    if goal is not None:
        ax.plot(goal[0], goal[1], "*", color="#d32f2f", ms=16, label="goal", zorder=6)
        if math.isfinite(d.mission.goal_tolerance_m):
            ax.add_patch(Circle(goal[:2], d.mission.goal_tolerance_m, fill=False, ls="--", color="#d32f2f"))
        extent += [np.array(goal[:2]), np.array(goal[:2])]
    t = d.pos_enu_m.t_s[ok]
    for n, e in enumerate(s.failsafes):
        i = int(np.clip(np.searchsorted(t, e.t_s), 0, len(t) - 1))
        ax.plot(*pts[i], "X", color="#c62828", ms=10, zorder=7)
        # alternate above and below: failsafes in a row happen close together
        ax.annotate(e.code, pts[i], textcoords="offset points", xytext=(6, 8 if n % 2 == 0 else -14), fontsize=8,
                    color="#c62828")
    lo, hi = np.min(extent, axis=0) - 3.0, np.max(extent, axis=0) + 3.0
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    half = np.maximum(half, MAP_MIN_ASPECT * half.max())     # a long straight flight still shows the map around it
    lo, hi = centre - half, centre + half
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    _legend(ax, loc="best", fontsize=8)
    return to_svg(fig)


def altitude_figure(d: FlightData) -> str:
    plt = _plt()
    t, p = d.pos_enu_m.t_s, d.pos_enu_m.values
    if not len(t):
        return _empty("no position in the log")
    fig, ax = plt.subplots(figsize=(9, 2.8))
    _bands(ax, d, _t_end(d))
    tt, z = _thin(t, p[:, 2])
    ax.plot(tt, z, label="altitude (autopilot)", **ACTUAL_STYLE)
    finite = p[np.isfinite(p[:, 2])]
    home_z = float(finite[0, 2]) if len(finite) else 0.0
    m = d.mission
    if math.isfinite(m.mission_altitude_m):
        ax.axhline(home_z + m.mission_altitude_m, color="#2e7d32", ls="--", lw=1, label="mission altitude")
    if math.isfinite(m.geofence_max_alt_m):
        ax.axhline(home_z + m.geofence_max_alt_m, color="#c62828", ls=":", lw=1.2, label="fence ceiling")
    if math.isfinite(m.geofence_min_alt_m):
        ax.axhline(home_z + m.geofence_min_alt_m, color="#ef6c00", ls=":", lw=1.2, label="fence floor (avoiding)")
    top = np.nanmax(z) if np.isfinite(z).any() else 1.0
    if math.isfinite(m.geofence_max_alt_m) and home_z + m.geofence_max_alt_m > 3 * top:
        ax.set_ylim(top=max(top, home_z + (m.mission_altitude_m if math.isfinite(m.mission_altitude_m) else 0)) * 1.6 + 0.5)
        ax.annotate(f"fence ceiling {m.geofence_max_alt_m:.0f} m above home (off the chart)", (0.01, 0.92),
                    xycoords="axes fraction", fontsize=8, color="#c62828")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("z up (m)")
    _legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.28), fontsize=8, ncol=4, frameon=False)
    return to_svg(fig)


# --- tracking, thrust, motors --------------------------------------------------------------------


def _tracking(d: FlightData, actual: Series, setpoint: Series, names: tuple[str, ...], unit: str, scale: float) -> str:
    plt = _plt()
    if not len(actual):
        return _empty("no attitude telemetry in the log")
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 1.9 * len(names)), sharex=True)
    t_end = _t_end(d)
    for k, (ax, name) in enumerate(zip(axes, names, strict=True)):
        _bands(ax, d, t_end)
        t, v = _thin(actual.t_s, actual.values[:, k] * scale)
        ax.plot(t, v, label="autopilot", **ACTUAL_STYLE)
        if len(setpoint):
            ts, vs = _thin(setpoint.t_s, setpoint.values[:, k] * scale)
            ax.plot(ts, vs, label="setpoint", **SETPOINT_STYLE)
        ax.set_ylabel(f"{name} ({unit})")
    _legend(axes[0], loc="upper right", fontsize=8, ncol=2)
    axes[-1].set_xlabel("time (s)")
    return to_svg(fig)


def attitude_figure(d: FlightData) -> str:
    return _tracking(d, d.rpy_rad, d.sp_rpy_rad, ("roll", "pitch", "yaw"), "deg", 180.0 / math.pi)


def rates_figure(d: FlightData) -> str:
    return _tracking(d, d.rates_flu_rad_s, d.sp_rates_flu_rad_s, ("roll rate", "pitch rate", "yaw rate"), "deg/s",
                     180.0 / math.pi)


def thrust_figure(d: FlightData) -> str:
    plt = _plt()
    if not len(d.sp_thrust) and not len(d.motor_outputs):
        return _empty("no thrust setpoints in the log (the MPC never flew)")
    rows = 2 if len(d.motor_outputs) else 1
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.4 * rows), sharex=True, squeeze=False)
    ax = axes[0, 0]
    _bands(ax, d, _t_end(d))
    if len(d.sp_thrust):
        t, v = _thin(d.sp_thrust.t_s, d.sp_thrust.values)
        ax.plot(t, v, color="#6a1b9a", lw=1.0, label="collective thrust setpoint (0..1)")
    hover = d.mission.hover_thrust
    if math.isfinite(hover):
        ax.axhline(hover, color="#555555", ls="--", lw=0.8, label="hover thrust")
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("thrust")
    _legend(ax, loc="upper right", fontsize=8)
    if rows == 2:
        ax2 = axes[1, 0]
        _bands(ax2, d, _t_end(d))
        for k in range(d.motor_outputs.values.shape[1]):
            t, v = _thin(d.motor_outputs.t_s, d.motor_outputs.values[:, k])
            ax2.plot(t, v, lw=0.8, label=f"motor {k + 1}")
        ax2.axhline(1.0, color="#c62828", ls=":", lw=1, label="PWM max")
        ax2.set_ylabel("motor output (0..1)")
        _legend(ax2, loc="upper right", fontsize=8, ncol=4)
    axes[-1, 0].set_xlabel("time (s)")
    return to_svg(fig)


# --- policy vs MPC ---------------------------------------------------------------------------------


def commanded_accel_heading(d: FlightData) -> Series:
    """The acceleration the MPC's command asks for, in the heading frame (forward, left, up): thrust along the
    attitude setpoint's body z, less gravity; NaN-free only where the log holds the airframe's thrust curve."""
    hover, ttw = d.mission.hover_thrust, d.mission.thrust_to_weight
    sp_q_t = d.sp_rpy_rad.t_s
    if not (math.isfinite(hover) and math.isfinite(ttw)) or not len(sp_q_t) or not len(d.sp_thrust):
        return Series(np.zeros(0), np.zeros((0, 3)))
    b = (ttw * hover - 1.0) / (hover - hover * hover)
    a = ttw - b
    i = np.clip(np.searchsorted(d.sp_thrust.t_s, sp_q_t), 0, len(d.sp_thrust) - 1)
    u = np.clip(d.sp_thrust.values[i], 0.0, 1.0)
    roll, pitch, yaw = d.sp_rpy_rad.values.T
    # body z in the heading frame (yaw removed): (cos r sin p, -sin r, cos r cos p)
    f = G_M_S2 * (a * u + b * u * u)
    acc = np.stack([f * np.cos(roll) * np.sin(pitch), -f * np.sin(roll), f * np.cos(roll) * np.cos(pitch) - G_M_S2], axis=1)
    return Series(sp_q_t, acc)


def achieved_accel_heading(d: FlightData) -> Series:
    """What the vehicle did: the autopilot's velocity differenced over ACCEL_SMOOTH_S, in the heading frame."""
    vel, rpy = d.vel_enu_m_s, d.rpy_rad
    ok = np.all(np.isfinite(vel.values), axis=1) if len(vel) else np.zeros(0, bool)
    t, v = vel.t_s[ok], vel.values[ok]
    if len(t) < 3 or not len(rpy):
        return Series(np.zeros(0), np.zeros((0, 3)))
    j = np.searchsorted(t, t + ACCEL_SMOOTH_S)
    keep = j < len(t)
    i, j = np.nonzero(keep)[0], j[keep]
    dt = t[j] - t[i]
    good = dt > 0.5 * ACCEL_SMOOTH_S
    i, j, dt = i[good], j[good], dt[good]
    acc = (v[j] - v[i]) / dt[:, None]
    tm = 0.5 * (t[i] + t[j])
    k = np.clip(np.searchsorted(rpy.t_s, tm), 0, len(rpy) - 1)
    yaw = rpy.values[k, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    return Series(tm, np.stack([c * acc[:, 0] + s * acc[:, 1], -s * acc[:, 0] + c * acc[:, 1], acc[:, 2]], axis=1))


def policy_figure(d: FlightData) -> str:
    plt = _plt()
    act = d.action_accel_m_s2
    if not len(act):
        return _empty("no policy actions in the log (the policy never flew)")
    cmd, got = commanded_accel_heading(d), achieved_accel_heading(d)
    names = ("forward", "left", "up")
    fig, axes = plt.subplots(4, 1, figsize=(9, 7.6), sharex=True)
    t_end = _t_end(d)
    lo, hi = act.t_s[0] - 1.0, act.t_s[-1] + 1.0
    for k, ax in enumerate(axes[:3]):
        _bands(ax, d, t_end)
        if len(got):
            sel = (got.t_s >= lo) & (got.t_s <= hi)
            ax.plot(*_thin(got.t_s[sel], got.values[sel, k]), color="#757575", lw=0.8, label="achieved")
        if len(cmd):
            sel = (cmd.t_s >= lo) & (cmd.t_s <= hi)
            ax.plot(*_thin(cmd.t_s[sel], cmd.values[sel, k]), label="MPC command", **SETPOINT_STYLE)
        ax.step(act.t_s, act.values[:, k], where="post", color="#1b5e20", lw=1.4, label="policy action")
        ax.set_ylabel(f"{names[k]} (m/s²)")
    _legend(axes[0], loc="upper right", fontsize=8, ncol=3)
    ax = axes[3]
    _bands(ax, d, t_end)
    if len(d.sp_rates_flu_rad_s):
        sel = (d.sp_rates_flu_rad_s.t_s >= lo) & (d.sp_rates_flu_rad_s.t_s <= hi)
        ax.plot(*_thin(d.sp_rates_flu_rad_s.t_s[sel], d.sp_rates_flu_rad_s.values[sel, 2]), label="MPC yaw rate",
                **SETPOINT_STYLE)
    ax.step(d.action_yaw_rate_rad_s.t_s, d.action_yaw_rate_rad_s.values, where="post", color="#1b5e20", lw=1.4,
            label="policy yaw rate")
    ax.set_ylabel("yaw rate (rad/s)")
    ax.set_xlabel("time (s)")
    ax.set_xlim(lo, hi)
    _legend(ax, loc="upper right", fontsize=8, ncol=2)
    return to_svg(fig)


def mpc_figure(d: FlightData) -> str:
    plt = _plt()
    sm = d.mpc_solve_ms
    if not len(sm):
        return _empty("no MPC solves in the log")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 2.6), gridspec_kw={"width_ratios": [3, 1]})
    _bands(a1, d, _t_end(d))
    a1.plot(*_thin(sm.t_s, sm.values), ".", ms=1.5, color="#37474f", label="solve time")
    if len(d.mpc_fallback_t_s):
        i = np.clip(np.searchsorted(sm.t_s, d.mpc_fallback_t_s), 0, len(sm) - 1)
        a1.plot(d.mpc_fallback_t_s, sm.values[i], "x", color="#c62828", ms=6, label="fallback")
    a1.set_xlabel("time (s)")
    a1.set_ylabel("MPC solve (ms)")
    _legend(a1, loc="upper right", fontsize=8)
    vals = sm.values[np.isfinite(sm.values)]
    a2.hist(vals, bins=40, color="#607d8b")
    a2.set_xlabel("solve (ms)")
    a2.set_ylabel("solves")
    return to_svg(fig)


# --- loop timing -----------------------------------------------------------------------------------


def timing_figure(d: FlightData) -> str:
    plt = _plt()
    if not len(d.tick_ms):
        return _empty("no loop timing in the log")
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.2))
    ax = axes[0, 0]
    vals = d.tick_ms.values[np.isfinite(d.tick_ms.values)]
    ax.hist(vals, bins=60, color="#455a64", log=True)
    ax.axvline(np.percentile(vals, 99), color="#c62828", ls="--", lw=1, label=f"p99 {np.percentile(vals, 99):.2f} ms")
    ax.set_xlabel("tick (ms)")
    ax.set_ylabel("ticks")
    _legend(ax, fontsize=8)
    ax = axes[0, 1]
    _bands(ax, d, _t_end(d))
    ax.plot(*_thin(d.tick_ms.t_s, d.tick_ms.values), lw=0.6, color="#455a64", label="tick")
    if len(d.cpu_ms):
        ax.plot(*_thin(d.cpu_ms.t_s, d.cpu_ms.values), lw=0.6, color="#ff8f00", alpha=0.8, label="tick CPU")
    for t in d.overrun_t_s:
        ax.axvline(t, color="#c62828", lw=0.6)
    ax.set_title(f"overruns: {d.overruns}", fontsize=9)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ms")
    _legend(ax, fontsize=8, loc="upper right")
    ax = axes[1, 0]
    _bands(ax, d, _t_end(d))
    if len(d.depth_age_ms):
        ax.plot(d.depth_age_ms.t_s, d.depth_age_ms.values, ".", ms=2, color="#00695c")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("depth age at policy step (ms)")
    ax = axes[1, 1]
    _bands(ax, d, _t_end(d))
    if len(d.telemetry_age_ms):
        ax.plot(*_thin(d.telemetry_age_ms.t_s, d.telemetry_age_ms.values), ".", ms=1.5, color="#283593")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("telemetry age (ms)")
    fig.tight_layout()
    return to_svg(fig)


# --- the supervisor's timeline ----------------------------------------------------------------------


def timeline_figure(d: FlightData) -> str:
    plt = _plt()
    if not d.events:
        return _empty("no supervisor events in the log")
    t_end = _t_end(d)
    fig, ax = plt.subplots(figsize=(9, 1.9))
    for t0, t1, phase in phase_spans(d.events, t_end):
        ax.barh(0, max(t1 - t0, 1e-3), left=t0, height=0.6, color=PHASE_COLORS.get(phase, "#eeeeee"), edgecolor="white")
        if t1 - t0 > 0.04 * t_end:
            ax.text((t0 + t1) / 2, 0, phase.replace("_", " "), ha="center", va="center", fontsize=8)
    last_t, lift = -math.inf, 0
    for n, e in enumerate(d.events, start=1):
        color = "#c62828" if e.fault else "#2e7d32"
        lift = lift + 1 if e.t_s - last_t < 0.015 * t_end else 0     # stagger the numbers of events close together
        last_t = e.t_s
        ax.plot(e.t_s, 0.55, "v", color=color, ms=7)
        ax.text(e.t_s, 0.8 + 0.28 * (lift % 3), str(n), ha="center", fontsize=7, color=color)
    ax.set_ylim(-0.5, 1.7)
    ax.set_yticks([])
    ax.set_xlim(min(0.0, d.events[0].t_s), t_end)
    ax.set_xlabel("time (s)")
    ax.grid(False)
    ax.spines["left"].set_visible(False)
    return to_svg(fig)
