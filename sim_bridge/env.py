"""The vectorised training environment: paper Eq. 3 kinematics at 0.1 s, Eq. 5/6 rewards, swept collision, frozen encoder.

Two layers:
- `KinematicBatch`: B drones in numpy (state, spawning, kinematics, rewards, termination); each env flies in
  the world it was spawned in, so a new map (`set_world`) takes effect at each env's next episode and never
  cuts one short. Depth images come from sim_bridge.camera (the training noise model) through
  mavrl_deploy.depth, the same preprocessing as flight.
- `MavrlVecEnv`: a stable-baselines3 VecEnv that runs the frozen VAE encoder (mu) and memory LSTM batched
  over the B images and hands PPO the flat [z_t (256), x_t (7)] float32 vector, resetting each env's LSTM
  state at its episode start.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mavrl_deploy.frames import wrap_angle
from mavrl_deploy.observation import STATE_DIM, compute_x_t, heading_error_rad

ACT_MAX = np.array([4.0, 4.0, 1.0, 0.6])  # = mavrl_deploy.learning.actor_critic.ACT_MAX (no torch import here)

# Episode outcomes (info["outcome"]).
RUNNING, ARRIVED, COLLIDED, EXCEEDED, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = {ARRIVED: "arrived", COLLIDED: "collision", EXCEEDED: "exceed", TIMEOUT: "timeout"}


@dataclass(frozen=True)
class EnvConfig:
    """Training environment constants (paper §IV and the reference coefficients)."""

    dt_s: float = 0.1  # policy period = the training sim_dt (the LSTM's T counts these steps)
    max_episode_s: float = 100.0  # timeout
    drone_radius_m: float = 0.2  # collision radius swept along each step (calibration airframe.radius_m, props included)
    arrive_tol_m: float = 0.4  # arrival: closest approach to the goal within 0.4 m on every axis
    v_max_m_s: float = 3.0  # lambda_v applies only above this horizontal speed
    lambda_d: float = -0.001  # x ln(d_hor + 1)
    lambda_b: float = -0.003  # x |chi' + psi - beta'| (rad)
    lambda_v: float = -0.01  # x v_hor when v_hor > v_max (no reference value; -0.01 costs 0.04/step at 4 m/s)
    lambda_z: float = -0.002  # x |d_z| (m)
    lambda_f: float = -0.003  # x |chi'| (rad)
    lambda_a: float = -0.0005  # x ||a_t - a_t-1|| (m/s^2, the three acceleration components)
    r_exceed: float = -2.0
    r_collision: float = -2.0
    r_arrive: float = 10.0  # divided by TRAV (paper Eq. 6)
    trav_range_m: tuple[float, float] = (3.0, 13.0)  # the paper's TRAV range; an open map counts as 13
    z_min_m: float = 0.3  # below this height is "exceed" (the ceiling is the world's height_limit_m)
    start_x_m: tuple[float, float] = (-14.0, 14.0)  # spawn strips as sim_bridge.world lays them out (AvoidBench)
    start_y_m: tuple[float, float] = (0.0, 6.0)
    goal_x_m: tuple[float, float] = (-14.0, 14.0)
    goal_gap_y_m: tuple[float, float] = (28.0, 34.0)
    altitude_m: tuple[float, float] = (2.0, 3.0)
    spawn_clearance_m: float = 1.3  # spawn points keep this distance to every obstacle (as the world's start/goal)
    trav_grid_step_m: float = 2.0  # TRAV grid for the arrival reward: 13x faster than 1 m, within ~10% of it
    start_yaw_jitter_rad: float = math.pi / 4  # initial yaw = bearing to the goal + U(-j, j)

    @property
    def max_steps(self) -> int:
        return int(round(self.max_episode_s / self.dt_s))


# --- pure math -------------------------------------------------------------------------------


def kinematics_step(pos_enu_m: np.ndarray, vel_heading_m_s: np.ndarray, yaw_enu_rad: np.ndarray,
                    accel_heading_m_s2: np.ndarray, yaw_rate_rad_s: np.ndarray, dt_s: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paper Eq. 3 over one step: v (heading frame) += a dt; psi += r dt; p += R(psi) v dt.

    The body frame is yaw-only (no tilt), so v keeps its heading-frame components while the drone yaws
    (exactly "the body-frame velocity integrated with the acceleration"). Position uses the midpoint
    velocity and the midpoint yaw, which is exact for constant a and r = 0 and second order otherwise.
    """
    v1 = vel_heading_m_s + accel_heading_m_s2 * dt_s
    yaw1 = yaw_enu_rad + yaw_rate_rad_s * dt_s
    v_mid = 0.5 * (vel_heading_m_s + v1)
    yaw_mid = 0.5 * (yaw_enu_rad + yaw1)
    c, s = np.cos(yaw_mid), np.sin(yaw_mid)
    dp = np.stack([c * v_mid[..., 0] - s * v_mid[..., 1], s * v_mid[..., 0] + c * v_mid[..., 1], v_mid[..., 2]], axis=-1)
    return pos_enu_m + dp * dt_s, v1, wrap_angle(yaw1)


