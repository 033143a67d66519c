"""The report page: one self-contained HTML file (inline SVG plots, PNG thumbnails as data URIs, no script, no
network), laid out for a pilot: the verdict first, then where it flew, how it flew, and what the supervisor did."""

from __future__ import annotations

import datetime
import html
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.report import figures
from mavrl_deploy.report.data import PWM_MAX_US, PWM_MIN_US, FlightData, Series, load_flight
from mavrl_deploy.report.summary import Summary, summarize
from mavrl_deploy.report.thumbs import depth_thumbnail, reconstruction_thumbnail

GENERATOR = "mavrl log report"
SATURATED = 0.95                  # a motor output at or above this share of its range counts as saturated
# Sections in page order: (id, title). Tests check every one rendered.
SECTIONS = (("summary", "Summary"), ("path", "Path from above"), ("altitude", "Altitude"),
            ("attitude", "Attitude tracking"), ("rates", "Rate tracking"), ("thrust", "Thrust and motors"),
            ("policy", "Policy action vs MPC command"), ("mpc", "MPC solve times and fallbacks"),
            ("timing", "Loop timing"), ("events", "Supervisor events"))
CELL_CLASS = {1: " class=t", 3: " class=code"}
OUTCOME_CLASS = {"arrived": "ok", "ended": "ok", "failsafe": "warn", "incomplete": "warn", "collision": "bad",
                 "aborted": "bad"}
CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;background:#f4f5f7;color:#1d1d1f}
header{background:#263238;color:#fff;padding:14px 24px}header h1{margin:0;font-size:20px}
header .sub{color:#b0bec5;font-size:12px;margin-top:2px}
main{max-width:1100px;margin:0 auto;padding:12px 18px 40px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.12);margin:14px 0;padding:12px 18px}
h2{font-size:16px;margin:4px 0 8px}p.note{color:#555;margin:4px 0 8px;font-size:13px}
.verdict{font-size:18px;font-weight:600;padding:8px 12px;border-radius:6px;margin-bottom:10px}
.verdict.ok{background:#e8f5e9;color:#1b5e20}.verdict.warn{background:#fff3e0;color:#e65100}
.verdict.bad{background:#ffebee;color:#b71c1c}.verdict .why{font-weight:400;font-size:14px;display:block}
dl.kv{display:grid;grid-template-columns:repeat(auto-fill,minmax(240px,1fr));gap:6px 18px;margin:0}
dl.kv div{border-bottom:1px solid #eceff1;padding:3px 0}dt{color:#607d8b;font-size:12px}dd{margin:0;font-weight:600}
.fig svg{width:100%;height:auto}.fig.map svg{width:auto;max-width:100%;max-height:760px}
.legend span{display:inline-block;padding:1px 8px;margin:2px;border-radius:3px;font-size:12px}
table{border-collapse:collapse;width:100%;font-size:13px}th,td{text-align:left;padding:5px 6px;border-bottom:1px solid #eceff1;
vertical-align:top}tr.fault td{background:#fff8f6}td.code,td.t{font-weight:600;white-space:nowrap}
td.t{font-weight:400}tr.fault td.code{color:#b71c1c}
td img{display:block;border-radius:3px}.mono{font-family:ui-monospace,Menlo,monospace;font-size:12px;word-break:break-all}
.problems{color:#b71c1c}
"""


@dataclass(frozen=True)
class Report:
    path: Path
    summary: Summary
    sections: tuple[str, ...]


def _fmt(x: float, unit: str = "", digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}{(' ' + unit) if unit else ''}"


def _kv(items: list[tuple[str, str]]) -> str:
    return "<dl class='kv'>" + "".join(f"<div><dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd></div>"
                                       for k, v in items) + "</dl>"


def _section(sid: str, title: str, body: str, note: str = "") -> str:
    note_html = f"<p class='note'>{html.escape(note)}</p>" if note else ""
    return f"<section id='{sid}' data-section='{sid}'><h2>{html.escape(title)}</h2>{note_html}{body}</section>"


def _fig(svg: str, cls: str = "") -> str:
    return f"<div class='fig {cls}'>{svg}</div>"


def _phase_legend() -> str:
    return "<div class='legend'>" + "".join(
        f"<span style='background:{c}55'>{html.escape(p.replace('_', ' '))}</span>" for p, c in figures.PHASE_COLORS.items()
    ) + " <span style='border:1px dashed #c62828'>failsafe or fault event</span></div>"


def summary_block(d: FlightData, s: Summary) -> str:
    meta = d.meta
    verdict = {"arrived": "Arrived at the goal", "failsafe": "A failsafe ended the mission",
               "collision": "Collision", "aborted": "Aborted", "incomplete": "The log ends mid-flight",
               "ended": "Ended"}[s.outcome]
    model = meta.get("model_name") or Path(meta.get("model", "") or "?").name
    sha = meta.get("model_manifest_sha256", "")
    items = [("outcome", f"{s.outcome} (final phase {s.final_phase})"),
             ("mission time (avoid phase to goal)", _fmt(s.mission_time_s, "s")),
             ("flight time (first to last telemetry)", _fmt(s.flight_time_s, "s")),
             ("path flown (horizontal, avoid phase)", _fmt(s.path_m, "m")),
             ("mean / max speed", f"{_fmt(s.mean_speed_m_s, digits=2)} / {_fmt(s.max_speed_m_s, 'm/s', 2)}"),
             ("closest obstacle", "world not in the log" if d.world is None else
              "none (an obstacle-free world)" if d.world.n_obstacles == 0 else _fmt(s.closest_obstacle_m, "m", 2)),
             ("distance to the goal at the end", _fmt(s.goal_distance_m, "m", 2)),
             ("failsafe / fault events", str(len(s.failsafes))),
             ("autopilot", (d.autopilot or "unknown") + (f", modes {' → '.join(d.modes[:6])}" if d.modes else "")),
             ("model", model), ("config", meta.get("name") or meta.get("config", "unknown")),
             ("log kind", meta.get("kind", "unknown")), ("recorded (UTC)", meta.get("wall_time_utc", "unknown"))]
    body = (f"<div class='verdict {OUTCOME_CLASS[s.outcome]}'>{html.escape(verdict)}"
            f"<span class='why'>{html.escape(s.reason)}</span></div>" + _kv(items))
    if sha:
        body += f"<p class='note'>model sha256 (manifest.json) <span class='mono'>{html.escape(sha)}</span></p>"
    if d.problems or not d.complete:
        body += "<p class='note problems'>" + html.escape(
            "This log is damaged or incomplete; the report shows what is intact: "
            + ("; ".join(str(p) for p in d.problems[:5]) or "no MCAP footer")) + "</p>"
    return body


def events_table(d: FlightData) -> str:
    has_recon = bool(d.images.get("/reconstruction"))
    rows = []
    for n, e in enumerate(d.events, start=1):
        arrow = f"{e.from_phase} → {e.to_phase}" if e.is_transition else e.from_phase
        cells = [str(n), f"{e.t_s:.2f} s", html.escape(arrow), html.escape(e.code), html.escape(e.reason)]
        seen = d.image_before("/depth/input", e.t_s)
        cells.append(f"<img src='{depth_thumbnail(seen[1], 128)}' width='128' alt='network input at {seen[0]:.2f} s' "
                     f"title='network input, frame of {seen[0]:.2f} s'><small>{seen[0]:.2f} s</small>"
                     if seen else "<small>policy not flying yet</small>")
        if has_recon:
            rec = d.image_before("/reconstruction", e.t_s)
            cells.append(f"<img src='{reconstruction_thumbnail(rec[1], 96)}' alt='reconstruction at {rec[0]:.2f} s' "
                         f"title='decoder: past, current, future'><small>{rec[0]:.2f} s</small>" if rec else "")
        cls = " class='fault'" if e.fault else ""
        rows.append(f"<tr{cls}>" + "".join(f"<td{CELL_CLASS.get(i, '')}>{c}</td>" for i, c in enumerate(cells))
                    + "</tr>")
    head = "<tr><th>#</th><th>time</th><th>phase</th><th>code</th><th>reason</th><th>depth the network saw</th>" + (
        "<th>decoder reconstruction (past, now, future)</th>" if has_recon else "") + "</tr>"
    return f"<table>{head}{''.join(rows)}</table>"


def render(d: FlightData) -> tuple[str, Summary]:
    s = summarize(d, d.mission.radius_m if math.isfinite(d.mission.radius_m) else 0.0)
    name = d.path.name
    motors = (f"Motor outputs while armed, as the autopilot reported them ({d.motor_outputs.values.shape[1]} motors, "
              f"0..1 = PWM {PWM_MIN_US:.0f}..{PWM_MAX_US:.0f} us): a motor at the top (>= {SATURATED:.2f}) in "
              f"{100.0 * saturation_share(d.motor_outputs):.1f} % of {len(d.motor_outputs)} samples."
              if len(d.motor_outputs) else
              "Motor saturation: not in this log (the autopilot sent no ACTUATOR_OUTPUT_STATUS / SERVO_OUTPUT_RAW).")
    fb = ", ".join(f"{k} {v}" for k, v in sorted(d.mpc_fallback_reasons.items())) or "none"
    solves = d.mpc_solve_ms.values[np.isfinite(d.mpc_solve_ms.values)] if len(d.mpc_solve_ms) else np.zeros(0)
    ticks = d.tick_ms.values[np.isfinite(d.tick_ms.values)] if len(d.tick_ms) else np.zeros(0)
    timing_note = (f"{len(ticks)} ticks: p50 {np.percentile(ticks, 50):.2f} ms, p99 {np.percentile(ticks, 99):.2f} ms, "
                   f"max {ticks.max():.2f} ms; {d.overruns} overruns." if len(ticks) else "")
    recon_note = ("" if d.images.get("/reconstruction") else
                  " This log holds no decoder reconstructions (the model has no decoder, or logging them was off).")
    parts = {
        "summary": summary_block(d, s),
        "path": _fig(figures.path_figure(d, s), "map"),
        "altitude": _fig(figures.altitude_figure(d)),
        "attitude": _fig(figures.attitude_figure(d)),
        "rates": _fig(figures.rates_figure(d)),
        "thrust": _fig(figures.thrust_figure(d)),
        "policy": _fig(figures.policy_figure(d)),
        "mpc": _fig(figures.mpc_figure(d)),
        "timing": _fig(figures.timing_figure(d)),
        "events": _fig(figures.timeline_figure(d)) + _phase_legend() + events_table(d),
    }
    notes = {
        "path": ("Over the obstacle map the log holds; " if d.world is not None else "No world in the log (a real "
                 "flight): the path alone; ") + "colour = horizontal speed, red crosses = failsafe or fault events.",
        "altitude": "Autopilot altitude with the mission altitude and the fence; background = supervisor phase.",
        "attitude": "Autopilot attitude (blue) against the attitude setpoint sent (red)." if len(d.sp_rpy_rad) else
                    "Autopilot attitude; this flight sent rate setpoints (no attitude setpoint to compare).",
        "rates": "Autopilot body rates (FLU) against the MPC's rate command.",
        "thrust": motors,
        "policy": "Heading frame (forward, left, up): the network's action (green steps, every policy period), the "
                  "acceleration the MPC's thrust and attitude command (red), and what the vehicle did (grey).",
        "mpc": f"{len(solves)} solves" + (f": p50 {np.percentile(solves, 50):.2f} ms, p99 {np.percentile(solves, 99):.2f} ms"
                                          if len(solves) else "") + f"; fallbacks: {fb}.",
        "timing": timing_note + " Depth age: the policy step's time minus its frame's exposure. Telemetry age: when "
                  "the loop logged a sample, minus the sample's own stamp.",
        "events": "Every supervisor event, with the depth image the network saw at that moment." + recon_note,
    }
    body = "".join(_section(sid, title, parts[sid], notes.get(sid, "")) for sid, title in SECTIONS)
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><meta name='generator' content='{GENERATOR}'>"
            f"<meta name='viewport' content='width=device-width,initial-scale=1'><title>{html.escape(name)}: flight report"
            f"</title><style>{CSS}</style></head><body><header><h1>Flight report: {html.escape(name)}</h1>"
            f"<div class='sub'>{html.escape(str(d.path))} · report written {when}</div></header><main>{body}</main>"
            "</body></html>")
    return page, s


def saturation_share(motors: Series) -> float:
    """The share of samples in which any motor output is at the top of its range."""
    return float(np.mean(np.any(motors.values >= SATURATED, axis=1))) if len(motors) else 0.0


class ReportError(RuntimeError):
    """The report cannot be written (the output exists and is not a report, or cannot be written)."""


def default_report_path(log_path: str | Path) -> Path:
    return Path(log_path).with_suffix(".html")


def write_report(log_path: str | Path, out_path: str | Path | None = None) -> Report:
    """Read the log, write the page; refuses to overwrite a file that is not an earlier report."""
    out = Path(out_path) if out_path is not None else default_report_path(log_path)
    if out.exists():
        try:
            head = out.read_text(encoding="utf-8", errors="replace")[:400]
        except OSError as exc:
            raise ReportError(f"{out}: cannot read the existing file: {exc.strerror or exc}") from exc
        if f"content='{GENERATOR}'" not in head:
            raise ReportError(f"{out} exists and is not a flight report; pass another --out")
    d = load_flight(log_path)
    page, s = render(d)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(page, encoding="utf-8")
        tmp.replace(out)
    except OSError as exc:
        raise ReportError(f"{out}: cannot write the report: {exc.strerror or exc}") from exc
    return Report(out, s, tuple(sid for sid, _ in SECTIONS))


def report_after_flight(log_path: str | Path, print_fn=print) -> Path | None:
    """What dry-run and fly call once the flight is over and the log closed: write the report beside the log and
    say where; a report that fails says why and is skipped (the flight and its log are what matter)."""
    try:
        rep = write_report(log_path)
    except Exception as exc:       # any failure here must not turn a finished flight into an error
        print_fn(f"report: not written ({type(exc).__name__}: {exc}); `mavrl log report {log_path}` retries")
        return None
    print_fn(f"report {rep.path}")
    return rep.path
