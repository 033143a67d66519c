"""Raw z16 depth -> the network's 256x256 uint8 input: the ONE preprocessing used by training, sim,
flight and fine-tuning (numpy + OpenCV, and one compiled loop: area_kernel.py), plus the camera pose
from the body attitude and the optional gravity-aligned re-projection (docs/architecture.md, "Tilt").

The network's view is the training camera of the paper's reference code: a 256x256 pinhole with a
70 deg horizontal field, square pixels (`DepthPreprocessSpec.target_intrinsics`). Every source camera
is mapped onto that view through ITS OWN intrinsics, so a D435i frame (640x480 or 848x480) and the
training camera give the same picture of the same scene:

1. metres = z16 * depth_scale_m; 0 means "no data".
2. Invalid rule (decided here; training and flight share it through this function):
   invalid = "far" (default): no-data pixels read as the clip distance (255). Reasons: most no-data
   pixels, in the sim and on a D435i outdoors, are beyond range (sky, distant background) or stereo
   occlusion shadows, which are background next to a nearer edge, so "far" is the nearer truth; the
   reference pipeline's 0 = "near" turns open sky into a wall. invalid = "near" reproduces the
   reference (holes at 0). The model manifest records which one a model was trained with.
3. clip at DEPTH_CLIP_M (12 m) and scale to 0..255 (0 = at the camera, 255 = 12 m or farther).
4. crop to the network's field of view from the source intrinsics (fx, fy, cx, cy; RealSense pixel
   convention: integer coordinates are pixel centres) and resample to 256x256 by exact area
   averaging over the fractional crop (cv2.INTER_AREA's box filter, without its integer-grid
   rounding; a test pins it to cv2.resize(INTER_AREA) on aligned crops).
5. rows outside `valid_vfov_deg` are filled as invalid pixels in every source: a D435i sees only
   58.9 deg (848x480) or 64.1 deg (640x480) vertically, the 70 deg training camera more, so the
   network sees the common band (default 58 deg) from both and training matches flight.
"""

from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from mavrl_deploy.frames import matrix_to_quat, quat_from_euler_zyx, quat_normalize, quat_to_matrix
from mavrl_deploy.records import CameraIntrinsics

NET_SIZE_PX = 256
TRAIN_HFOV_DEG = 70.0
DEPTH_CLIP_M = 12.0
INVALID_RULES = ("far", "near")


