"""Typed records passed between stages of the data path (docs/architecture.md), and camera intrinsics.

Every field names its frame and unit. Records are immutable; arrays inside them are not copied,
so producers must not mutate an array after handing it over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth image (optical frame: x right, y down, z forward)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width_px / (2.0 * self.fx_px)))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height_px / (2.0 * self.fy_px)))

    @staticmethod
    def from_fov(width_px: int, height_px: int, hfov_deg: float) -> CameraIntrinsics:
        """Square pixels, centred principal point."""
        f = width_px / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
        return CameraIntrinsics(width_px, height_px, f, f, width_px / 2.0, height_px / 2.0)

    @staticmethod
    def from_config(cam) -> CameraIntrinsics:  # cam: mavrl_deploy.config.CameraConfig
        return CameraIntrinsics(cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px)


# The camera the network was trained with (paper's reference code: 256x256, 70 deg FOV).
TRAINING_CAMERA = CameraIntrinsics.from_fov(256, 256, 70.0)
# Typical Intel RealSense D435i depth intrinsics (each unit differs: read yours from the device).
D435I_848X480 = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
D435I_640X480 = CameraIntrinsics(640, 480, 383.0, 383.0, 320.0, 240.0)


@dataclass(frozen=True)
class DepthFrame:
    """One depth image as the sensor gives it: z16 millimetres, 0 = no data."""

    depth_mm: np.ndarray          # (height, width) uint16
    stamp_s: float                # exposure time on the flight clock
    seq: int                      # frame sequence number; gaps reveal drops
    intrinsics: CameraIntrinsics
    arrival_s: float = math.nan   # when it reached us on the flight clock (sensors/stamps.py); nan: not yet known


@dataclass(frozen=True)
class PolicyAction:
    """The policy's command (docs/architecture.md): heading-frame acceleration and yaw rate, physical units."""

    accel_heading_m_s2: np.ndarray  # (3,) heading frame (yaw-only FLU): forward, left, up
    yaw_rate_rad_s: float           # + counter-clockwise seen from above (ENU)


@dataclass(frozen=True)
class RateThrustCommand:
    """The MPC's command: FRD body rates and thrust 0..1 (SET_ATTITUDE_TARGET type_mask 128 carries it as is;
    the flight loop's default attitude setpoint integrates the rates first, `attitude_target.py`)."""

    rates_frd_rad_s: np.ndarray     # (3,) roll, pitch, yaw rate in body FRD
    thrust_norm: float              # collective thrust normalised 0..1 (hover = airframe.hover_thrust)
    stamp_s: float = 0.0
