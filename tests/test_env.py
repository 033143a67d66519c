"""The training environment: Eq. 3 kinematics and Eq. 5/6 rewards against hand-computed values, swept collision,
bounds, arrival and timeout on real sim_bridge worlds, and the SB3 VecEnv with the real camera and encoder."""

import math

import numpy as np
import pytest
import torch

from sim_bridge.env import (
    ARRIVED,
    COLLIDED,
    EXCEEDED,
    OBS_DIM,
    RUNNING,
    TIMEOUT,
    EnvConfig,
    KinematicBatch,
    MavrlVecEnv,
    arrival_reward,
    kinematics_step,
    make_map_info,
    progress_reward,
    segment_closest_point,
)
from sim_bridge.world.generator import generate_world
from sim_bridge.world.model import World


def _world(cylinders=()):
    cyl = np.array(cylinders, dtype=float).reshape(-1, 4)
    return World(cyl, np.zeros((0, 7)), np.zeros((0, 6)), (-20.0, 20.0, -2.0, 42.0), 6.0,
                 np.array([0.0, 0.0, 2.5]), np.array([0.0, 30.0, 2.5]), 0, math.inf if len(cyl) == 0 else 5.0)


def _batch(world, n=1, trav=10.0, **cfg):
    return KinematicBatch(n, make_map_info(world, EnvConfig(**cfg), 0, trav_m=trav), EnvConfig(**cfg), seed=0)


def _place(b, i, pos, vel, yaw, goal):
    b.pos[i], b.vel[i], b.yaw[i], b.goal[i] = pos, vel, yaw, goal
    b.prev_accel[i] = 0.0


def test_kinematics_eq3_by_hand():
    # Facing east, 1 m/s forward, +2 m/s^2 forward for 0.1 s: v = 1.2, x advances (1 + 1.2)/2 * 0.1 = 0.11 m.
    p, v, y = kinematics_step(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), np.zeros(1), np.array([[2.0, 0.0, 0.0]]),
                              np.zeros(1), 0.1)
    np.testing.assert_allclose(p, [[0.11, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(v, [[1.2, 0.0, 0.0]])
    # Facing north, body-left velocity moves the drone west; up acceleration climbs.
    p, v, y = kinematics_step(np.zeros((1, 3)), np.array([[0.0, 2.0, 0.0]]), np.full(1, math.pi / 2),
                              np.array([[0.0, 0.0, 1.0]]), np.zeros(1), 0.1)
    np.testing.assert_allclose(p, [[-0.2, 0.0, 0.005]], atol=1e-12)
    # The yaw integrates the rate; the velocity stays in the (rotating) heading frame.
    p, v, y = kinematics_step(np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]), np.zeros(1), np.zeros((1, 3)),
                              np.full(1, 0.6), 0.1)
    assert y[0] == pytest.approx(0.06)
    np.testing.assert_allclose(v, [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(p[0, :2], [0.1 * math.cos(0.03), 0.1 * math.sin(0.03)], atol=1e-12)


def test_progress_reward_eq5_by_hand():
    cfg = EnvConfig()
    # d_hor term ln(10+1); flying 90 deg off the goal direction, sideways (chi' = pi/2), 4 m/s > v_max, d_z = -1.
    x = np.array([[math.log(11.0), 4.0, math.pi / 2, -1.0, 0.0, math.pi / 2, math.pi / 2]])
    # world velocity direction chi' + psi = pi; goal direction pi/2: |pi - pi/2| = pi/2.
    a, a_prev = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0]])
    expected = (-0.001 * math.log(11.0) - 0.003 * (math.pi / 2) - 0.01 * 4.0 - 0.002 * 1.0 - 0.003 * (math.pi / 2)
                - 0.0005 * 1.0)
    assert progress_reward(x, a, a_prev, cfg)[0] == pytest.approx(expected)
    # Below v_max the speed term is off; straight at the goal the heading terms vanish.
    x2 = np.array([[math.log(11.0), 2.0, 0.3, 0.0, 0.0, 0.0, 0.3]])
    assert progress_reward(x2, a_prev, a_prev, cfg)[0] == pytest.approx(-0.001 * math.log(11.0))


