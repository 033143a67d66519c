"""The classical baseline: straight-line motion primitives scored on the same preprocessed depth image as the policy.

Each policy period (0.1 s) the planner reads the network's input image (mavrl_deploy.depth: 256 x 256 uint8,
12 m clip -> 255, 70 deg square field, no-data -> far), keeps the pixels within `band_m` of the flight level
(their height from the pixel's row and depth), and turns every column into an obstacle point in the heading
frame. A primitive is a straight line at bearing phi inside the field of view; its free length is how far
the drone's disc, inflated by `inflate_m`, can go along it before touching a point. The chosen primitive
minimises  w_goal |phi - phi_goal| + w_prev |phi - phi_prev| - w_free min(L, L_cap) / L_cap  over those at
least `min_free_m` long (none: brake and turn to the freest one). The command is the MAVRL action itself
(heading-frame acceleration + yaw rate, within act_max), so it goes through the same MPC as the policy:
a = k_v (v_cmd - v), v_cmd at bearing phi with the speed that stops `stop_margin_m` short of the free
length at `brake_m_s2` (capped at `cruise_m_s`), altitude held on the goal's, yaw rate k_psi phi.

`ReactivePolicy` is the flight loop's Policy port (mavrl_deploy/flight/ports.py: depth_spec, reset, step ->
PolicyStep, has_decoder, no frame encoder), so `mavrl_deploy.dryrun.fly_lockstep` flies it as it flies the ONNX model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.frames import wrap_angle
from mavrl_deploy.records import PolicyAction

ACT_MAX = np.array([4.0, 4.0, 1.0, 0.6])  # = learning.actor_critic.ACT_MAX (m/s^2 x3, rad/s): the same action box


@dataclass(frozen=True)
class ReactiveConfig:
    """Motion-primitive planner constants (our choice, tuned on seeds outside the benchmark's range)."""

    n_primitives: int = 29  # bearings spread over the field of view (2.5 deg apart over 70 deg)
    band_m: float = 0.6  # pixels within this height of the camera are in the flight corridor
    inflate_m: float = 0.55  # drone half-width (0.2 m) + margin for the lateral error of a straight primitive
    min_free_m: float = 1.5  # shorter primitives are not flyable
    free_cap_m: float = 8.0  # free length beyond this scores the same
    w_goal: float = 1.0  # per rad of bearing away from the goal
    w_prev: float = 0.3  # per rad of change from the previous choice (hysteresis)
    w_free: float = 0.8  # for a primitive free up to free_cap_m
    cruise_m_s: float = 2.0  # about the MAVRL policy's mean speed
    brake_m_s2: float = 2.0  # v = sqrt(2 a (L - margin)): can stop before the obstacle
    stop_margin_m: float = 1.0
    k_v: float = 1.5  # 1/s: velocity error -> acceleration
    k_z: float = 1.0  # 1/s on the altitude error, and on v_z
    k_psi: float = 1.5  # 1/s: bearing of the chosen primitive -> yaw rate


def column_obstacles(depth_u8: np.ndarray, clip_m: float, hfov_deg: float, band_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per image column, the nearest depth (m) among pixels within band_m of the camera height, and the
    column's bearing in the heading frame (rad, + left). Columns with nothing in the band read clip_m."""
    d = np.asarray(depth_u8, dtype=np.float32) * (clip_m / 255.0)
    h, w = d.shape
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2.0)
    rows = (np.arange(h, dtype=np.float32) + 0.5 - 0.5 * h) / f  # down is + in the image
    height = -rows[:, None] * d
    near = (np.abs(height) < band_m) & (d < clip_m * 0.999)
    col_min = np.where(near, d, clip_m).min(axis=0)
    bearing = -np.arctan((np.arange(w, dtype=np.float64) + 0.5 - 0.5 * w) / f)  # image right = heading-frame right (-)
    return col_min.astype(np.float64), bearing


def primitive_free_length(col_depth_m: np.ndarray, col_bearing_rad: np.ndarray, phis: np.ndarray, inflate_m: float,
                          clip_m: float) -> np.ndarray:
    """Free length (m) along each bearing phi of a disc of radius inflate_m among the column points
    (forward = depth, left = -depth tan(theta) = depth tan(bearing))."""
    obst = col_depth_m < clip_m * 0.999
    if not obst.any():
        return np.full(len(phis), clip_m)
    x = col_depth_m[obst]
    y = x * np.tan(col_bearing_rad[obst])
    c, s = np.cos(phis)[:, None], np.sin(phis)[:, None]
    along = c * x[None, :] + s * y[None, :]
    lateral = np.abs(-s * x[None, :] + c * y[None, :])
    hit = (lateral < inflate_m) & (along > 0.0)
    reach = along - np.sqrt(np.maximum(inflate_m ** 2 - lateral ** 2, 0.0))
    return np.where(hit, reach, clip_m).min(axis=1).clip(0.0, clip_m)


def plan(depth_u8: np.ndarray, x_t: np.ndarray, cfg: ReactiveConfig, clip_m: float, hfov_deg: float,
         prev_dir_world_rad: float | None) -> tuple[np.ndarray, float, float, float]:
    """(accel heading m/s^2 (3,), yaw rate rad/s, chosen direction in the world (rad), its free length m)."""
    x = np.asarray(x_t, dtype=np.float64)
    v_hor, beta, d_z, v_z, chi, psi = x[1], x[2], x[3], x[4], x[5], x[6]
    half = math.radians(hfov_deg) / 2.0
    phis = np.linspace(-half, half, cfg.n_primitives)
    col_d, col_b = column_obstacles(depth_u8, clip_m, hfov_deg, cfg.band_m)
    free = primitive_free_length(col_d, col_b, phis, cfg.inflate_m, clip_m)
    phi_goal = float(wrap_angle(beta - psi))
    cost = cfg.w_goal * np.abs(phis - phi_goal) - cfg.w_free * np.minimum(free, cfg.free_cap_m) / cfg.free_cap_m
    if prev_dir_world_rad is not None:
        cost = cost + cfg.w_prev * np.abs(wrap_angle(phis + psi - prev_dir_world_rad))
    ok = free >= cfg.min_free_m
    if ok.any():
        k = int(np.argmin(np.where(ok, cost, np.inf)))
        speed = min(cfg.cruise_m_s, math.sqrt(2.0 * cfg.brake_m_s2 * max(free[k] - cfg.stop_margin_m, 0.0)))
    else:  # boxed in: stop and turn toward the freest bearing
        k = int(np.argmax(free))
        speed = 0.0
    phi = float(phis[k])
    v_cmd = speed * np.array([math.cos(phi), math.sin(phi)])
    v_now = v_hor * np.array([math.cos(chi), math.sin(chi)])
    a_xy = cfg.k_v * (v_cmd - v_now)
    a_xy = np.clip(a_xy, -ACT_MAX[:2], ACT_MAX[:2])
    a_z = float(np.clip(cfg.k_z * d_z - cfg.k_z * v_z, -ACT_MAX[2], ACT_MAX[2]))
    yaw_rate = float(np.clip(cfg.k_psi * phi, -ACT_MAX[3], ACT_MAX[3]))
    return np.array([a_xy[0], a_xy[1], a_z]), yaw_rate, float(wrap_angle(phi + psi)), float(free[k])


class ReactivePlanner:
    """The planner with its one piece of state (the previous choice, for hysteresis); batch-free, pure numpy."""

    def __init__(self, cfg: ReactiveConfig | None = None, clip_m: float = 12.0, hfov_deg: float = 70.0):
        self.cfg = cfg or ReactiveConfig()
        self.clip_m, self.hfov_deg = float(clip_m), float(hfov_deg)
        self._prev: float | None = None

    def reset(self) -> None:
        self._prev = None

    def act(self, depth_u8: np.ndarray, x_t: np.ndarray) -> tuple[np.ndarray, float]:
        """(accel heading (3,) m/s^2, yaw rate rad/s) for one image and x_t."""
        a, r, self._prev, _ = plan(depth_u8, x_t, self.cfg, self.clip_m, self.hfov_deg, self._prev)
        return a, r


class ReactivePolicy:
    """The flight loop's Policy port (flight/ports.py) around ReactivePlanner: step(depth_u8, x_t) -> PolicyStep.

    step never raises on a well-formed input and returns finite actions within act_max; z_t / z_vae are zeros
    (there is no latent), has_decoder is False so the loop never asks for reconstructions.
    """

    model_dir = "reactive"
    manifest = None         # no trained model: nothing for model_fit to check
    has_decoder = False

    def __init__(self, cfg: ReactiveConfig | None = None):
        from mavrl_deploy.depth import DEFAULT_SPEC

        self._spec = DEFAULT_SPEC
        self.planner = ReactivePlanner(cfg, clip_m=DEFAULT_SPEC.clip_m, hfov_deg=DEFAULT_SPEC.hfov_deg)

    @property
    def depth_spec(self):  # -> mavrl_deploy.depth.DepthPreprocessSpec
        return self._spec

    def reset(self) -> None:
        self.planner.reset()

    def step(self, depth_u8: np.ndarray, x_t: np.ndarray):  # -> mavrl_deploy.policy.PolicyStep
        from mavrl_deploy.policy import PolicyInputError, PolicyStep

        size = self._spec.size_px
        if not isinstance(depth_u8, np.ndarray) or depth_u8.dtype != np.uint8 or depth_u8.shape != (size, size):
            raise PolicyInputError(f"reactive.step: depth_u8 must be uint8[{size}, {size}] from mavrl_deploy.depth")
        x = np.asarray(x_t, dtype=np.float64)
        if x.shape != (7,) or not np.isfinite(x).all():
            raise PolicyInputError(f"reactive.step: x_t must be 7 finite numbers (observation.compute_x_t), got {x!r}")
        a, r = self.planner.act(depth_u8, x)
        raw = np.clip(np.concatenate([a, [r]]) / ACT_MAX, -1.0, 1.0).astype(np.float32)
        return PolicyStep(PolicyAction(accel_heading_m_s2=a, yaw_rate_rad_s=r), raw, np.zeros(256, np.float32),
                          np.zeros(64, np.float32))

    @property
    def frame_encoder(self) -> None:
        """No encoder: the flight loop steps the planner on the image (step)."""
        return None

    def step_encoded(self, z_vae: np.ndarray, x_t: np.ndarray):
        from mavrl_deploy.policy import PolicyInputError

        raise PolicyInputError("reactive.step_encoded: the reactive planner has no latent; step() takes the image "
                               "(frame_encoder is None)")

    def prime(self) -> bool:
        """Nothing to warm: the planner has no graphs."""
        return False

    def reconstruct(self, z_t: np.ndarray):
        from mavrl_deploy.policy import PolicyLoadError

        raise PolicyLoadError("the reactive planner has no decoder")
