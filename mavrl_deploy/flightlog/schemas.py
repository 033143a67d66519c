"""The JSON schemas of the log's channels (Foxglove's where one exists, ours otherwise), and its topics."""

from __future__ import annotations

_NUM = {"type": ["number", "null"]}           # NaN and inf are written as null (JSON has no NaN)
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                            "nsec": {"type": "integer", "minimum": 0,
                                                                     "maximum": 999999999}}}


def _vec(n: int) -> dict:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


def _obj(title: str, description: str, props: dict[str, dict], extra: bool = False) -> dict:
    schema = {"title": title, "description": description, "type": "object", "properties": props}
    if extra:
        schema["additionalProperties"] = _NUM
    return schema


_XYZ = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
SCHEMAS: dict[str, dict] = {
    "foxglove.RawImage": _obj("foxglove.RawImage", "A raw image", {
        "timestamp": _TIME, "frame_id": _STR, "width": _INT, "height": _INT, "encoding": _STR, "step": _INT,
        "data": {"type": "string", "contentEncoding": "base64"}, "seq": _INT, "stamp_s": _NUM}),
    "foxglove.CameraCalibration": _obj("foxglove.CameraCalibration", "Camera calibration parameters", {
        "timestamp": _TIME, "frame_id": _STR, "width": _INT, "height": _INT, "distortion_model": _STR,
        "D": {"type": "array", "items": _NUM}, "K": _vec(9), "R": _vec(9), "P": _vec(12)}),
    "foxglove.PoseInFrame": _obj("foxglove.PoseInFrame", "A timestamped pose in a reference frame", {
        "timestamp": _TIME, "frame_id": _STR,
        "pose": {"type": "object", "properties": {
            "position": _XYZ, "orientation": {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM,
                                                                             "w": _NUM}}}}}),
    "foxglove.Log": _obj("foxglove.Log", "A log message", {
        "timestamp": _TIME, "level": _INT, "message": _STR, "name": _STR, "file": _STR, "line": _INT}),
    "mavrl.Telemetry": _obj("mavrl.Telemetry", "Telemetry: autopilot state, ENU/FLU, flight clock", {
        "t_s": _NUM, "recv_t_s": _NUM, "stamp_boot_s": _NUM, "pos_t_s": _NUM, "att_t_s": _NUM,
        "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3), "q_enu_flu": _vec(4), "rates_flu_rad_s": _vec(3),
        "yaw_enu_rad": _NUM, "armed": _BOOL, "mode": _STR, "custom_mode": _INT, "landed_state": _STR,
        "system_status": _INT, "battery_v": _NUM, "battery_pct": _NUM, "home_valid": _BOOL,
        "home_enu_m": _vec(3), "autopilot": _STR, "reset_counter": _INT,
        "servo_pwm_us": {"type": "array", "items": _INT}, "servo_t_s": _NUM}),
    "mavrl.State": _obj("mavrl.State", "estimator.StateEstimate at t_s (flight clock), ENU/FLU", {
        "t_s": _NUM, "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3), "accel_enu_m_s2": _vec(3), "q_enu_flu": _vec(4),
        "rates_flu_rad_s": _vec(3), "yaw_enu_rad": _NUM, "pos_std_m": _vec(3), "vel_std_m_s": _vec(3),
        "pos_age_s": _NUM, "att_age_s": _NUM, "clamped": _BOOL}),
    "mavrl.Observation": _obj("mavrl.Observation", "x_t (paper Eq. 4): ln(d_hor+1), v_hor, beta', d_z, v_z, chi', psi", {
        "t_s": _NUM, "x_t": {"type": "array", "items": _NUM}}),
    "mavrl.PolicyAction": _obj("mavrl.PolicyAction", "heading-frame acceleration (forward, left, up) and yaw rate", {
        "t_s": _NUM, "accel_heading_m_s2": _vec(3), "yaw_rate_rad_s": _NUM,
        "raw": {"type": ["array", "null"], "items": _NUM}}),
    "mavrl.MpcOutput": _obj("mavrl.MpcOutput", "MPC solution: FRD body rates and normalised thrust", {
        "t_s": _NUM, "rates_frd_rad_s": _vec(3), "thrust_norm": _NUM, "solve_ms": _NUM, "ok": _BOOL,
        "fallback": _BOOL, "status": _STR}, extra=True),
    "mavrl.Setpoint": _obj("mavrl.Setpoint", "a setpoint sent to the autopilot", {
        "t_s": _NUM, "kind": _STR, "sent": _BOOL, "rates_frd_rad_s": _vec(3), "thrust_norm": _NUM,
        "thrust_field": _NUM, "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3), "yaw_enu_rad": _NUM,
        "q_enu_flu": _vec(4)}),
    "mavrl.SupervisorEvent": _obj("mavrl.SupervisorEvent", "a supervisor transition or note with its reason", {
        "t_s": _NUM, "from_phase": _STR, "to_phase": _STR, "code": _STR, "reason": _STR}),
    "mavrl.LoopTiming": _obj("mavrl.LoopTiming", "control-loop timing (ms)", {
        "t_s": _NUM, "tick_ms": _NUM, "overrun_ms": _NUM, "overruns": _INT}, extra=True),
    "mavrl.LinkStats": {"title": "mavrl.LinkStats", "description": "LinkStats counters of the MAVLink link",
                        "type": "object"},
}
TOPICS: dict[str, str] = {
    "/depth": "foxglove.RawImage", "/depth/calibration": "foxglove.CameraCalibration",
    "/depth/input": "foxglove.RawImage", "/reconstruction": "foxglove.RawImage",
    "/pose": "foxglove.PoseInFrame", "/pose/telemetry": "foxglove.PoseInFrame", "/telemetry": "mavrl.Telemetry",
    "/state": "mavrl.State", "/x_t": "mavrl.Observation", "/action": "mavrl.PolicyAction", "/mpc": "mavrl.MpcOutput",
    "/setpoint": "mavrl.Setpoint", "/supervisor/event": "mavrl.SupervisorEvent", "/log": "foxglove.Log",
    "/loop_timing": "mavrl.LoopTiming", "/mavlink/stats": "mavrl.LinkStats",
}
DEPTH_FRAME_ID = "camera_depth_optical"
POSE_FRAME_ID = "world"             # the root of the /tf tree (world ENU)
