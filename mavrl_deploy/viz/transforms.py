"""The flight's transform tree as foxglove.FrameTransforms: world (ENU) -> body (FLU) -> camera (link) -> optical.

The camera link and optical frames follow REP-103 (link x forward, y left, z up; optical x right, y down,
z forward); the depth images carry the optical frame's id, so Foxglove's 3D panel projects them from there.
Quaternions are (w, x, y, z) in our code; foxglove.Quaternion takes them by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.depth import R_LINK_OPTICAL
from mavrl_deploy.flightlog.schemas import DEPTH_FRAME_ID, POSE_FRAME_ID
from mavrl_deploy.frames import matrix_to_quat, quat_from_euler_zyx

WORLD_FRAME = POSE_FRAME_ID
BODY_FRAME = "body"
CAMERA_FRAME = "camera"
OPTICAL_FRAME = DEPTH_FRAME_ID
TF_SCHEMA = "foxglove.FrameTransforms"


@dataclass(frozen=True)
class Transform:
    """child frame's pose in the parent frame: p_parent = R(q) p_child + translation."""

    parent: str
    child: str
    translation_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]


def camera_mount(position_body_m, rpy_body_deg) -> tuple[Transform, Transform]:
    """(body -> camera link, camera link -> optical) from CameraConfig's mount (rpy: z-y'-x'', +pitch = down)."""
    roll, pitch, yaw = (math.radians(a) for a in rpy_body_deg)
    q_flu_link = quat_from_euler_zyx(roll, pitch, yaw)
    q_link_optical = matrix_to_quat(R_LINK_OPTICAL)
    return (Transform(BODY_FRAME, CAMERA_FRAME, tuple(float(x) for x in position_body_m), tuple(float(x) for x in q_flu_link)),
            Transform(CAMERA_FRAME, OPTICAL_FRAME, (0.0, 0.0, 0.0), tuple(float(x) for x in q_link_optical)))


def body_transform(pos_enu_m, q_enu_flu) -> Transform | None:
    """world -> body from a pose, or None while the pose is not finite (no position fix yet)."""
    p, q = np.asarray(pos_enu_m, dtype=float), np.asarray(q_enu_flu, dtype=float)
    if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return None
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        return None
    return Transform(WORLD_FRAME, BODY_FRAME, tuple(float(x) for x in p), tuple(float(x) / norm for x in q))


def encode_transforms(stamp_s: float, transforms: list[Transform]) -> bytes:
    """foxglove.FrameTransforms (protobuf) with every transform stamped stamp_s (flight clock)."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    ts = _timestamp(stamp_s)
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id=t.parent, child_frame_id=t.child,
                       translation=Vector3(x=t.translation_m[0], y=t.translation_m[1], z=t.translation_m[2]),
                       rotation=Quaternion(x=t.q_wxyz[1], y=t.q_wxyz[2], z=t.q_wxyz[3], w=t.q_wxyz[0]))
        for t in transforms]).encode()


def _timestamp(stamp_s: float):
    from foxglove.messages import Timestamp

    t = max(float(stamp_s), 0.0) if math.isfinite(stamp_s) else 0.0
    sec = int(t)
    return Timestamp(sec=sec, nsec=min(int(round((t - sec) * 1e9)), 999_999_999))