@dataclass(frozen=True)
class DepthPreprocessSpec:
    """What preprocess_depth does; serialised into the model manifest (to_dict / from_dict)."""

    clip_m: float = DEPTH_CLIP_M            # depth clipped here and scaled so that clip_m -> 255
    size_px: int = NET_SIZE_PX              # network input is size_px x size_px
    hfov_deg: float = TRAIN_HFOV_DEG        # horizontal (= vertical, square pixels) field of the network view
    valid_vfov_deg: float = 58.0            # rows outside this vertical field read as invalid (D435i: 58.9 deg);
                                            # >= hfov_deg: no band
    invalid: str = "far"                    # "far": no-data -> clip_m (255); "near": no-data -> 0 (reference code)
    interpolation: str = "area"             # exact area averaging over the crop (the only mode)

    def __post_init__(self) -> None:
        _check_spec(self, "DepthPreprocessSpec")

    @property
    def target_intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_fov(self.size_px, self.size_px, self.hfov_deg)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: Any, where: str = "preprocessing") -> DepthPreprocessSpec:
        """Build from to_dict() output; raises ValueError naming `where` and the field."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected an object with the depth preprocessing fields, got {d!r}")
        fields = DepthPreprocessSpec.__dataclass_fields__
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ValueError(f"{where}: unknown field '{unknown[0]}'; expected only " + ", ".join(fields))
        kwargs = {}
        for name, value in d.items():
            typ = {"clip_m": float, "size_px": int, "hfov_deg": float, "valid_vfov_deg": float,
                   "invalid": str, "interpolation": str}[name]
            ok = isinstance(value, str) if typ is str else (
                not isinstance(value, bool) and isinstance(value, (int, float) if typ is float else int))
            if not ok:
                raise ValueError(f"{where}: field '{name}' = {value!r}; expected a {typ.__name__}")
            kwargs[name] = typ(value)
        try:
            return DepthPreprocessSpec(**kwargs)
        except ValueError as exc:
            raise ValueError(str(exc).replace("DepthPreprocessSpec", where, 1)) from None


def _check_spec(s: DepthPreprocessSpec, where: str) -> None:
    if not (0.5 <= s.clip_m <= 100.0):
        raise ValueError(f"{where}: field 'clip_m' = {s.clip_m!r}; expected a distance in [0.5, 100] m")
    if not (16 <= s.size_px <= 2048):
        raise ValueError(f"{where}: field 'size_px' = {s.size_px!r}; expected [16, 2048]")
    if not (10.0 <= s.hfov_deg <= 170.0):
        raise ValueError(f"{where}: field 'hfov_deg' = {s.hfov_deg!r}; expected [10, 170] deg")
    if not (1.0 <= s.valid_vfov_deg <= 179.0):
        raise ValueError(f"{where}: field 'valid_vfov_deg' = {s.valid_vfov_deg!r}; expected [1, 179] deg")
    if s.invalid not in INVALID_RULES:
        raise ValueError(f"{where}: field 'invalid' = {s.invalid!r}; expected one of {INVALID_RULES}")
    if s.interpolation != "area":
        raise ValueError(f"{where}: field 'interpolation' = {s.interpolation!r}; expected 'area'")


DEFAULT_SPEC = DepthPreprocessSpec()


# --- the preprocessing -----------------------------------------------------------------------


def _fill_value(spec: DepthPreprocessSpec) -> float:
    return 255.0 if spec.invalid == "far" else 0.0


def _cv2_into(result: np.ndarray, dst: np.ndarray) -> None:
    # OpenCV writes into dst when its shape and type fit and returns it; otherwise it returns a new array
    if result is not dst:
        dst[...] = result


def _to_u8(d: np.ndarray, depth_scale_m: float, spec: DepthPreprocessSpec, out: np.ndarray | None = None) -> np.ndarray:
    """z16 (..., W) -> rounded 0..255 with the clip and invalid rule: cv2's saturating scale (the
    saturation at 255 is the clip), ~10x faster than a numpy table lookup on uint16 indices."""
    flat = d.reshape(-1, d.shape[-1])
    out = np.empty(d.shape, dtype=np.uint8) if out is None else out
    out2 = out.reshape(flat.shape)
    _cv2_into(cv2.convertScaleAbs(flat, out2, depth_scale_m * 255.0 / spec.clip_m), out2)
    if spec.invalid == "far":
        mask = _scratch("mask", flat.shape, np.uint8)
        _cv2_into(cv2.compare(flat, 0, cv2.CMP_EQ, mask), mask)
        _cv2_into(cv2.bitwise_or(out2, mask, out2), out2)
    return out


@lru_cache(maxsize=16)
def _lut(depth_scale_m: float, spec: DepthPreprocessSpec) -> np.ndarray:
    """z16 -> 0..255 float32 for every possible raw value (invalid rule and clip included)."""
    m = np.arange(65536, dtype=np.float64) * depth_scale_m
    v = np.minimum(m, spec.clip_m) * (255.0 / spec.clip_m)
    v[0] = _fill_value(spec)
    v = v.astype(np.float32)
    v.setflags(write=False)
    return v


_THREAD = threading.local()


def _scratch(name: str, shape: tuple, dtype) -> np.ndarray:
    """A per-thread buffer reused call after call: on the sim VMs a fresh megabyte costs ~1 ms of page faults."""
    bufs = getattr(_THREAD, "bufs", None)
    if bufs is None:
        bufs = _THREAD.bufs = {}
    key = (name, shape, np.dtype(dtype).str)
    buf = bufs.get(key)
    if buf is None:
        buf = bufs[key] = np.empty(shape, dtype=dtype)
    return buf


def _edges_px(n_target: int, c_t: float, f_t: float, c_s: float, f_s: float) -> np.ndarray:
    """Source pixel-edge coordinates of the n_target + 1 target pixel edges along one axis.

    Pixel i spans edge coordinates [i, i + 1] (its centre, pixel coordinate i, sits at edge i + 0.5).
    """
    tan = (np.arange(n_target + 1, dtype=np.float64) - 0.5 - c_t) / f_t
    return c_s + f_s * tan + 0.5


def _band_weights(spec: DepthPreprocessSpec) -> np.ndarray:
    """Per target row, the share of its vertical extent inside +-valid_vfov/2 (square target pixels);
    all ones when valid_vfov_deg >= hfov_deg (no band: the whole network view is used)."""
    if spec.valid_vfov_deg >= spec.hfov_deg:
        return np.ones(spec.size_px)
    t = spec.target_intrinsics
    tan = (np.arange(spec.size_px + 1, dtype=np.float64) - 0.5 - t.cy_px) / t.fy_px
    half = math.tan(math.radians(spec.valid_vfov_deg) / 2.0)
    inside = np.clip(np.minimum(tan[1:], half) - np.maximum(tan[:-1], -half), 0.0, None)
    return inside / np.diff(tan)


class _Plan:
    """Everything about mapping one source camera onto the network view that does not depend on the frame."""

    def __init__(self, intrinsics: CameraIntrinsics, spec: DepthPreprocessSpec):
        t = spec.target_intrinsics
        n, w, h = spec.size_px, intrinsics.width_px, intrinsics.height_px
        ex = _edges_px(n, t.cx_px, t.fx_px, intrinsics.cx_px, intrinsics.fx_px)
        ey = _edges_px(n, t.cy_px, t.fy_px, intrinsics.cy_px, intrinsics.fy_px)
        grid = np.arange(n + 1)
        self.identity = (w == n and h == n and np.allclose(ex, grid, atol=1e-9) and np.allclose(ey, grid, atol=1e-9))
        fill = _fill_value(spec)
        self.band = _band_weights(spec)
        exc, eyc = np.clip(ex, 0.0, float(w)), np.clip(ey, 0.0, float(h))
        self.ix = np.minimum(exc.astype(np.int64), w - 1)
        self.iy = np.minimum(eyc.astype(np.int64), h - 1)
        self.fx, self.fy = exc - self.ix, (eyc - self.iy)[:, None]
        area = np.diff(ey)[:, None] * np.diff(ex)[None, :]
        covered = np.diff(eyc)[:, None] * np.diff(exc)[None, :]
        wb = self.band[:, None]
        # value = (box / area + fill * uncovered / area) * band + fill * (1 - band) = box * scale + offset
        self.scale = wb / area
        self.offset = fill * ((area - covered) / area * wb + (1.0 - wb))


@lru_cache(maxsize=32)
def _plan(intrinsics: CameraIntrinsics, spec: DepthPreprocessSpec) -> _Plan:
    return _Plan(intrinsics, spec)


def _check_depth(depth_mm: np.ndarray, intrinsics: CameraIntrinsics, batched: bool) -> np.ndarray:
    d = np.asarray(depth_mm)
    want = (intrinsics.height_px, intrinsics.width_px)
    name = "preprocess_depth_batch" if batched else "preprocess_depth"
    if d.dtype != np.uint16:
        raise ValueError(f"{name}: depth_mm dtype {d.dtype}; expected uint16 z16 (0 = no data)")
    k = (intrinsics.width_px, intrinsics.height_px, intrinsics.fx_px, intrinsics.fy_px, intrinsics.cx_px,
         intrinsics.cy_px)
    if not (all(math.isfinite(v) for v in k) and min(k[:4]) > 0):
        raise ValueError(f"{name}: intrinsics {k} are not finite with a positive size and focal length")
    if (batched and (d.ndim != 3 or d.shape[1:] != want)) or (not batched and d.shape != want):
        shape = f"(B, {want[0]}, {want[1]})" if batched else str(want)
        raise ValueError(f"{name}: depth_mm shape {d.shape}; expected {shape} from the intrinsics "
                         f"{intrinsics.width_px}x{intrinsics.height_px}")
    return np.ascontiguousarray(d)


def preprocess_depth_batch(depth_mm: np.ndarray, intrinsics: CameraIntrinsics, depth_scale_m: float = 0.001,
                           spec: DepthPreprocessSpec = DEFAULT_SPEC, out: np.ndarray | None = None) -> np.ndarray:
    """(B, H, W) uint16 z16 -> (B, size, size) uint8 network input (see the module docstring).

    out: an optional (B, size, size) uint8 C-contiguous array to write into (and return)."""
    d = _check_depth(depth_mm, intrinsics, batched=True)
    if not (depth_scale_m > 0.0):
        raise ValueError(f"preprocess_depth: depth_scale_m = {depth_scale_m!r}; expected > 0 (D435i: 0.001)")
    n = spec.size_px
    if out is None:
        out = np.empty((d.shape[0], n, n), dtype=np.uint8)
    elif out.shape != (d.shape[0], n, n) or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ValueError(f"preprocess_depth_batch: out {out.dtype} {out.shape}; expected C-contiguous uint8 "
                         f"{(d.shape[0], n, n)}")
    plan = _plan(intrinsics, spec)
    fill = _fill_value(spec)
    lut = _lut(float(depth_scale_m), spec)
    if plan.identity:
        # The training camera itself: no resampling (the training env's hot path).
        _to_u8(d, float(depth_scale_m), spec, out)
        out[:, plan.band <= 0.0, :] = np.uint8(fill)
        part = np.flatnonzero((plan.band > 0.0) & (plan.band < 1.0))
        if part.size:
            w = plan.band[part, None]
            out[:, part, :] = np.rint(lut[d[:, part, :]] * w + fill * (1.0 - w)).astype(np.uint8)
        return out
    from mavrl_deploy.area_kernel import area_resample  # numba: imported (and compiled) on first use

    h, w = d.shape[1:]
    integral = _scratch("integral", (h + 1, w + 1), np.float64)
    corners = _scratch("corners", (n + 1, n + 1), np.float64)
    for i in range(d.shape[0]):
        area_resample(d[i], lut, plan.iy, plan.fy, plan.ix, plan.fx, plan.scale, plan.offset, integral, corners, out[i])
    return out


def warm_up() -> None:
    """Compile the area kernel (or load numba's cached build: ~1 s, then ~0.1 s) before the first real frame."""
    cam = CameraIntrinsics.from_fov(64, 48, 87.0)       # any camera that is not the network view itself
    preprocess_depth(np.zeros((cam.height_px, cam.width_px), np.uint16), cam)


def preprocess_depth(depth_mm: np.ndarray, intrinsics: CameraIntrinsics, depth_scale_m: float = 0.001,
                     spec: DepthPreprocessSpec = DEFAULT_SPEC) -> np.ndarray:
    """(H, W) uint16 z16 (0 = no data) -> (size, size) uint8 network input (see the module docstring)."""
    d = _check_depth(depth_mm, intrinsics, batched=False)
    return preprocess_depth_batch(d[None], intrinsics, depth_scale_m, spec)[0]


# --- camera pose and gravity-aligned re-projection -------------------------------------------

# Columns: the optical frame's axes (x right, y down, z forward) in the camera link frame (x forward,
# y left, z up; REP-103 camera_link).
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_pose(pos_enu_m: np.ndarray, q_enu_flu: np.ndarray, position_body_m, rpy_body_deg) -> tuple[np.ndarray, np.ndarray]:
    """Camera optical-frame pose in the world from the body pose and the mount (CameraConfig).

    position_body_m: camera origin in body FLU; rpy_body_deg: the camera link (x forward) in body FLU,
    z-y'-x'' angles, +pitch tilts the view down. Returns (cam_pos_enu_m (3,), q_enu_cam (4,) w,x,y,z),
    q_enu_cam rotating optical-frame vectors (x right, y down, z forward) into world ENU.
    """
    r_enu_flu = quat_to_matrix(np.asarray(q_enu_flu, dtype=float))
    roll, pitch, yaw = (math.radians(a) for a in rpy_body_deg)
    r_flu_link = quat_to_matrix(quat_from_euler_zyx(roll, pitch, yaw))
    cam_pos = np.asarray(pos_enu_m, dtype=float) + r_enu_flu @ np.asarray(position_body_m, dtype=float)
    return cam_pos, matrix_to_quat(r_enu_flu @ r_flu_link @ R_LINK_OPTICAL)


def ground_in_range(pos_enu_m, q_enu_flu, cam) -> bool:
    """Whether flat ground at z = 0 lies within cam.depth_min_m..depth_max_m somewhere in the image (cam: CameraConfig).

    A working depth camera always returns some in-range pixels when this holds; when it does not (nose up in
    open space, the ground beyond the range) an image with no data is a true picture of open space, not a
    fault (safety.depth_frame_problem's content check). Samples a 9 x 9 grid of pixels, depth along the axis.
    Only the world z row of the camera's rotation matters, so the mount's part is cached (a per-frame check).
    """
    rays_flu = _ground_rays_flu(cam.width_px, cam.height_px, cam.cx_px, cam.cy_px, cam.fx_px, cam.fy_px,
                                tuple(cam.rpy_body_deg))
    w, x, y, z = quat_normalize(np.asarray(q_enu_flu, dtype=float)).tolist()
    z_row_enu_flu = np.array([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)])
    height_m = float(np.asarray(pos_enu_m, dtype=float)[2] + z_row_enu_flu @ np.asarray(cam.position_body_m, dtype=float))
    if height_m <= 0.0:
        return True
    down_enu = z_row_enu_flu @ rays_flu                  # world z change per metre of depth, per ray
    with np.errstate(divide="ignore"):
        depth_m = np.where(down_enu < 0.0, height_m / -down_enu, np.inf)
    return bool(np.any((depth_m >= cam.depth_min_m) & (depth_m <= cam.depth_max_m)))


