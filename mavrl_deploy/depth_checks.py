"""Is a depth frame usable? The checks every frame passes before the network sees it, and the verdict the
supervisor acts on (depth_invalid / depth_stale)."""

from __future__ import annotations

import math

import numpy as np

from mavrl_deploy.config import CameraConfig, SafetyConfig
from mavrl_deploy.depth import ground_in_range
from mavrl_deploy.records import CameraIntrinsics, DepthFrame, Phase, Telemetry

# The valid-pixel count looks at every DEPTH_SAMPLE_STRIDE-th row and column (848x480 -> 25k pixels, ~30 us).
DEPTH_SAMPLE_STRIDE = 4


# A frame's intrinsics may differ this much from the configured camera's (relative focal length; principal point
# as a fraction of the image size): a unit's own calibration against a template, not another mode or camera.
INTRINSICS_TOLERANCE = 0.05


def _intrinsics_problem(intr, expected, scales: tuple[int, ...]) -> str | None:
    """Why a frame's intrinsics are not the configured camera's (at one of the decimation `scales`), or None."""
    k = (intr.width_px, intr.height_px, intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px)
    if not all(isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v) for v in k):
        return f"intrinsics {k} are not all finite numbers"
    if min(intr.width_px, intr.height_px, intr.fx_px, intr.fy_px) <= 0:
        return f"intrinsics {k} have a non-positive size or focal length"
    if expected is None:
        return None
    tol = INTRINSICS_TOLERANCE
    for m in scales:
        if (abs(intr.width_px * m - expected.width_px) <= 4 * m and abs(intr.height_px * m - expected.height_px) <= 4 * m
                and abs(intr.fx_px * m - expected.fx_px) <= tol * expected.fx_px
                and abs(intr.fy_px * m - expected.fy_px) <= tol * expected.fy_px
                and abs(intr.cx_px * m - expected.cx_px) <= tol * expected.width_px
                and abs(intr.cy_px * m - expected.cy_px) <= tol * expected.height_px):
            return None
    at = "" if scales == (1,) else f" (or decimated by {', '.join(str(m) for m in scales if m != 1)})"
    return (f"{intr.width_px}x{intr.height_px} fx {intr.fx_px:.6g} fy {intr.fy_px:.6g} cx {intr.cx_px:.6g} "
            f"cy {intr.cy_px:.6g} is not the configured [camera] {expected.width_px}x{expected.height_px} fx "
            f"{expected.fx_px:.6g} fy {expected.fy_px:.6g} cx {expected.cx_px:.6g} cy {expected.cy_px:.6g}{at}")


def depth_frame_problem(frame, depth_min_m: float, depth_max_m: float, min_valid_fraction: float,
                        expected=None, scales: tuple[int, ...] = (1,)) -> str | None:
    """Why a DepthFrame cannot be flown on, or None if it can.

    Unusable: depth_mm not a 2-D uint16 z16 image (a float stream, NaN or not), intrinsics that are not finite
    and positive, an image not of its intrinsics' size or empty, intrinsics that are not the configured
    camera's (`expected`, a CameraIntrinsics, at one of the decimation factors `scales`; within
    INTRINSICS_TOLERANCE), or fewer than min_valid_fraction of its (sampled) pixels holding a depth within
    [depth_min_m, depth_max_m].
    Why the last: the network reads "no data" as far (depth.py's invalid = "far"), so a camera that returns
    all zeros (unplugged emitter, blinded, firmware fault) or only out-of-range values (a covered lens) would
    look like open space; a working D435i near the ground always sees some ground within range.
    """
    d = getattr(frame, "depth_mm", None)       # any object may arrive from a camera driver: checked here
    seq = getattr(frame, "seq", "?")
    if not isinstance(d, np.ndarray):
        return f"frame {seq}: depth_mm is a {type(d).__name__}, not an image"
    if d.dtype != np.uint16:
        bad = ""
        if d.dtype.kind in "fc":
            n = int(np.count_nonzero(~np.isfinite(d)))
            bad = f" with {n} non-finite pixels" if n else ""
        return f"frame {seq}: depth is {d.dtype}{bad}; expected uint16 z16 millimetres (0 = no data)"
    if d.ndim != 2:
        return f"frame {seq}: depth image {d.shape} is not 2-D"
    intr = getattr(frame, "intrinsics", None)
    if intr is None or not all(hasattr(intr, a) for a in ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px")):
        return f"frame {seq}: no camera intrinsics"
    problem = _intrinsics_problem(intr, None, scales)
    if problem is not None:
        return f"frame {seq}: {problem}"
    want = (intr.height_px, intr.width_px)
    if d.shape != want:
        return f"frame {seq}: depth image {d.shape}; expected {want} from its intrinsics"
    if d.size == 0:
        return f"frame {seq}: depth image {d.shape} is empty"
    problem = _intrinsics_problem(intr, expected, scales)
    if problem is not None:
        return f"frame {seq}: {problem}"
    if min_valid_fraction <= 0.0:
        return None
    sample = d[::DEPTH_SAMPLE_STRIDE, ::DEPTH_SAMPLE_STRIDE]
    lo = max(1, int(math.ceil(depth_min_m * 1000.0)))
    hi = int(math.floor(depth_max_m * 1000.0))
    valid = np.count_nonzero((sample >= lo) & (sample <= hi)) / sample.size
    if valid < min_valid_fraction:
        zeros = np.count_nonzero(sample == 0) / sample.size
        return (f"frame {seq}: {valid:.1%} of pixels hold a depth in [{depth_min_m}, {depth_max_m}] m "
                f"(limit {min_valid_fraction:.1%}; {zeros:.0%} no data): the camera sees nothing usable")
    return None


def depth_verdict(frame: DepthFrame, phase: Phase, telemetry: Telemetry | None, camera: CameraConfig,
                  safety: SafetyConfig, expected: CameraIntrinsics | None = None,
                  scales: tuple[int, ...] = (1,)) -> str | None:
    """Why a newly arrived frame cannot be flown on in `phase`, or None: the supervisor's `depth_problem` input.
    expected / scales: the configured camera's intrinsics and decimation factors (depth_frame_problem).

    On the ground, climbing and landing an empty view is normal (a camera a few cm above flat ground sees
    nothing in range): only the frame's format is checked there; its content while the policy flies (and
    brakes, to see it healthy again). No data is the truth, not a fault, when the view holds no ground to see:
    nose up in open space the ground leaves the range (the geometry is asked only about a frame short of
    valid pixels: most frames are not)."""
    frac = safety.depth_min_valid_fraction if phase in (Phase.AVOID, Phase.BRAKE) else 0.0
    problem = depth_frame_problem(frame, camera.depth_min_m, camera.depth_max_m, frac, expected, scales)
    if problem is not None and frac > 0.0 and telemetry is not None \
            and depth_frame_problem(frame, camera.depth_min_m, camera.depth_max_m, 0.0, expected, scales) is None \
            and not ground_in_range(telemetry.pos_enu_m, telemetry.q_enu_flu, camera):
        return None
    return problem
