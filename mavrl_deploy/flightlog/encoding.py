"""Records -> the JSON payloads of the log's channels (NaN and inf become null; images base64)."""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import numpy as np

from mavrl_deploy.flightlog.format import B64_SLICE_BYTES
from mavrl_deploy.flightlog.schemas import DEPTH_FRAME_ID, POSE_FRAME_ID
from mavrl_deploy.records import CameraIntrinsics


def num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def nums(a) -> list:
    return [num(x) for x in np.asarray(a, dtype=float).ravel()]


def stamp(t_s: float) -> dict:
    t = max(float(t_s), 0.0) if math.isfinite(t_s) else 0.0
    sec = int(t)
    return {"sec": sec, "nsec": min(int(round((t - sec) * 1e9)), 999_999_999)}


def ns(t_s: float) -> int:
    return int(round(max(t_s, 0.0) * 1e9)) if math.isfinite(t_s) else 0


def name_of(value) -> str:
    return str(getattr(value, "name", value))


def b64_sliced(data: bytes) -> bytes:
    """base64 of data, B64_SLICE_BYTES at a time: binascii holds the GIL for a whole call (~2 ms for a 848x480
    z16 frame on this machine), so slicing lets the flight loop's thread take it back between slices."""
    if len(data) <= B64_SLICE_BYTES:
        return base64.b64encode(data)
    view = memoryview(data)
    return b"".join([base64.b64encode(view[i:i + B64_SLICE_BYTES]) for i in range(0, len(data), B64_SLICE_BYTES)])


def raw_image(stamp_s: float, img: np.ndarray, encoding: str, seq: int = 0) -> bytes:
    """A foxglove.RawImage message as JSON bytes, assembled by hand around the base64 data: json.dumps would scan
    the megabyte string for characters to escape while holding the GIL (~13 ms a D435i frame), and the base64
    alphabet has none."""
    img = np.ascontiguousarray(img)
    if img.dtype.kind == "f":   # a faulty float stream is logged as what it was, NaN/Inf as 0 = no data
        img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    h, w = img.shape[:2]
    data = img.astype("<u2", copy=False).tobytes() if encoding == "16UC1" else img.astype(np.uint8, copy=False).tobytes()
    head = {"timestamp": stamp(stamp_s), "frame_id": DEPTH_FRAME_ID, "width": int(w), "height": int(h),
            "encoding": encoding, "step": int(len(data) // h), "seq": int(seq), "stamp_s": num(stamp_s)}
    text = json.dumps(head, separators=(",", ":"), allow_nan=False).encode()
    return b"".join([text[:-1], b',"data":"', b64_sliced(data), b'"}'])


def tile_images(images_u8) -> np.ndarray:
    imgs = np.asarray(images_u8)
    return imgs if imgs.ndim == 2 else np.concatenate(list(imgs), axis=1)


def pose(stamp_s: float, pos, q_wxyz) -> dict:
    p, q = np.asarray(pos, dtype=float), np.asarray(q_wxyz, dtype=float)
    return {"timestamp": stamp(stamp_s), "frame_id": POSE_FRAME_ID,
            "pose": {"position": {"x": num(p[0]), "y": num(p[1]), "z": num(p[2])},
                     "orientation": {"x": num(q[1]), "y": num(q[2]), "z": num(q[3]), "w": num(q[0])}}}


def telemetry_payload(tm) -> dict:
    return {"t_s": num(tm.t_s), "recv_t_s": num(tm.recv_t_s), "stamp_boot_s": num(tm.stamp_boot_s),
            "pos_t_s": num(tm.pos_t_s), "att_t_s": num(tm.att_t_s), "pos_enu_m": nums(tm.pos_enu_m),
            "vel_enu_m_s": nums(tm.vel_enu_m_s), "q_enu_flu": nums(tm.q_enu_flu), "rates_flu_rad_s": nums(tm.rates_flu_rad_s),
            "yaw_enu_rad": num(tm.yaw_enu_rad), "armed": bool(tm.armed), "mode": str(tm.mode.name),
            "custom_mode": int(tm.mode.custom_mode), "landed_state": name_of(tm.landed_state),
            "system_status": int(tm.system_status), "battery_v": num(tm.battery_v), "battery_pct": num(tm.battery_pct),
            "home_valid": bool(tm.home_valid), "home_enu_m": nums(tm.home_enu_m), "autopilot": str(tm.autopilot),
            "reset_counter": int(tm.reset_counter), "servo_pwm_us": [int(v) for v in getattr(tm, "servo_pwm_us", ())],
            "servo_t_s": num(getattr(tm, "servo_t_s", math.nan))}


def state_payload(s) -> dict:
    return {"t_s": num(s.t_s), "pos_enu_m": nums(s.pos_enu_m), "vel_enu_m_s": nums(s.vel_enu_m_s),
            "accel_enu_m_s2": nums(s.accel_enu_m_s2), "q_enu_flu": nums(s.q_enu_flu), "rates_flu_rad_s": nums(s.rates_flu_rad_s),
            "yaw_enu_rad": num(s.yaw_enu_rad), "pos_std_m": nums(s.pos_std_m), "vel_std_m_s": nums(s.vel_std_m_s),
            "pos_age_s": num(s.pos_age_s), "att_age_s": num(s.att_age_s), "clamped": bool(s.clamped)}


def calibration(stamp_s: float, k: CameraIntrinsics) -> dict:
    kk = [k.fx_px, 0.0, k.cx_px, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 1.0]
    return {"timestamp": stamp(stamp_s), "frame_id": DEPTH_FRAME_ID, "width": int(k.width_px), "height": int(k.height_px),
            "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": kk, "R": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "P": [k.fx_px, 0.0, k.cx_px, 0.0, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0]}


def jsonable(value: Any) -> Any:
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return num(value)
    if isinstance(value, np.ndarray):
        return nums(value) if value.dtype.kind == "f" else value.tolist()
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    return str(value)