def test_arrival_reward_and_closest_point():
    cfg = EnvConfig()
    assert arrival_reward(5.0, cfg) == pytest.approx(2.0)
    assert arrival_reward(1.0, cfg) == pytest.approx(10.0 / 3.0)  # TRAV clipped to the paper's 3-13 m
    assert arrival_reward(float("inf"), cfg) == pytest.approx(10.0 / 13.0)
    q = segment_closest_point(np.array([[0.0, 0.0, 0.0]]), np.array([[2.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 0.0]]))
    np.testing.assert_allclose(q, [[1.0, 0.0, 0.0]])


def test_swept_collision_through_a_thin_tree():
    # A 0.1 m trunk at x = 0.5: a 1 m step from x = 0 to x = 1 passes through it; both end points are clear.
    b = _batch(_world([[0.5, 10.0, 0.1, 8.0]]))
    _place(b, 0, [0.0, 10.0, 2.5], [9.5, 0.0, 0.0], 0.0, [0.0, 30.0, 2.5])
    res = b.step(np.zeros((1, 4)))
    assert res["outcome"][0] == COLLIDED and res["reward"][0] == pytest.approx(-2.0)
    # The same step 0.5 m to the side is clear (0.5 - 0.1 > 0.2 m radius).
    b2 = _batch(_world([[0.5, 10.0, 0.1, 8.0]]))
    _place(b2, 0, [0.0, 10.5, 2.5], [9.5, 0.0, 0.0], 0.0, [0.0, 30.0, 2.5])
    assert b2.step(np.zeros((1, 4)))["outcome"][0] == RUNNING


def test_bounds_arrival_timeout():
    b = _batch(_world(), n=3, trav=5.0)
    _place(b, 0, [0.0, 5.0, 0.35], [0.0, 0.0, -1.0], 0.0, [0.0, 30.0, 2.5])  # sinks below 0.3 m
    _place(b, 1, [0.0, 29.5, 2.5], [4.0, 0.0, 0.0], math.pi / 2, [0.0, 30.0, 2.5])  # passes the goal within the step
    _place(b, 2, [19.9, 5.0, 2.5], [2.0, 0.0, 0.0], 0.0, [0.0, 30.0, 2.5])  # leaves x_max = 20
    res = b.step(np.zeros((3, 4)))
    assert list(res["outcome"]) == [EXCEEDED, ARRIVED, EXCEEDED]
    np.testing.assert_allclose(res["reward"], [-2.0, 10.0 / 5.0, -2.0])
    t = _batch(_world(), n=1, max_episode_s=0.3)
    outcomes = [t.step(np.zeros((1, 4)))["outcome"][0] for _ in range(3)]
    assert outcomes == [RUNNING, RUNNING, TIMEOUT]


