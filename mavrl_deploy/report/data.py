"""A flight log read into arrays for the report, in one pass over the JSON channels (images decoded lazily).

Every series is a `Series` of times (flight clock, s) and values; a topic the log lacks gives an empty one, so
the report of an old or a cut-short log shows what there is. Angles from quaternions (w, x, y, z) are ZYX
roll/pitch/yaw in the ENU/FLU frames; body rates are FLU (setpoints, sent as FRD, are converted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavrl_deploy.flightlog.format import MPC_SETPOINT_KINDS, LogProblem
from mavrl_deploy.flightlog.reader import FlightLogReader, decode_image
from mavrl_deploy.records import EventCode, Severity
from mavrl_deploy.report.metadata import MissionInfo, mission_info, world_of

IMAGE_TOPICS = ("/depth/input", "/reconstruction")
TOPICS = ("/telemetry", "/state", "/setpoint", "/mpc", "/action", "/loop_timing", "/supervisor/event", *IMAGE_TOPICS)
# PWM (us) of a motor output: a channel is a motor when it rose above IDLE while armed; 0..1 maps MIN..MAX
# (PX4's PWM_MAIN_MIN/MAX defaults).
PWM_MIN_US, PWM_MAX_US, PWM_IDLE_US = 1000.0, 2000.0, 1000.0


@dataclass(frozen=True)
class Series:
    t_s: np.ndarray                   # (N,)
    values: np.ndarray                # (N,) or (N, k)

    def __len__(self) -> int:
        return len(self.t_s)

    @staticmethod
    def of(rows: list[tuple[float, object]], width: int | None = None) -> Series:
        if not rows:
            return Series(np.zeros(0), np.zeros((0, width)) if width else np.zeros(0))
        t = np.array([r[0] for r in rows], dtype=float)
        v = np.array([r[1] for r in rows], dtype=float)
        return Series(t, v)


@dataclass(frozen=True)
class Event:
    t_s: float
    from_phase: str
    to_phase: str
    code: str
    reason: str

    @property
    def is_transition(self) -> bool:
        return self.from_phase != self.to_phase

    @property
    def severity(self) -> Severity:
        """records.EventCode's severity; a code this version does not know counts as a notice."""
        try:
            return EventCode(self.code).severity
        except ValueError:
            return Severity.NOTICE

    @property
    def nominal(self) -> bool:
        return self.severity is Severity.NOMINAL

    @property
    def fault(self) -> bool:
        """A failsafe acted, or a part of the daemon failed (not a notice such as a preflight check still waiting)."""
        return self.severity >= Severity.FAILSAFE


@dataclass
class FlightData:
    path: Path
    meta: dict[str, str]
    mission: MissionInfo
    world: object | None
    events: list[Event]
    pos_enu_m: Series                 # autopilot telemetry (N, 3)
    vel_enu_m_s: Series
    rpy_rad: Series                   # autopilot attitude (N, 3)
    rates_flu_rad_s: Series
    telemetry_age_ms: Series          # when the loop logged it, minus the measurement's stamp
    autopilot: str
    modes: list[str]
    accel_est_enu_m_s2: Series        # estimator (N, 3)
    yaw_est_rad: Series
    sp_rpy_rad: Series                # attitude setpoints (N, 3); empty when the loop flew rate setpoints
    sp_rates_flu_rad_s: Series
    sp_thrust: Series
    position_setpoint_t_s: np.ndarray
    mpc_solve_ms: Series
    mpc_fallback_t_s: np.ndarray
    mpc_fallback_reasons: dict[str, int]
    action_accel_m_s2: Series         # heading frame (forward, left, up)
    action_yaw_rate_rad_s: Series
    depth_age_ms: Series              # at each policy step: the step's time minus its frame's exposure
    tick_ms: Series
    cpu_ms: Series
    overruns: int
    overrun_t_s: np.ndarray
    motor_outputs: Series             # (N, motors) 0..1 while armed, where the autopilot reports its outputs
    images: dict[str, list[tuple[float, dict]]] = field(default_factory=dict)
    problems: tuple[LogProblem, ...] = ()
    complete: bool = True

    def image_before(self, topic: str, t_s: float) -> tuple[float, np.ndarray] | None:
        """(stamp, image) of the newest `topic` image stamped at or before t_s; None if there is none yet."""
        items = self.images.get(topic, [])
        if not items:
            return None
        stamps = np.array([s for s, _ in items])
        i = int(np.searchsorted(stamps, t_s, side="right")) - 1
        if i < 0:
            return None
        stamp, payload = items[i]
        img = decode_image(payload)
        return None if img is None else (stamp, img)


