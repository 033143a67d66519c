"""The proximity guard: an independent check below the network, from the raw depth frame (like PX4's collision
prevention, CP_DIST): nothing may lie inside the braking envelope along the commanded velocity.

The network is otherwise the only thing between depth and a collision, and it sees a 256x256 crop in which a
pole a few centimetres across is a pixel or two, and where "no data" reads as far. The guard works on the raw
frame's points instead (every `stride`-th pixel, back-projected with the intrinsics and the camera's pose at
exposure), in world ENU:

- the corridor: the horizontal ray from the vehicle along the commanded velocity, `radius_m + margin_m` wide on
  each side and as high above and below; the nearest valid point in it ahead is the obstacle distance;
- the unknown: a no-data pixel whose ray would meet flat ground (z = 0) within the camera's range should have
  seen that ground. When most of the expected ground in the corridor from some distance on is missing, something
  without a stereo return (a textureless wall) stands there: the obstacle distance is the first such distance,
  and the region stays where it was found while nothing contradicts it (closer up, the wall hides all the
  ground in view).
  Rays that meet no ground within range (level or up, beyond the range) stay free, as before: no data there is
  the truth, open space. And when the flight direction's window is mostly no data now but held valid points a
  moment ago (within memory_s), those points still count: they were not beyond range then.
- the envelope: at speed v the vehicle stops within v * latency_s + v^2 / (2 decel_m_s2); it may approach a free
  distance f (obstacle distance minus radius and margin) no faster than
  v_max(f) = decel * (-latency + sqrt(latency^2 + 2 f / decel)).
- guidance (PX4's CP_GUIDE_ANG): when the flight direction is capped by returned points (now or a moment
  ago, never by a no-data region), directions up to guide_angle_deg either side are tried; the freest (the
  highest cap, the nearest to the commanded one among equals), when freer by GUIDE_GAIN_M_S, is where the
  action is turned. Without it a policy that keeps pushing toward a trunk beside its path and a guard that
  keeps stopping it would hover there until the mission times out.
`ProximityGuard.check` returns the speed cap along the flight direction, the guided direction if any, and, when
neither capping nor turning can be met (already inside the margin, or faster than the cap by more than
BRAKE_EXCESS_M_S), a reason to brake: the flight loop limits the policy's action with the first two and hands
the third to the supervisor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.frames import quat_to_matrix

# About this many pixels of a frame are looked at (the stride follows from the frame's size).
SAMPLE_PIXELS = 3000
# Below this commanded speed there is no flight direction to guard.
MIN_SPEED_M_S = 0.15
# The unknown-region rule needs at least this many expected-ground samples in the corridor beyond its distance.
MIN_GROUND_SAMPLES = 6
# Faster than the cap by more than this (m/s): braking along the direction is not enough, the supervisor brakes.
BRAKE_EXCESS_M_S = 0.5
# The flight-direction window for the "mostly no data now" test: rays within this angle of the direction.
WINDOW_HALF_ANGLE_DEG = 12.0
# Frames remembered for the "seen a moment ago" rule (the newest of the last memory_s: a second of a 30 Hz camera),
# and the height band around the camera their points are kept in (wider than any corridor).
MEMORY_FRAMES = 32
MEMORY_BAND_M = 1.5
# A remembered unknown region is contradicted by ground showing this far behind it, within this far of its line.
UNKNOWN_CONTRADICTION_M = 0.3
# Remembered unknown regions: points across the corridor where one was found, and how many are kept at most.
UNKNOWN_POINTS_ACROSS = 5
MAX_UNKNOWN_POINTS = 160
# Guidance: directions tried each side (evenly up to guide_angle_deg), and how much higher a cap must be to turn.
GUIDE_STEPS = 3
GUIDE_GAIN_M_S = 0.2


@dataclass(frozen=True)
class GuardParams:
    """What the guard needs from the config (safety.proximity_*, airframe.radius_m, the camera's range)."""

    radius_m: float             # the airframe's collision radius
    margin_m: float             # kept free beyond it (PX4 CP_DIST)
    latency_s: float            # depth exposure to the vehicle's reaction
    decel_m_s2: float           # braking deceleration the vehicle can hold
    depth_min_m: float
    depth_max_m: float
    unknown_fraction: float     # share of the corridor's expected ground missing that makes it unknown
    memory_s: float             # how long points seen in the flight direction count while it reads no data
    guide_angle_deg: float = 30.0   # the most a capped flight direction may be turned either way (PX4 CP_GUIDE_ANG)

    @staticmethod
    def from_config(cfg) -> GuardParams:
        s = cfg.safety
        return GuardParams(cfg.airframe.radius_m, s.proximity_margin_m, s.proximity_latency_s, s.proximity_decel_m_s2,
                           cfg.camera.depth_min_m, cfg.camera.depth_max_m, s.proximity_unknown_fraction,
                           s.proximity_memory_s, s.proximity_guide_angle_deg)


def stopping_distance_m(speed_m_s: float, latency_s: float, decel_m_s2: float) -> float:
    """Distance flown before standing still: the latency at speed, then a constant deceleration."""
    v = max(float(speed_m_s), 0.0)
    return v * latency_s + v * v / (2.0 * decel_m_s2)


def allowed_speed_m_s(free_m: float, latency_s: float, decel_m_s2: float) -> float:
    """The fastest approach that still stops within free_m (the inverse of stopping_distance_m); 0 at or inside it."""
    if not free_m > 0.0:
        return 0.0
    if math.isinf(free_m):
        return math.inf
    a, t = decel_m_s2, latency_s
    return a * (-t + math.sqrt(t * t + 2.0 * free_m / a))


@dataclass(frozen=True)
class FramePoints:
    """One frame's samples in world ENU: valid points, the ground points of rays that should have seen the ground
    (missing or not), the no-data share of the window around a direction, and the exposure time."""

    t_s: float
    cam_pos_enu_m: np.ndarray
    points_enu_m: np.ndarray          # (N, 3) valid returns in range
    ground_enu_m: np.ndarray          # (M, 3) where rays with an in-range ground hit meet z = 0
    ground_missing: np.ndarray        # (M,) bool: that ray returned no data
    rays_enu: np.ndarray              # (K, 3) unit rays of all samples
    ray_missing: np.ndarray           # (K,) bool: no data


def frame_points(depth_mm: np.ndarray, intrinsics, cam_pos_enu_m, q_enu_cam, t_s: float, depth_min_m: float,
                 depth_max_m: float, sample_pixels: int = SAMPLE_PIXELS, ground_z_m: float = 0.0) -> FramePoints:
    """Back-project a sampled z16 frame (depth along the optical axis, 0 = no data) into world ENU; the ground is
    the plane z = ground_z_m (the take-off point's altitude)."""
    d = np.asarray(depth_mm)
    h, w = d.shape
    stride = max(1, int(math.sqrt(h * w / max(sample_pixels, 1))))
    vs, us = np.mgrid[stride // 2:h:stride, stride // 2:w:stride]
    z_m = d[vs, us].astype(np.float64).ravel() * 1e-3
    k = intrinsics
    rays_cam = np.stack([(us.ravel() - k.cx_px) / k.fx_px, (vs.ravel() - k.cy_px) / k.fy_px, np.ones(z_m.size)], 1)
    r_enu_cam = quat_to_matrix(np.asarray(q_enu_cam, dtype=float))
    cam = np.asarray(cam_pos_enu_m, dtype=float)
    dirs = rays_cam @ r_enu_cam.T                               # not unit: z_m scales them to the point
    valid = (z_m >= depth_min_m) & (z_m <= depth_max_m)
    missing = z_m == 0.0
    points = cam + dirs[valid] * z_m[valid, None]
    down = dirs[:, 2] < -1e-9
    t_ground = np.full(z_m.size, np.inf)
    height_m = cam[2] - ground_z_m
    if height_m > 0.0:
        t_ground[down] = -height_m / dirs[down, 2]            # optical-axis depth at which the ray meets the ground
    range_m = t_ground * np.linalg.norm(dirs, axis=1)
    expect = (range_m >= depth_min_m) & (range_m <= depth_max_m)
    ground = cam + dirs[expect] * t_ground[expect, None]     # (their z is ground_z_m; only x, y are used)
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    return FramePoints(float(t_s), cam, points, ground, missing[expect], unit, missing)


@dataclass(frozen=True)
class ProximityVerdict:
    """limit_m_s: the fastest allowed along direction_enu (inf: no limit); brake: why the supervisor must brake
    (None: capping is enough); distance_m: to the nearest obstacle in the corridor (inf: none); kind: 'depth',
    'unknown' (missing ground), 'memory' (seen a moment ago) or ''."""

    limit_m_s: float
    direction_enu: np.ndarray | None
    distance_m: float
    kind: str
    speed_m_s: float
    brake: str | None = None
    guide_enu: np.ndarray | None = None     # the freer horizontal unit direction to turn the flight to (guidance)
    guide_limit_m_s: float = math.inf       # the cap along it
    guide_angle_deg: float = 0.0            # signed, counter-clockwise from direction_enu

    @property
    def capped(self) -> bool:
        return self.speed_m_s > self.limit_m_s


FREE = ProximityVerdict(math.inf, None, math.inf, "", 0.0)


def corridor_distance_m(points_enu_m: np.ndarray, pos_enu_m: np.ndarray, dir_xy: np.ndarray, half_width_m: float,
                        half_height_m: float) -> float:
    """Distance ahead (horizontal) of the nearest point inside the corridor, inf if none, measured as the disc of
    radius half_width_m swept along dir_xy meets it: along - sqrt(half^2 - lateral^2) + half. On the axis that is
    the along-track distance; a point off to the side is met later (a trunk passed at 0.6 m is no wall at 0.6 m
    ahead), so the free distance (this minus half_width_m) is the flight left before the envelope touches it."""
    if len(points_enu_m) == 0:
        return math.inf
    rel = points_enu_m - pos_enu_m
    along = rel[:, 0] * dir_xy[0] + rel[:, 1] * dir_xy[1]
    lateral = np.abs(rel[:, 1] * dir_xy[0] - rel[:, 0] * dir_xy[1])
    inside = (along > 0.0) & (lateral <= half_width_m) & (np.abs(rel[:, 2]) <= half_height_m)
    if not np.any(inside):
        return math.inf
    contact = along[inside] - np.sqrt(half_width_m * half_width_m - lateral[inside] ** 2) + half_width_m
    return float(contact.min())


def missing_ground_distance_m(ground_enu_m: np.ndarray, missing: np.ndarray, pos_enu_m: np.ndarray, dir_xy: np.ndarray,
                              half_width_m: float, unknown_fraction: float) -> tuple[float, float]:
    """(the nearest along-track distance from which at least unknown_fraction of the corridor's expected ground is
    missing, MIN_GROUND_SAMPLES at least: an obstacle without a return stands there, or inf; the farthest
    along-track distance at which the corridor's ground shows, or -inf)."""
    if len(ground_enu_m) == 0:
        return math.inf, -math.inf
    rel = ground_enu_m[:, :2] - pos_enu_m[:2]
    along = rel[:, 0] * dir_xy[0] + rel[:, 1] * dir_xy[1]
    lateral = np.abs(rel[:, 1] * dir_xy[0] - rel[:, 0] * dir_xy[1])
    inside = (along > 0.0) & (lateral <= half_width_m)
    shown = inside & ~missing
    farthest_shown = float(along[shown].max()) if np.any(shown) else -math.inf
    if np.count_nonzero(inside) < MIN_GROUND_SAMPLES:
        return math.inf, farthest_shown
    order = np.argsort(along[inside])
    a, m = along[inside][order], missing[inside][order].astype(np.float64)
    n_after = np.arange(len(a), 0, -1)                        # samples from i to the end
    frac_after = np.cumsum(m[::-1])[::-1] / n_after
    ok = (frac_after >= unknown_fraction) & (n_after >= MIN_GROUND_SAMPLES) & (m > 0.0)
    return (float(a[np.argmax(ok)]) if np.any(ok) else math.inf), farthest_shown


def window_missing_fraction(fp: FramePoints, dir_xy: np.ndarray) -> float:
    """The no-data share of the frame's rays within WINDOW_HALF_ANGLE_DEG of the horizontal flight direction; 1 when
    the camera does not look that way at all (flying sideways or back: nothing there is known now)."""
    cos_lim = math.cos(math.radians(WINDOW_HALF_ANGLE_DEG))
    inside = fp.rays_enu[:, 0] * dir_xy[0] + fp.rays_enu[:, 1] * dir_xy[1] >= cos_lim
    n = int(np.count_nonzero(inside))
    return float(np.count_nonzero(fp.ray_missing[inside])) / n if n else 1.0


def in_view(fp: FramePoints, dir_xy: np.ndarray) -> bool:
    """Whether any of the frame's rays lies within WINDOW_HALF_ANGLE_DEG of the horizontal direction: the camera
    looks that way (what it returns there, data or none, is another matter)."""
    cos_lim = math.cos(math.radians(WINDOW_HALF_ANGLE_DEG))
    return bool(np.any(fp.rays_enu[:, 0] * dir_xy[0] + fp.rays_enu[:, 1] * dir_xy[1] >= cos_lim))


class ProximityGuard:
    """The guard's state over a flight: the newest frames' points; `check` once per tick (module docstring)."""

    def __init__(self, params: GuardParams) -> None:
        self.p = params
        self._frames: list[FramePoints] = []
        self._memory_points = np.zeros((0, 3))
        self._unknown: list[tuple[float, np.ndarray]] = []    # (last confirmed, world point) of unknown regions

    def reset(self) -> None:
        self._frames.clear()
        self._memory_points = np.zeros((0, 3))
        self._unknown.clear()

    def on_frame(self, depth_mm, intrinsics, cam_pos_enu_m, q_enu_cam, t_s: float, ground_z_m: float = 0.0) -> None:
        """A new frame with the camera's pose at its exposure (world ENU, q_enu_cam: optical frame -> ENU). The
        frames of the last memory_s are kept for the "seen a moment ago" rule, each with only its points near the
        camera's height (what a level corridor can hold) and at most MEMORY_FRAMES of them."""
        fp = frame_points(depth_mm, intrinsics, cam_pos_enu_m, q_enu_cam, t_s, self.p.depth_min_m, self.p.depth_max_m,
                          ground_z_m=ground_z_m)
        if self._frames:
            prev = self._frames[-1]
            band = np.abs(prev.points_enu_m[:, 2] - prev.cam_pos_enu_m[2]) <= MEMORY_BAND_M
            self._frames[-1] = FramePoints(prev.t_s, prev.cam_pos_enu_m, prev.points_enu_m[band], prev.ground_enu_m[:0],
                                           prev.ground_missing[:0], prev.rays_enu[:0], prev.ray_missing[:0])
        kept = [f for f in self._frames if t_s - f.t_s <= self.p.memory_s and f.t_s < t_s][-MEMORY_FRAMES:]
        self._frames = kept + [fp]
        # their points in one array: one corridor test per tick however many frames are remembered
        self._memory_points = np.concatenate([f.points_enu_m for f in kept]) if kept else np.zeros((0, 3))

    def _unknown_kept(self, t_s: float, pos: np.ndarray, u: np.ndarray, half: float, newest: FramePoints) -> float:
        """The nearest remembered unknown region still ahead in the corridor. Close up, a wall without a return
        hides all the ground in view, so the newest frame alone would place it at the nearest ground it can
        see; a region found further out stays where it was found while nothing contradicts it (the ground
        right behind it showing: beside a wall's edge the corridor's ground shows beyond it, which says
        nothing of the wall), and is forgotten memory_s after it was last in the corridor uncontradicted."""
        shown = newest.ground_enu_m[~newest.ground_missing] if len(newest.ground_enu_m) else np.zeros((0, 3))
        kept, nearest = [], math.inf
        for t0, point in self._unknown:
            along, lateral = _along_lateral(point[None], pos, u)
            in_corridor = along[0] > 0.0 and lateral[0] <= half
            if in_corridor and len(shown):
                behind = shown[:, :2] - point[:2]
                on_line = np.abs(behind[:, 0] * u[1] - behind[:, 1] * u[0]) <= UNKNOWN_CONTRADICTION_M
                if np.any(on_line & (behind[:, 0] * u[0] + behind[:, 1] * u[1] > UNKNOWN_CONTRADICTION_M)):
                    continue                              # the ground right behind it shows: nothing stands there
            if in_corridor:
                t0, nearest = t_s, min(nearest, float(along[0]))
            if t_s - t0 <= self.p.memory_s:
                kept.append((t0, point))
        self._unknown = kept
        return nearest

    def check(self, pos_enu_m, vel_cmd_enu_m_s) -> ProximityVerdict:
        """The speed cap along the commanded velocity's horizontal direction, from the newest frame (and, where
        it reads mostly no data ahead, the points of the last memory_s)."""
        p = self.p
        v = np.asarray(vel_cmd_enu_m_s, dtype=float)
        pos = np.asarray(pos_enu_m, dtype=float)
        speed = float(math.hypot(v[0], v[1]))
        if not self._frames or not speed >= MIN_SPEED_M_S or not np.all(np.isfinite(pos)):
            return FREE
        u = v[:2] / speed
        half = p.radius_m + p.margin_m
        newest = self._frames[-1]
        dist, kind = corridor_distance_m(newest.points_enu_m, pos, u, half, half), "depth"
        d_unknown, _ = missing_ground_distance_m(newest.ground_enu_m, newest.ground_missing, pos, u, half,
                                                 p.unknown_fraction)
        d_kept = self._unknown_kept(newest.t_s, pos, u, half, newest)
        if math.isfinite(d_unknown) and d_unknown < d_kept - UNKNOWN_CONTRADICTION_M:     # a nearer region
            # kept as a line across the corridor's width: a flight that turns or drifts still meets it
            across = np.array([-u[1], u[0], 0.0])
            for k in np.linspace(-1.0, 1.0, UNKNOWN_POINTS_ACROSS):
                self._unknown.append((newest.t_s, pos + np.array([u[0], u[1], 0.0]) * d_unknown + across * k * half))
        d_unknown = min(d_unknown, d_kept)
        if d_unknown < dist:
            dist, kind = d_unknown, "unknown"
        if len(self._memory_points) and window_missing_fraction(newest, u) >= p.unknown_fraction:
            d = corridor_distance_m(self._memory_points, pos, u, half, half)
            if d < dist:
                dist, kind = d, "memory"
        self._unknown = self._unknown[-MAX_UNKNOWN_POINTS:]
        if math.isinf(dist):
            return ProximityVerdict(math.inf, u, math.inf, "", speed)
        free = dist - half
        limit = allowed_speed_m_s(free, p.latency_s, p.decel_m_s2)
        # Only around points the camera returned, now or a moment ago (a no-data region's extent is a guess).
        guide = self._guide(pos, u, half, limit) if speed > limit and kind != "unknown" else None
        if guide is not None:
            g_dir, g_limit, g_deg = guide
            if g_limit + BRAKE_EXCESS_M_S >= speed:         # turning is enough: no brake
                return ProximityVerdict(limit, u, dist, kind, speed, None, g_dir, g_limit, g_deg)
        brake = None
        if free <= 0.0 or speed > limit + BRAKE_EXCESS_M_S:
            what = {"depth": "an obstacle", "unknown": "a no-data region where the ground should show (unknown, "
                    "not free)", "memory": "an obstacle seen a moment ago, now without data"}[kind]
            brake = (f"{what} {dist:.2f} m ahead along the flight direction: {speed:.2f} m/s needs "
                     f"{stopping_distance_m(speed, p.latency_s, p.decel_m_s2):.2f} m to stop, "
                     f"{max(free, 0.0):.2f} m free (radius {p.radius_m:g} + margin {p.margin_m:g} m)")
        return ProximityVerdict(limit, u, dist, kind, speed, brake)

    def _guide(self, pos: np.ndarray, u: np.ndarray, half: float, limit: float) -> tuple[np.ndarray, float, float] | None:
        """The freest direction within guide_angle_deg of u: (unit direction, its cap, signed angle deg), or None
        when none is freer by GUIDE_GAIN_M_S. A candidate counts only where the newest frame looks (in_view), with
        no remembered unknown region and no missing ground in its corridor; its obstacles are the newest frame's
        points and the last memory_s's (always, not only where the frame reads no data). Read only."""
        p, newest = self.p, self._frames[-1]
        if p.guide_angle_deg <= 0.0:
            return None
        best = None
        step = p.guide_angle_deg / GUIDE_STEPS
        for k in range(1, GUIDE_STEPS + 1):
            for sign in (1.0, -1.0):
                a = math.radians(sign * k * step)
                c = np.array([u[0] * math.cos(a) - u[1] * math.sin(a), u[0] * math.sin(a) + u[1] * math.cos(a)])
                if not in_view(newest, c):
                    continue
                if self._unknown:
                    along, lateral = _along_lateral(np.array([pt for _, pt in self._unknown]), pos, c)
                    if np.any((along > 0.0) & (lateral <= half)):
                        continue                          # a remembered no-data region that way
                if math.isfinite(missing_ground_distance_m(newest.ground_enu_m, newest.ground_missing, pos, c, half,
                                                           p.unknown_fraction)[0]):
                    continue                              # missing ground that way: maybe a wall without a return
                d = min(corridor_distance_m(newest.points_enu_m, pos, c, half, half),
                        corridor_distance_m(self._memory_points, pos, c, half, half))
                cap = allowed_speed_m_s(d - half, p.latency_s, p.decel_m_s2)
                if best is None or cap > best[1] + 1e-9:
                    best = (c, cap, math.degrees(a))
        if best is None or best[1] < limit + GUIDE_GAIN_M_S:
            return None
        return best


def _along_lateral(points_enu_m: np.ndarray, pos_enu_m: np.ndarray, dir_xy: np.ndarray):
    rel = points_enu_m[:, :2] - pos_enu_m[:2]
    return rel[:, 0] * dir_xy[0] + rel[:, 1] * dir_xy[1], np.abs(rel[:, 1] * dir_xy[0] - rel[:, 0] * dir_xy[1])


def guided_action(accel_heading_m_s2: np.ndarray, yaw_enu_rad: float, vel_enu_m_s: np.ndarray,
                  verdict: ProximityVerdict, period_s: float, decel_m_s2: float) -> np.ndarray:
    """The heading-frame acceleration turned to the verdict's guided direction: the horizontal velocity it commands
    over one policy period (the estimate's plus the action's) keeps its speed, capped to the guided direction's
    cap, and points along guide_enu; the acceleration to reach it is no larger than the action's or decel_m_s2
    (what the guard may command to brake). Vertical unchanged; unchanged without a guided direction."""
    acc = np.array(accel_heading_m_s2, dtype=float)
    g = verdict.guide_enu
    if g is None or not period_s > 0.0:
        return acc
    c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
    v = np.asarray(vel_enu_m_s, dtype=float)[:2]
    a_enu = np.array([c * acc[0] - s * acc[1], s * acc[0] + c * acc[1]])
    v_cmd = v + a_enu * period_s
    v_new = np.asarray(g, dtype=float) * min(float(np.linalg.norm(v_cmd)), verdict.guide_limit_m_s)
    a_new = (v_new - v) / period_s
    norm, most = float(np.linalg.norm(a_new)), max(float(np.linalg.norm(a_enu)), decel_m_s2)
    if norm > most:
        a_new *= most / norm
    acc[0], acc[1] = c * a_new[0] + s * a_new[1], -s * a_new[0] + c * a_new[1]
    return acc


def proximity_limited_action(accel_heading_m_s2: np.ndarray, yaw_enu_rad: float, vel_enu_m_s: np.ndarray,
                             verdict: ProximityVerdict, decel_m_s2: float) -> np.ndarray:
    """The heading-frame acceleration with the guard's cap enforced: while the velocity along the guarded direction
    exceeds the cap, the acceleration along it becomes a decel_m_s2 brake; across it (steering around) and
    vertically it is kept. Unchanged when the verdict caps nothing."""
    acc = np.array(accel_heading_m_s2, dtype=float)
    u = verdict.direction_enu
    if u is None or math.isinf(verdict.limit_m_s):
        return acc
    v_along = float(vel_enu_m_s[0] * u[0] + vel_enu_m_s[1] * u[1])
    if v_along <= verdict.limit_m_s:
        return acc
    c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
    u_h = np.array([c * u[0] + s * u[1], -s * u[0] + c * u[1]])     # the direction in the heading frame
    along = float(acc[:2] @ u_h)
    acc[:2] += (min(-decel_m_s2, along) - along) * u_h
    return acc


__all__ = ["FREE", "FramePoints", "GuardParams", "ProximityGuard", "ProximityVerdict", "allowed_speed_m_s",
           "corridor_distance_m", "frame_points", "guided_action", "in_view", "missing_ground_distance_m",
           "proximity_limited_action", "stopping_distance_m", "window_missing_fraction"]