def test_spawn_on_a_real_forest_is_clear_and_faces_the_goal():
    from sim_bridge.world.sdf import distance_to_obstacles

    world = generate_world(11, poisson_radius_m=4.0)
    b = KinematicBatch(16, make_map_info(world, EnvConfig(), 11), EnvConfig(), seed=3)
    assert np.all(distance_to_obstacles(world, b.pos) >= 1.3) and np.all(distance_to_obstacles(world, b.goal) >= 1.3)
    gap = b.goal[:, 1] - b.pos[:, 1]
    assert np.all((gap >= 28.0) & (gap <= 34.0))
    bearing = np.arctan2(b.goal[:, 1] - b.pos[:, 1], b.goal[:, 0] - b.pos[:, 0])
    off = np.abs((b.yaw - bearing + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(off <= math.pi / 4 + 1e-9)


def test_vecenv_observation_reset_and_terminal_info(tmp_path):
    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint
    from mavrl_deploy.learning.encoder import FrozenEncoder

    make_random_checkpoint(tmp_path / "ck", seed=2)
    vae, memory, _, _ = load_checkpoint(tmp_path / "ck")
    world = generate_world(12, poisson_radius_m=6.0)
    cfg = EnvConfig(max_episode_s=0.5)
    batch = KinematicBatch(3, make_map_info(world, cfg, 12), cfg, seed=1)
    env = MavrlVecEnv(batch, FrozenEncoder(vae, memory, 3))
    obs = env.reset()
    assert obs.shape == (3, OBS_DIM) and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    np.testing.assert_allclose(obs[:, 256:], batch.x_t())
    assert env.last_images.shape == (3, 256, 256) and env.last_images.dtype == np.uint8
    hover = np.zeros((3, 4), dtype=np.float32)
    for _ in range(4):
        obs, rew, done, infos = env.step(hover)
        assert not done.any()
    obs, rew, done, infos = env.step(hover)  # the 5th step of 0.1 s reaches the 0.5 s timeout
    assert done.all()
    for info in infos:
        assert info["outcome"] == "timeout" and info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (OBS_DIM,) and info["episode"]["l"] == 5
    # After the reset each env's LSTM starts from zero: its z_t equals a fresh encoder's on the same input.
    fresh = FrozenEncoder(vae, memory, 3)
    z = fresh(env.last_images, env.last_x_t)
    np.testing.assert_allclose(obs[:, :256], z, rtol=1e-5, atol=1e-6)
    with torch.inference_mode():
        assert not np.allclose(info["terminal_observation"][:256], z[-1])


def _lane_env(vae, memory, world, cfg, lanes: int, noise: str):
    from mavrl_deploy.depth import preprocess_depth_batch
    from mavrl_deploy.learning.encoder import FrozenEncoder
    from mavrl_deploy.records import TRAINING_CAMERA
    from sim_bridge.camera.training import render_training_batch

    def render(world, pos, yaw, seed=0, step=0):
        return preprocess_depth_batch(render_training_batch(world, pos, yaw, noise=noise, seed=seed, step=step),
                                      TRAINING_CAMERA)

    batch = KinematicBatch(6, make_map_info(world, cfg, 12), cfg, seed=3, render_fn=render)
    return MavrlVecEnv(batch, FrozenEncoder(vae, memory, 6), lanes=lanes)


def test_lanes_give_the_one_lane_observations_and_reproducible_noise(tmp_path):
    """Two lanes (threads that each render + encode half the batch) compute the same thing as one: without camera
    noise the observations match one lane's; with it, two runs of the same seed match each other exactly."""
    from mavrl_deploy.learning.checkpoint import load_checkpoint, make_random_checkpoint

    make_random_checkpoint(tmp_path / "ck", seed=2)
    vae, memory, _, _ = load_checkpoint(tmp_path / "ck")
    world = generate_world(12, poisson_radius_m=6.0)
    cfg = EnvConfig(max_episode_s=0.4)   # episodes end and reset inside the run: the reset path is split too
    act = np.tile(np.array([[0.5, 0.1, 0.0, 0.2]], dtype=np.float32), (6, 1))

    def run(lanes: int, noise: str) -> list[np.ndarray]:
        env = _lane_env(vae, memory, world, cfg, lanes, noise)
        out = [env.reset()]
        for _ in range(7):
            obs, _, done, _ = env.step(act)
            out.append(obs)
        env.close()
        return out

    for a, b in zip(run(1, "off"), run(2, "off"), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    noisy = run(2, "parametric")
    for a, b in zip(noisy, run(2, "parametric"), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(noisy[3], run(1, "off")[3])   # the noise is there


def test_lanes_must_be_positive():
    world = generate_world(12, poisson_radius_m=6.0)
    batch = KinematicBatch(2, make_map_info(world, EnvConfig(), 12), EnvConfig(), seed=0)
    with pytest.raises(ValueError, match="lanes must be >= 1"):
        MavrlVecEnv(batch, None, lanes=0)