@lru_cache(maxsize=8)
def _ground_rays_flu(width_px: int, height_px: int, cx_px: float, cy_px: float, fx_px: float, fy_px: float,
                     rpy_body_deg: tuple[float, float, float]) -> np.ndarray:
    """(3, 81) the 9 x 9 grid's rays (unit depth along the optical axis) in body FLU, for ground_in_range."""
    u = (np.linspace(0.0, width_px - 1.0, 9) - cx_px) / fx_px
    v = (np.linspace(0.0, height_px - 1.0, 9) - cy_px) / fy_px
    uu, vv = np.meshgrid(u, v)
    rays_cam = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])      # optical frame, unit depth
    roll, pitch, yaw = (math.radians(a) for a in rpy_body_deg)
    rays = quat_to_matrix(quat_from_euler_zyx(roll, pitch, yaw)) @ R_LINK_OPTICAL @ rays_cam
    rays.setflags(write=False)
    return rays


def level_rotation(q_enu_cam: np.ndarray) -> np.ndarray:
    """R_enu_level (3x3): the gravity-aligned optical frame with the camera's heading (no roll/pitch)."""
    r = quat_to_matrix(np.asarray(q_enu_cam, dtype=float))
    fwd = np.array([r[0, 2], r[1, 2], 0.0])
    n = np.linalg.norm(fwd)
    if n < 1e-6:
        raise ValueError("level_rotation: the camera looks straight up or down; no heading to level to")
    z = fwd / n
    y = np.array([0.0, 0.0, -1.0])
    return np.column_stack([np.cross(y, z), y, z])