def rpy_of(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw (ZYX) of (N, 4) quaternions; NaN rows stay NaN."""
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        w, x, y, z = (q / n).T
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def motor_outputs(rows: list[tuple[float, list[float]]]) -> Series:
    """(t, PWM per output) samples while armed -> the motor channels' outputs 0..1 (empty when none was a motor)."""
    width = max((len(v) for _, v in rows), default=0)
    rows = [(t, v) for t, v in rows if len(v) == width and width]
    if not rows:
        return Series(np.zeros(0), np.zeros((0, 0)))
    pwm = np.array([v for _, v in rows], dtype=float)
    motors = np.nonzero(np.any(pwm > PWM_IDLE_US, axis=0))[0]
    if not len(motors):
        return Series(np.zeros(0), np.zeros((0, 0)))
    return Series(np.array([t for t, _ in rows]), (pwm[:, motors] - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US))


def _vec(v, n: int) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        return [math.nan] * n
    return [math.nan if x is None else float(x) for x in v]


def _num(v) -> float:
    return math.nan if v is None else float(v)


def load_flight(path: str | Path) -> FlightData:
    """Read the log (also a truncated or damaged one: what is intact)."""
    rows: dict[str, list] = {k: [] for k in ("pos", "vel", "q", "rates", "tel_age", "acc", "yaw_est", "sp_q", "sp_rates",
                                             "sp_thrust", "solve", "act", "yawr", "dage", "tick", "cpu", "motors")}
    pos_sp_t, fallback_t, overrun_t = [], [], []
    reasons: dict[str, int] = {}
    events: list[Event] = []
    images: dict[str, list] = {k: [] for k in IMAGE_TOPICS}
    autopilot, modes = "", []
    overruns = 0
    with FlightLogReader(path) as reader:
        meta = reader.metadata().get("mavrl", {})
        for m in reader.messages(TOPICS):
            p, topic = m.payload, m.topic
            try:
                t = _num(p.get("t_s", m.publish_time_s))
                if topic == "/telemetry":
                    rows["pos"].append((t, _vec(p.get("pos_enu_m"), 3)))
                    rows["vel"].append((t, _vec(p.get("vel_enu_m_s"), 3)))
                    rows["q"].append((_num(p.get("att_t_s", t)), _vec(p.get("q_enu_flu"), 4)))
                    rows["rates"].append((_num(p.get("att_t_s", t)), _vec(p.get("rates_flu_rad_s"), 3)))
                    rows["tel_age"].append((m.log_time_s, (m.log_time_s - t) * 1e3))
                    autopilot = str(p.get("autopilot") or autopilot)
                    servo_t = p.get("servo_t_s")
                    if servo_t is not None and p.get("armed") and (not rows["motors"] or rows["motors"][-1][0] != servo_t):
                        rows["motors"].append((float(servo_t), [float(v) for v in p.get("servo_pwm_us") or []]))
                    mode = str(p.get("mode") or "")
                    if mode and (not modes or modes[-1] != mode):
                        modes.append(mode)
                elif topic == "/state":
                    rows["acc"].append((t, _vec(p.get("accel_enu_m_s2"), 3)))
                    rows["yaw_est"].append((t, _num(p.get("yaw_enu_rad"))))
                elif topic == "/setpoint":
                    kind = p.get("kind")
                    if kind == "position":
                        pos_sp_t.append(t)
                    elif kind in MPC_SETPOINT_KINDS:
                        frd = _vec(p.get("rates_frd_rad_s"), 3)
                        rows["sp_rates"].append((t, [frd[0], -frd[1], -frd[2]]))
                        rows["sp_thrust"].append((t, _num(p.get("thrust_norm"))))
                        if kind == "attitude":
                            rows["sp_q"].append((t, _vec(p.get("q_enu_flu"), 4)))
                elif topic == "/mpc":
                    rows["solve"].append((t, _num(p.get("solve_ms"))))
                    if p.get("fallback"):
                        fallback_t.append(t)
                        why = str(p.get("status") or "fallback")
                        reasons[why] = reasons.get(why, 0) + 1
                elif topic == "/action":
                    rows["act"].append((t, _vec(p.get("accel_heading_m_s2"), 3)))
                    rows["yawr"].append((t, _num(p.get("yaw_rate_rad_s"))))
                    rows["dage"].append((m.log_time_s, (m.log_time_s - t) * 1e3))
                elif topic == "/loop_timing":
                    rows["tick"].append((t, _num(p.get("tick_ms"))))
                    if p.get("cpu_ms") is not None:
                        rows["cpu"].append((t, _num(p.get("cpu_ms"))))
                    n = int(p.get("overruns") or 0)
                    if n > overruns:
                        overrun_t.append(t)
                    overruns = max(overruns, n)
                elif topic == "/supervisor/event":
                    events.append(Event(t, str(p.get("from_phase", "")), str(p.get("to_phase", "")), str(p.get("code", "")),
                                        str(p.get("reason", ""))))
                elif topic in IMAGE_TOPICS:
                    images[topic].append((m.publish_time_s, p))
            except (TypeError, ValueError, AttributeError):
                continue          # a malformed record: the reader's problems already say where damage is
        problems, complete = tuple(reader.problems), reader.complete
    for items in images.values():
        items.sort(key=lambda it: it[0])
    q = Series.of(rows["q"], 4)
    sp_q = Series.of(rows["sp_q"], 4)
    motors = motor_outputs(rows["motors"])
    return FlightData(
        path=Path(path), meta=meta, mission=mission_info(meta), world=world_of(meta), events=events,
        pos_enu_m=Series.of(rows["pos"], 3), vel_enu_m_s=Series.of(rows["vel"], 3), rpy_rad=Series(q.t_s, rpy_of(q.values)),
        rates_flu_rad_s=Series.of(rows["rates"], 3), telemetry_age_ms=Series.of(rows["tel_age"]), autopilot=autopilot,
        modes=modes, accel_est_enu_m_s2=Series.of(rows["acc"], 3), yaw_est_rad=Series.of(rows["yaw_est"]),
        sp_rpy_rad=Series(sp_q.t_s, rpy_of(sp_q.values)), sp_rates_flu_rad_s=Series.of(rows["sp_rates"], 3),
        sp_thrust=Series.of(rows["sp_thrust"]), position_setpoint_t_s=np.array(pos_sp_t), mpc_solve_ms=Series.of(rows["solve"]),
        mpc_fallback_t_s=np.array(fallback_t), mpc_fallback_reasons=reasons,
        action_accel_m_s2=Series.of(rows["act"], 3), action_yaw_rate_rad_s=Series.of(rows["yawr"]),
        depth_age_ms=Series.of(rows["dage"]), tick_ms=Series.of(rows["tick"]), cpu_ms=Series.of(rows["cpu"]),
        overruns=overruns, overrun_t_s=np.array(overrun_t), motor_outputs=motors, images=images,
        problems=problems, complete=complete)