def progress_reward(x_t: np.ndarray, accel_m_s2: np.ndarray, prev_accel_m_s2: np.ndarray, cfg: EnvConfig) -> np.ndarray:
    """Paper Eq. 5 per env from the new x_t (..., 7) and the acceleration commands (..., 3)."""
    v_hor = x_t[..., 1]
    r = cfg.lambda_d * x_t[..., 0]
    r = r + cfg.lambda_b * heading_error_rad(x_t)
    r = r + np.where(v_hor > cfg.v_max_m_s, cfg.lambda_v * v_hor, 0.0)
    r = r + cfg.lambda_z * np.abs(x_t[..., 3])
    r = r + cfg.lambda_f * np.abs(x_t[..., 5])
    r = r + cfg.lambda_a * np.linalg.norm(accel_m_s2 - prev_accel_m_s2, axis=-1)
    return r


def segment_closest_point(p0: np.ndarray, p1: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The point of each segment p0 -> p1 (..., 3) closest to q (..., 3)."""
    d = p1 - p0
    dd = np.einsum("...i,...i->...", d, d)
    t = np.where(dd > 1e-12, np.einsum("...i,...i->...", q - p0, d) / np.maximum(dd, 1e-12), 0.0)
    return p0 + np.clip(t, 0.0, 1.0)[..., None] * d


def arrival_reward(trav_m: float, cfg: EnvConfig) -> float:
    """r_arrive / TRAV with TRAV clipped to the paper's range (paper Eq. 6)."""
    lo, hi = cfg.trav_range_m
    trav = hi if not np.isfinite(trav_m) else float(np.clip(trav_m, lo, hi))
    return cfg.r_arrive / trav


def world_bounds_xy(world: Any) -> np.ndarray:
    """((x_min, x_max), (y_min, y_max)) of a World's bounds_xy_m, accepting (2, 2) or (x_min, x_max, y_min, y_max)."""
    b = np.asarray(world.bounds_xy_m, dtype=np.float64)
    if b.shape == (4,):
        b = b.reshape(2, 2)
    if b.shape != (2, 2) or np.any(b[:, 1] <= b[:, 0]):
        raise ValueError(f"world.bounds_xy_m: expected ((x_min, x_max), (y_min, y_max)) with min < max, got {b.tolist()}")
    return b


# --- world access (sim_bridge.world / camera, mavrl_deploy.depth) ---------------------------------


@dataclass
class MapInfo:
    """A world with what the env needs from it precomputed once."""

    world: Any
    trav_m: float
    r_arrive: float
    bounds_xy_m: np.ndarray
    map_id: int


def make_map_info(world: Any, cfg: EnvConfig, map_id: int, trav_m: float | None = None) -> MapInfo:
    """TRAV (sim_bridge.world.trav.traversability) and bounds of a world, for the arrival reward and the bounds check."""
    if trav_m is None:
        from sim_bridge.world.trav import traversability

        trav_m = float(traversability(world, grid_step_m=cfg.trav_grid_step_m).trav_m)
    return MapInfo(world, float(trav_m), arrival_reward(float(trav_m), cfg), world_bounds_xy(world), int(map_id))


def render_depth_u8(world: Any, pos_enu_m: np.ndarray, yaw_enu_rad: np.ndarray, seed: int = 0, step: int = 0) -> np.ndarray:
    """(B, 256, 256) uint8 network input: the training camera's z16 render (level camera, parametric stereo
    noise keyed by (seed, step, b)) through the flight preprocessing."""
    from mavrl_deploy.depth import preprocess_depth_batch
    from mavrl_deploy.records import TRAINING_CAMERA
    from sim_bridge.camera.training import render_training_batch

    depth_mm = render_training_batch(world, np.asarray(pos_enu_m, dtype=np.float64), np.asarray(yaw_enu_rad, dtype=np.float64),
                                     seed=int(seed), step=int(step))
    return preprocess_depth_batch(depth_mm, TRAINING_CAMERA)


class KinematicBatch:
    """B independent drones (paper Eq. 3) with spawning, Eq. 5/6 rewards and termination; numpy only."""

    def __init__(self, n_envs: int, first_map: MapInfo, cfg: EnvConfig | None = None, seed: int = 0,
                 render_fn: Callable[..., np.ndarray] | None = None):
        if n_envs < 1:
            raise ValueError(f"KinematicBatch: n_envs must be >= 1, got {n_envs}")
        self.cfg = cfg or EnvConfig()
        self.n = int(n_envs)
        self.rng = np.random.default_rng(seed)
        self.render_fn = render_fn or render_depth_u8
        self.noise_seed = int(seed)
        self.render_calls = 0  # the camera noise is keyed by (seed, call, index): fresh noise on every frame
        self.current_map = first_map
        self.env_map: list[MapInfo] = [first_map] * self.n
        self.pos = np.zeros((self.n, 3))
        self.vel = np.zeros((self.n, 3))
        self.yaw = np.zeros(self.n)
        self.goal = np.zeros((self.n, 3))
        self.prev_accel = np.zeros((self.n, 3))
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.ep_return = np.zeros(self.n)
        self.ep_dist = np.zeros(self.n)
        self.ep_start_goal_dist = np.zeros(self.n)
        self.reset_envs(np.arange(self.n))

    def set_world(self, map_info: MapInfo) -> None:
        """Episodes that start from now on fly in this world (running ones finish in theirs)."""
        self.current_map = map_info

    def _spawn_one(self, m: MapInfo) -> tuple[np.ndarray, np.ndarray]:
        """A start in the start strip and a goal 28-34 m further along +y, both clear of obstacles; the
        world's own start and goal when 200 draws find none (a very dense map)."""
        from sim_bridge.world.sdf import distance_to_obstacles

        c, r = self.cfg, self.rng
        n = 200
        s = np.column_stack([r.uniform(*c.start_x_m, n), r.uniform(*c.start_y_m, n), r.uniform(*c.altitude_m, n)])
        g = np.column_stack([r.uniform(*c.goal_x_m, n), s[:, 1] + r.uniform(*c.goal_gap_y_m, n), r.uniform(*c.altitude_m, n)])
        (x0, x1), (y0, y1) = m.bounds_xy_m
        inside = (g[:, 1] < y1 - 0.5) & (s[:, 0] > x0) & (s[:, 0] < x1) & (g[:, 0] > x0) & (g[:, 0] < x1)
        clear = ((distance_to_obstacles(m.world, s) >= c.spawn_clearance_m)
                 & (distance_to_obstacles(m.world, g) >= c.spawn_clearance_m))
        ok = np.flatnonzero(inside & clear)
        if len(ok) == 0:
            return np.asarray(m.world.start_enu_m, dtype=np.float64), np.asarray(m.world.goal_enu_m, dtype=np.float64)
        return s[ok[0]], g[ok[0]]

    def reset_envs(self, idx: np.ndarray) -> None:
        """Start new episodes for envs idx in the current world."""
        for i in np.asarray(idx, dtype=np.int64):
            m = self.current_map
            self.env_map[i] = m
            s, g = self._spawn_one(m)
            self.pos[i], self.goal[i] = s, g
            bearing = math.atan2(g[1] - s[1], g[0] - s[0])
            self.yaw[i] = wrap_angle(bearing + self.rng.uniform(-self.cfg.start_yaw_jitter_rad, self.cfg.start_yaw_jitter_rad))
            self.vel[i] = 0.0
            self.prev_accel[i] = 0.0
            self.steps[i] = 0
            self.ep_return[i] = 0.0
            self.ep_dist[i] = 0.0
            self.ep_start_goal_dist[i] = float(np.linalg.norm((g - s)[:2]))

    def x_t(self, idx: np.ndarray | None = None) -> np.ndarray:
        """(B, 7) float32 x_t of the current states (paper Eq. 4, mavrl_deploy.observation)."""
        sl = slice(None) if idx is None else idx
        return compute_x_t(self.pos[sl], self.vel[sl], self.yaw[sl], self.goal[sl]).astype(np.float32)

    def render(self, idx: np.ndarray | None = None, first_key: int | None = None) -> np.ndarray:
        """(len(idx), 256, 256) uint8 depth images of envs idx, one camera call per world in use.

        Camera call g's noise is keyed by first_key + g; None takes the next render_calls keys (and advances
        it). Parallel renders pass keys reserved with `reserve_render_keys` so the noise stays reproducible."""
        ids = np.arange(self.n) if idx is None else np.asarray(idx, dtype=np.int64)
        out = np.empty((len(ids), 256, 256), dtype=np.uint8)
        groups: dict[int, list[int]] = {}
        for k, i in enumerate(ids):
            groups.setdefault(id(self.env_map[i]), []).append(k)
        key = self.render_calls if first_key is None else int(first_key)
        for g, ks in enumerate(groups.values()):
            sel = ids[ks]
            out[ks] = self.render_fn(self.env_map[sel[0]].world, self.pos[sel], self.yaw[sel], seed=self.noise_seed,
                                     step=key + g)
        if first_key is None:
            self.render_calls += len(groups)
        return out

    def reserve_render_keys(self, idx: np.ndarray) -> int:
        """The first of the noise keys a `render(idx, first_key)` will use (one per world among envs idx)."""
        first = self.render_calls
        self.render_calls += len({id(self.env_map[i]) for i in np.asarray(idx, dtype=np.int64)})
        return first

    def _collided(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """Swept collision of the drone's disc along p0 -> p1. The signed distance is 1-Lipschitz, so a step
        whose end point is farther than radius + step length from every obstacle is clear without the
        (10x costlier) exact segment query; only the others get it."""
        from sim_bridge.world.sdf import distance_to_obstacles, segment_min_distance

        hit = np.zeros(self.n, dtype=bool)
        groups: dict[int, list[int]] = {}
        for i in range(self.n):
            groups.setdefault(id(self.env_map[i]), []).append(i)
        step_m = np.linalg.norm(p1 - p0, axis=1)
        for ids_list in groups.values():
            ids = np.asarray(ids_list)
            w = self.env_map[ids[0]].world
            if w.n_obstacles == 0:
                continue
            d_end = np.asarray(distance_to_obstacles(w, p1[ids]))
            near = ids[d_end < self.cfg.drone_radius_m + step_m[ids]]
            if len(near):
                hit[near] = np.asarray(segment_min_distance(w, p0[near], p1[near])) < self.cfg.drone_radius_m
        return hit

    def step(self, action_unit: np.ndarray) -> dict[str, np.ndarray]:
        """Advance every env by one policy period with unit actions (B, 4) in [-1, 1].

        Returns arrays: reward, outcome (RUNNING / ARRIVED / COLLIDED / EXCEEDED / TIMEOUT), x_t (the new
        state's, before any reset), and per finished episode its return, length, path length and start-goal
        distance. Envs that finished are NOT reset here (the caller renders their terminal state first).
        """
        a = np.clip(np.asarray(action_unit, dtype=np.float64), -1.0, 1.0) * ACT_MAX
        accel, yaw_rate = a[:, :3], a[:, 3]
        p0 = self.pos.copy()
        self.pos, self.vel, self.yaw = kinematics_step(self.pos, self.vel, self.yaw, accel, yaw_rate, self.cfg.dt_s)
        self.steps += 1
        self.ep_dist += np.linalg.norm(self.pos - p0, axis=1)
        x_t = compute_x_t(self.pos, self.vel, self.yaw, self.goal)
        reward = progress_reward(x_t, accel, self.prev_accel, self.cfg)
        self.prev_accel = accel
        # Terminal checks, most conservative first: a step that touches an obstacle is a collision even if it
        # also reaches the goal or leaves the map.
        collided = self._collided(p0, self.pos)
        bounds = np.stack([m.bounds_xy_m for m in self.env_map])
        z_lo = self.cfg.z_min_m
        z_hi = np.array([m.world.height_limit_m for m in self.env_map])
        exceeded = ((self.pos[:, 0] < bounds[:, 0, 0]) | (self.pos[:, 0] > bounds[:, 0, 1])
                    | (self.pos[:, 1] < bounds[:, 1, 0]) | (self.pos[:, 1] > bounds[:, 1, 1])
                    | (self.pos[:, 2] < z_lo) | (self.pos[:, 2] > z_hi))
        closest = segment_closest_point(p0, self.pos, self.goal)
        arrived = np.all(np.abs(closest - self.goal) <= self.cfg.arrive_tol_m, axis=1)
        timeout = self.steps >= self.cfg.max_steps
        outcome = np.full(self.n, RUNNING, dtype=np.int64)
        outcome[timeout] = TIMEOUT
        outcome[arrived] = ARRIVED
        outcome[exceeded] = EXCEEDED
        outcome[collided] = COLLIDED
        r_arr = np.array([m.r_arrive for m in self.env_map])
        reward = np.where(outcome == ARRIVED, r_arr, reward)
        reward = np.where(outcome == EXCEEDED, self.cfg.r_exceed, reward)
        reward = np.where(outcome == COLLIDED, self.cfg.r_collision, reward)
        self.ep_return += reward
        return {
            "reward": reward.astype(np.float32),
            "outcome": outcome,
            "x_t": x_t.astype(np.float32),
            "ep_return": self.ep_return.copy(),
            "ep_length": self.steps.copy(),
            "ep_path_m": self.ep_dist.copy(),
            "ep_start_goal_m": self.ep_start_goal_dist.copy(),
            "trav_m": np.array([m.trav_m for m in self.env_map]),
            "map_id": np.array([m.map_id for m in self.env_map]),
        }


# --- the SB3 VecEnv ------------------------------------------------------------------------------

from gymnasium import spaces  # noqa: E402  (training-only dependencies, after the numpy core above)
from stable_baselines3.common.vec_env.base_vec_env import VecEnv  # noqa: E402

Z_DIM = 256
OBS_DIM = Z_DIM + STATE_DIM


class MavrlVecEnv(VecEnv):
    """SB3 VecEnv over a KinematicBatch: observation [z_t (256), x_t (7)] float32 from a FrozenEncoder.

    Episode ends give SB3 the usual infos: "episode" {r, l}, "terminal_observation", and
    "TimeLimit.truncated" on timeouts (so PPO bootstraps them), plus "outcome" (arrived / collision /
    exceed / timeout), path length and TRAV for the evaluation and the training curves.
    """

    def __init__(self, batch: KinematicBatch, encoder: Any, lanes: int = 1):
        """lanes: threads that each render and encode a share of the batch. numba's camera kernel and torch's
        ops release the GIL, so on a 2-core machine two lanes keep both cores busy (bench/train_throughput.py
        measures it); each lane renders single-threaded and torch should run 1 thread per op (torch_threads)."""
        if lanes < 1:
            raise ValueError(f"MavrlVecEnv: lanes must be >= 1, got {lanes}")
        self.batch = batch
        self.encoder = encoder
        self.lanes = int(lanes)
        self._pool = None
        obs_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        super().__init__(batch.n, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self.last_images: np.ndarray | None = None  # the images behind the last observation (for collection)
        self.last_x_t: np.ndarray | None = None

    def _observe(self, idx: np.ndarray | None, x_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ids = np.arange(self.num_envs) if idx is None else np.asarray(idx, dtype=np.int64)
        if self.lanes == 1 or len(ids) < 2 * self.lanes:
            images = self.batch.render(idx)
            z = self.encoder(images, x_t, idx)
            return np.concatenate([z, x_t], axis=1), images
        import numba

        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.lanes - 1, thread_name_prefix="mavrl-env-lane",
                                            initializer=numba.set_num_threads, initargs=(1,))
        parts = np.array_split(np.arange(len(ids)), self.lanes)
        keys = [self.batch.reserve_render_keys(ids[p]) for p in parts]   # in lane order: reproducible noise

        def lane(k: int) -> tuple[np.ndarray, np.ndarray]:
            sel = ids[parts[k]]
            images = self.batch.render(sel, first_key=keys[k])
            return self.encoder(images, x_t[parts[k]], sel), images

        futures = [self._pool.submit(lane, k) for k in range(1, self.lanes)]
        threads = numba.get_num_threads()
        numba.set_num_threads(1)   # this thread is a lane too (thread-local setting)
        try:
            results = [lane(0)] + [f.result() for f in futures]
        finally:
            numba.set_num_threads(threads)
        z = np.concatenate([r[0] for r in results])
        return np.concatenate([z, x_t], axis=1), np.concatenate([r[1] for r in results])

    def reset(self) -> np.ndarray:
        self.batch.reset_envs(np.arange(self.num_envs))
        self.encoder.reset()
        x_t = self.batch.x_t()
        obs, self.last_images = self._observe(None, x_t)
        self.last_x_t = x_t
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        res = self.batch.step(self._actions)
        obs, images = self._observe(None, res["x_t"])
        done = res["outcome"] != RUNNING
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        done_ids = np.flatnonzero(done)
        for i in done_ids:
            oc = int(res["outcome"][i])
            infos[i] = {
                "terminal_observation": obs[i].copy(),
                "TimeLimit.truncated": oc == TIMEOUT,
                "episode": {"r": float(res["ep_return"][i]), "l": int(res["ep_length"][i])},
                "outcome": OUTCOME_NAMES[oc],
                "path_m": float(res["ep_path_m"][i]),
                "start_goal_m": float(res["ep_start_goal_m"][i]),
                "trav_m": float(res["trav_m"][i]),
                "map_id": int(res["map_id"][i]),
            }
        x_t = res["x_t"]
        if len(done_ids):
            self.batch.reset_envs(done_ids)
            self.encoder.reset(done_ids)
            x0 = self.batch.x_t(done_ids)
            obs0, img0 = self._observe(done_ids, x0)
            obs[done_ids] = obs0
            images[done_ids] = img0
            x_t = x_t.copy()
            x_t[done_ids] = x0
        self.last_images, self.last_x_t = images, x_t
        return obs, res["reward"], done, infos

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # VecEnv plumbing: one batched simulator, no sub-env objects.
    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*method_args, **method_kwargs)] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def seed(self, seed: int | None = None) -> list[Any]:
        self.batch.rng = np.random.default_rng(seed)
        return [seed] * self.num_envs