def relevel_depth(depth_mm: np.ndarray, intrinsics: CameraIntrinsics, q_enu_cam: np.ndarray,
                  depth_scale_m: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """Re-project a tilted depth frame into a level virtual camera at the same optical centre.

    A pure rotation maps pixels independently of depth, so each virtual pixel looks up the source
    pixel on its ray (nearest neighbour) and re-expresses that measured 3-D point's depth along the
    virtual optical axis: exact up to half a pixel of resampling, with 0 (no data) where the virtual
    view leaves the source's field. Returns (depth_mm (H, W) uint16, q_enu_level (4,)); the virtual
    camera has the source's intrinsics. Feed the result to preprocess_depth as usual.

    How (~1.5 ms for 848x480, so the depth worker can do it at the camera rate): the pixel mapping of a
    rotation is the homography K R K^-1 (cv2.warpPerspective, nearest, 0 outside the source), and the new
    depth of the point seen at source pixel (u, v) is its depth times the level axis' component of that
    pixel's ray, a factor linear in the normalised (x, y): computed in the source frame, then warped along.
    Valid for tilts below 90 deg minus half the vertical field (the level view stays in front of the camera).
    """
    d = np.asarray(depth_mm)
    if d.dtype != np.uint16 or d.shape != (intrinsics.height_px, intrinsics.width_px):
        raise ValueError(f"relevel_depth: depth_mm {d.dtype} {d.shape}; expected uint16 "
                         f"({intrinsics.height_px}, {intrinsics.width_px})")
    r_cam = quat_to_matrix(np.asarray(q_enu_cam, dtype=float))
    r_lvl = level_rotation(q_enu_cam)
    m_cam_lvl = r_cam.T @ r_lvl                     # level-frame vectors -> source camera frame
    h, w = d.shape
    k = np.array([[intrinsics.fx_px, 0.0, intrinsics.cx_px], [0.0, intrinsics.fy_px, intrinsics.cy_px], [0.0, 0.0, 1.0]])
    hom = k @ m_cam_lvl @ np.linalg.inv(k)          # level pixel -> source pixel (homogeneous)
    xs = ((np.arange(w) - intrinsics.cx_px) / intrinsics.fx_px).astype(np.float32)
    ys = ((np.arange(h) - intrinsics.cy_px) / intrinsics.fy_px).astype(np.float32)
    m = m_cam_lvl.T[2]                              # the level optical axis in the source frame
    factor = (np.float32(m[0]) * xs)[None, :] + (np.float32(m[1]) * ys + np.float32(m[2]))[:, None]
    z = d.astype(np.float32)
    z *= factor                                     # 0 stays 0 (no data); behind the level axis goes negative
    out = cv2.warpPerspective(z, hom, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    np.rint(out, out=out)
    np.clip(out, 0.0, 65535.0, out=out)
    return out.astype(np.uint16), matrix_to_quat(r_lvl)
