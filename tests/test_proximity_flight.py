"""The proximity guard in flight (lockstep sim over real UDP, the shipped model on real ONNX Runtime, real MCAP log).

- a field of thin poles (6 cm across) across the way to the goal: the network flies into them (a pole is a pixel
  or two of its 256x256 view); the guard caps the speed toward them from the raw frame, then brakes;
- a wall without texture, which gives a stereo camera no return at all (its pixels no data, which the network
  reads as far): the guard sees the ground it hides and treats that region as unknown, not free.
Both end without a collision, hovering or landed, with the guard's `proximity` events in the log. The guard off,
the textureless wall is hit, and the pole field is never crossed (`test_without_the_guard_...`, the scenarios'
own checks).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_faults_harness import fly_faulted, small_config

from mavrl_deploy.records import EventCode
from sim_bridge.world.model import World

pytestmark = [pytest.mark.integration, pytest.mark.slow]
SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models" / "default"
GOAL_AHEAD_M = 16.0


def _world(cylinders=(), boxes=()) -> World:
    return World(np.array(cylinders, float).reshape(-1, 4), np.array(boxes, float).reshape(-1, 7), np.zeros((0, 6)),
                 (-20.0, 40.0, -20.0, 20.0), 10.0, np.zeros(3), np.array([GOAL_AHEAD_M, 0.0, 2.5]))


def pole_field() -> World:
    """Staggered rows of 6 cm poles 6-9 m ahead, 0.6 m apart, 24 m wide: no straight way through for a 0.2 m
    airframe, and no way round within the flight."""
    poles = [(x, y + (0.3 if k % 2 else 0.0), 0.03, 6.0) for k, x in enumerate(np.arange(6.0, 9.01, 0.5))
             for y in np.arange(-12.0, 12.01, 0.6)]
    return _world(cylinders=poles)


# Face at x = 8.9, 3 m wide, 6 m high: wide enough to fill the way, narrow enough that the ground beside it stays
# in view (a view of nothing at all is `depth_invalid` already, before any guard).
WALL = (9.0, 0.0, 3.0, 0.1, 1.5, 3.0, 0.0)


class TexturelessWallCamera:
    """The sim camera, except that the wall returns nothing (a stereo pair finds no texture on it): the pixels where
    the wall is the nearest surface are no data; everything else (the ground up to the wall's foot) as rendered."""

    def __init__(self, cfg, world: World, without_wall: World) -> None:
        from sim_bridge.camera.depth_camera import DepthCamera
        from sim_bridge.camera_stream import SimDepthCamera

        self.cam = cfg.camera
        self.noisy = SimDepthCamera(cfg.camera, world, cfg.sim.depth_noise)
        self.clean_with = DepthCamera.from_config(world, cfg.camera, "off")
        self.clean_without = DepthCamera.from_config(without_wall, cfg.camera, "off")

    def frame_time_s(self, seq: int) -> float:
        return self.noisy.frame_time_s(seq)

    def render(self, state, seq: int, stamp_s: float | None = None):
        f = self.noisy.render(state, seq, stamp_s)
        pose = (state.pos_enu_m, state.q_enu_flu, self.cam.position_body_m, self.cam.rpy_body_deg)
        with_wall = self.clean_with.render_body(*pose).astype(np.int32)
        without = self.clean_without.render_body(*pose).astype(np.int32)
        wall = (with_wall > 0) & ((without == 0) | (with_wall < without - 50))
        d = f.depth_mm.copy()
        d[wall] = 0
        return dataclasses.replace(f, depth_mm=d)


def _cfg(guard: bool = True):
    cfg = small_config(brake_timeout_s=4.0, proximity_guard=guard)
    return dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, mission_timeout_s=25.0))


@pytest.fixture(scope="module")
def shipped():
    from mavrl_deploy.dryrun import load_policy_and_mpc, lockstep_config

    return load_policy_and_mpc(lockstep_config(_cfg()), SHIPPED_MODEL)


def _fly(world, tmp_path, shipped, guard=True, textureless=False):
    from mavrl_deploy.dryrun import lockstep_config

    cfg = lockstep_config(_cfg(guard))

    def setup(sim):
        if textureless:
            sim.camera = TexturelessWallCamera(cfg, world, _world())

    return fly_faulted(cfg, world, SHIPPED_MODEL, tmp_path, ahead_m=GOAL_AHEAD_M, policy_mpc=shipped, sim_setup=setup,
                       max_sim_s=70.0)


def _assert_guarded_and_safe(f) -> None:
    sim = f.sim
    assert sim.crash is None, (sim.crash, f.codes())
    logged = [e for e in f.logged_events() if e["code"] == EventCode.PROXIMITY]
    assert logged, f.codes()
    st = sim.state
    landed = not sim.autopilot.armed and st.pos_enu_m[2] < 0.05
    hovering = sim.autopilot.armed and st.pos_enu_m[2] > 1.0 and np.linalg.norm(st.vel_enu_m_s) < 0.5
    assert landed or hovering, (st.pos_enu_m, sim.autopilot.armed, f.codes())
    assert f.loop.stats.tick_errors == 0


def test_the_shipped_model_into_a_field_of_thin_poles_is_stopped_by_the_guard(tmp_path, shipped):
    f = _fly(pole_field(), tmp_path, shipped)
    _assert_guarded_and_safe(f)
    brakes = [e for e in f.result.events if e.code == EventCode.PROXIMITY and e.is_transition]
    assert brakes and all(e.t_s > 0 for e in brakes), f.codes()


def test_the_shipped_model_at_a_textureless_wall_is_stopped_by_the_guard(tmp_path, shipped):
    f = _fly(_world(boxes=[WALL]), tmp_path, shipped, textureless=True)
    _assert_guarded_and_safe(f)
    reasons = " ".join(e["reason"] for e in f.logged_events() if e["code"] == EventCode.PROXIMITY)
    assert "no-data region" in reasons, reasons


def test_without_the_guard_the_shipped_model_collides_with_the_textureless_wall(tmp_path, shipped):
    f = _fly(_world(boxes=[WALL]), tmp_path, shipped, guard=False, textureless=True)
    assert f.sim.crash is not None, f.codes()


def test_without_the_guard_the_pole_field_is_never_crossed(tmp_path, shipped):
    """The scenario's own check: there is no way through, so without the guard the shipped model either collides
    or stops short of the poles until the mission times out (it sees enough of a dense field to stop); it never
    reaches the goal beyond them."""
    f = _fly(pole_field(), tmp_path, shipped, guard=False)
    assert f.sim.crash is not None or EventCode.MISSION_TIMEOUT in f.codes(), f.codes()
    assert f.sim.state.pos_enu_m[0] < 9.0, f.sim.state.pos_enu_m
