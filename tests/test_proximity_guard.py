"""mavrl_deploy/proximity_guard.py as pure math: the envelope against hand-computed values, and the corridor, the
missing-ground (unknown) rule and the memory on frames rendered by the sim camera (no noise) of a pole, a wall,
a textureless wall (its pixels no data) and open ground."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavrl_deploy.depth import camera_pose
from mavrl_deploy.frames import quat_from_yaw_enu
from mavrl_deploy.proximity_guard import (
    FREE,
    GuardParams,
    ProximityGuard,
    allowed_speed_m_s,
    corridor_distance_m,
    frame_points,
    guided_action,
    proximity_limited_action,
    stopping_distance_m,
)
from mavrl_deploy.records import CameraIntrinsics
from sim_bridge.camera.depth_camera import DepthCamera
from sim_bridge.world.model import World

K = CameraIntrinsics(212, 120, 106.0, 106.0, 106.0, 60.0)
P = GuardParams(radius_m=0.2, margin_m=0.5, latency_s=0.2, decel_m_s2=3.0, depth_min_m=0.2, depth_max_m=10.0,
                unknown_fraction=0.6, memory_s=1.0)
POS = np.array([0.0, 0.0, 2.5])


def world(cylinders=(), boxes=()) -> World:
    return World(np.array(cylinders, float).reshape(-1, 4), np.array(boxes, float).reshape(-1, 7), np.zeros((0, 6)),
                 (-50.0, 50.0, -50.0, 50.0), 20.0, np.zeros(3), np.array([30.0, 0.0, 2.5]))


def render(w: World, pos=POS, yaw=0.0):
    cam_pos, q_cam = camera_pose(pos, quat_from_yaw_enu(yaw), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    return DepthCamera(w, K, noise="off").render(cam_pos, q_cam), cam_pos, q_cam


def textureless(w_with: World, w_without: World, pos=POS):
    """What a stereo camera gives of a wall without texture: its pixels no data, the rest as rendered."""
    d_with, cam_pos, q = render(w_with, pos)
    d_without, _, _ = render(w_without, pos)
    d = d_with.copy()
    d[(d_with > 0) & ((d_without == 0) | (d_with < d_without))] = 0
    d[(d_with == 0) & (d_without > 0)] = 0
    return d, cam_pos, q


def test_envelope_inverts_the_stopping_distance():
    assert stopping_distance_m(2.0, 0.2, 3.0) == pytest.approx(2.0 * 0.2 + 4.0 / 6.0)
    for free in (0.1, 1.0, 3.7, 12.0):
        v = allowed_speed_m_s(free, 0.2, 3.0)
        assert stopping_distance_m(v, 0.2, 3.0) == pytest.approx(free)
    assert allowed_speed_m_s(0.0, 0.2, 3.0) == 0.0 and allowed_speed_m_s(-1.0, 0.2, 3.0) == 0.0
    assert allowed_speed_m_s(math.inf, 0.2, 3.0) == math.inf
    assert allowed_speed_m_s(1.5, 0.0, 3.0) == pytest.approx(3.0)       # v^2 = 2 a f


def test_corridor_takes_the_nearest_point_ahead_within_its_width_and_height():
    pts = np.array([[3.0, 0.5, 2.5], [2.0, 0.8, 2.5], [1.0, 0.0, 4.0], [-1.0, 0.0, 2.5], [4.0, -0.1, 2.0]])
    # The nearest is the point 3 m ahead, 0.5 m to the side: the 0.7 m disc swept along x meets it 0.49 m early.
    assert corridor_distance_m(pts, POS, np.array([1.0, 0.0]), 0.7, 0.7) == pytest.approx(3.0 - math.sqrt(0.24) + 0.7)
    on_axis, beside = np.array([[2.0, 0.0, 2.5]]), np.array([[2.0, 0.65, 2.5]])
    assert corridor_distance_m(on_axis, POS, np.array([1.0, 0.0]), 0.7, 0.7) == pytest.approx(2.0)
    assert corridor_distance_m(beside, POS, np.array([1.0, 0.0]), 0.7, 0.7) > 2.4   # passed, not met head-on
    assert corridor_distance_m(pts, POS, np.array([0.0, 1.0]), 0.7, 0.7) == math.inf
    assert corridor_distance_m(pts[:0], POS, np.array([1.0, 0.0]), 0.7, 0.7) == math.inf


def test_a_thin_pole_ahead_caps_the_speed_and_brakes_when_too_fast():
    g = ProximityGuard(P)
    d, cam, q = render(world(cylinders=[(4.0, 0.1, 0.03, 6.0)]))    # 6 cm across, 4 m ahead
    g.on_frame(d, K, cam, q, 0.0)
    slow = g.check(POS, [1.0, 0.0, 0.0])
    assert slow.kind == "depth" and slow.distance_m == pytest.approx(3.97, abs=0.05)
    assert slow.limit_m_s == pytest.approx(allowed_speed_m_s(slow.distance_m - 0.7, 0.2, 3.0))
    assert not slow.capped and slow.brake is None
    # Without guidance 5 m/s cannot stop before it: brake. With it (the default), a direction 10 deg off is free.
    rigid = ProximityGuard(dataclasses.replace(P, guide_angle_deg=0.0))
    rigid.on_frame(d, K, cam, q, 0.0)
    fast = rigid.check(POS, [5.0, 0.0, 0.0])
    assert fast.capped and fast.brake is not None and "an obstacle 3.9" in fast.brake and fast.guide_enu is None
    turned = g.check(POS, [5.0, 0.0, 0.0])
    assert turned.capped and turned.brake is None and abs(turned.guide_angle_deg) == pytest.approx(10.0)
    assert turned.guide_limit_m_s == math.inf
    assert g.check(POS, [0.0, 2.0, 0.0]).distance_m == math.inf          # not in that direction
    assert g.check(POS, [0.1, 0.0, 0.0]) is FREE                          # no flight direction


def test_open_ground_is_free_and_a_textured_wall_is_at_its_distance():
    g = ProximityGuard(P)
    d, cam, q = render(world())
    g.on_frame(d, K, cam, q, 0.0)
    v = g.check(POS, [3.0, 0.0, 0.0])
    assert v.distance_m == math.inf and not v.capped
    wall = world(boxes=[(5.0, 0.0, 2.5, 0.1, 10.0, 2.5, 0.0)])       # face at x = 4.9
    d, cam, q = render(wall)
    g.on_frame(d, K, cam, q, 0.1)
    v = g.check(POS, [5.0, 0.0, 0.0])                                  # 4.46 m/s may approach 4.2 m free
    assert v.kind == "depth" and v.distance_m == pytest.approx(4.9, abs=0.05) and v.capped


def test_a_textureless_wall_is_unknown_not_free_from_the_ground_it_hides():
    wall = world(boxes=[(5.0, 0.0, 2.5, 0.1, 10.0, 2.5, 0.0)])
    d, cam, q = textureless(wall, world())
    fp = frame_points(d, K, cam, q, 0.0, 0.2, 10.0)
    assert len(fp.points_enu_m) > 0 and fp.ground_missing.mean() > 0.3     # the near ground shows, the rest is gone
    g = ProximityGuard(P)
    g.on_frame(d, K, cam, q, 0.0)
    v = g.check(POS, [5.5, 0.0, 0.0])
    assert v.kind == "unknown" and 4.9 - 0.6 <= v.distance_m <= 4.9 + 0.3 and v.capped and v.brake is not None
    assert "no-data region" in v.brake


def test_a_region_seen_a_moment_ago_that_now_reads_no_data_keeps_its_points():
    high = np.array([0.0, 0.0, 11.0])              # the ground is beyond the 10 m range: no ground cue at all
    wall = world(boxes=[(5.0, 0.0, 6.0, 0.1, 10.0, 6.0, 0.0)])
    g = ProximityGuard(P)
    d, cam, q = render(wall, high)
    g.on_frame(d, K, cam, q, 0.0)
    blank = np.zeros_like(d)                       # the camera now returns nothing at all
    g.on_frame(blank, K, cam, q, 0.5)
    v = g.check(high, [3.0, 0.0, 0.0])
    assert v.kind == "memory" and v.distance_m == pytest.approx(4.9, abs=0.05)
    g.on_frame(blank, K, cam, q, 1.6)              # past memory_s: forgotten
    assert g.check(high, [3.0, 0.0, 0.0]).distance_m == math.inf


def test_the_cap_brakes_along_the_guarded_direction_and_keeps_the_rest():
    from mavrl_deploy.proximity_guard import ProximityVerdict

    east = ProximityVerdict(1.0, np.array([1.0, 0.0]), 3.0, "depth", 2.0)
    # heading north (yaw 90 deg): east is the heading frame's -y (right)
    acc = proximity_limited_action(np.array([1.0, -2.0, 0.3]), math.pi / 2, np.array([2.0, 0.5, 0.0]), east, 3.0)
    np.testing.assert_allclose(acc, [1.0, 3.0, 0.3], atol=1e-12)     # along east: -3 m/s^2; north and up kept
    slow = proximity_limited_action(np.array([1.0, -2.0, 0.3]), math.pi / 2, np.array([0.5, 0.5, 0.0]), east, 3.0)
    np.testing.assert_allclose(slow, [1.0, -2.0, 0.3])                  # under the cap: untouched
    np.testing.assert_allclose(proximity_limited_action(np.ones(3), 0.0, np.array([5.0, 0, 0]), FREE, 3.0), np.ones(3))
    harder = proximity_limited_action(np.array([-4.0, 0.0, 0.0]), 0.0, np.array([2.0, 0.0, 0.0]), east, 3.0)
    np.testing.assert_allclose(harder, [-4.0, 0.0, 0.0])                # a harder brake already asked is kept


def test_approaching_a_textureless_wall_keeps_it_where_it_was_found_when_it_hides_all_the_ground():
    """Closer than ~4.4 m (2.5 m up, the camera's lower edge 29.5 deg down) the wall hides every ground ray in view;
    the frame alone would put it at the nearest ground it can see. The region found further out stays."""
    wall = world(boxes=[(8.0, 0.0, 2.5, 0.1, 10.0, 2.5, 0.0)])          # face at x = 7.9
    g = ProximityGuard(P)
    for i, x in enumerate((1.0, 2.0, 3.0, 4.0, 4.8, 5.5)):
        pos = np.array([x, 0.0, 2.5])
        d, cam, q = textureless(wall, world(), pos)
        g.on_frame(d, K, cam, q, 0.1 * i)
        v = g.check(pos, [2.0, 0.0, 0.0])
        assert v.kind == "unknown" and abs(v.distance_m - (7.9 - x)) < 0.6, (x, v)
    assert g.check(pos, [4.0, 0.0, 0.0]).brake is not None            # 2.4 m ahead: 4 m/s cannot stop in time


def test_flying_where_the_camera_does_not_look_keeps_the_points_seen_a_moment_ago():
    """Facing east past a pole field, the vehicle slides north: the camera sees nothing that way, so the poles seen
    ahead-left a moment ago are what the guard has (a direction out of view counts as no data)."""
    g = ProximityGuard(P)
    poles = world(cylinders=[(1.5, y, 0.03, 6.0) for y in (0.8, 1.6, 2.4)])
    d, cam, q = render(poles)
    g.on_frame(d, K, cam, q, 0.0)
    g.on_frame(*render(world())[0:1], K, cam, q, 0.1)                 # the next frame: the poles out of view
    north = g.check(np.array([1.5, 0.0, 2.5]), [0.0, 2.0, 0.0])
    assert north.kind == "memory" and north.distance_m == pytest.approx(0.8, abs=0.1) and north.brake is not None


def test_guidance_turns_the_commanded_velocity_and_never_steers_by_a_no_data_region():
    """A 1 m wide pillar 3 m ahead: 4 m/s toward it cannot stop, 30 deg to one side is free: the guard turns the
    action there (speed kept, acceleration no larger than the action's or the brake's). The same pillar without a
    return (textureless) is braked for, not steered around: where a no-data region ends is not known."""
    pillar = world(boxes=[(3.5, 0.0, 2.5, 0.5, 0.5, 3.0, 0.0)])       # face at x = 3, y from -0.5 to 0.5
    g = ProximityGuard(P)
    d, cam, q = render(pillar)
    g.on_frame(d, K, cam, q, 0.0)
    v = g.check(POS, [4.0, 0.0, 0.0])
    assert v.kind == "depth" and v.capped and v.brake is None and v.guide_enu is not None
    assert abs(v.guide_angle_deg) == pytest.approx(30.0) and v.guide_limit_m_s > 4.0
    narrow = ProximityGuard(dataclasses.replace(P, guide_angle_deg=20.0))   # 20 deg is not enough: brake
    narrow.on_frame(d, K, cam, q, 0.0)
    assert narrow.check(POS, [4.0, 0.0, 0.0]).brake is not None
    acc = guided_action(np.array([0.0, 0.0, 0.2]), 0.0, np.array([4.0, 0.0, 0.0]), v, 0.1, 3.0)
    v_new = np.array([4.0, 0.0]) + acc[:2] * 0.1
    assert acc[2] == 0.2 and np.linalg.norm(acc[:2]) <= 3.0 + 1e-9
    turned = math.degrees(math.atan2(v_new[1], v_new[0]))
    assert 0.0 < abs(turned) <= 30.0 and np.sign(turned) == np.sign(v.guide_angle_deg)
    np.testing.assert_allclose(guided_action(np.ones(3), 0.0, np.zeros(3), FREE, 0.1, 3.0), np.ones(3))
    blind = ProximityGuard(P)
    d, cam, q = textureless(pillar, world())
    blind.on_frame(d, K, cam, q, 0.0)
    w = blind.check(POS, [5.0, 0.0, 0.0])
    assert w.kind == "unknown" and w.capped and w.guide_enu is None


def test_a_textureless_wall_stays_known_beside_its_edge_where_the_ground_beyond_it_shows():
    """Flying up to a 3 m wide textureless wall and drifting toward its edge: the corridor there holds ground beside
    the wall that shows beyond it, which contradicts nothing behind the wall; the region stays, across the width
    it was found over, and the guard still brakes for it."""
    wall = world(boxes=[(8.0, 0.0, 2.5, 0.1, 1.5, 2.5, 0.0)])          # face at x = 7.9, y from -1.5 to 1.5
    g = ProximityGuard(P)
    for i, x in enumerate((1.0, 2.0, 3.0, 4.0)):
        pos = np.array([x, 0.0, 2.5])
        d, cam, q = textureless(wall, world(), pos)
        g.on_frame(d, K, cam, q, 0.1 * i)
        g.check(pos, [2.0, 0.0, 0.0])
    for i, (x, y) in enumerate(((5.0, 0.5), (6.0, 0.9))):
        pos = np.array([x, y, 2.5])
        d, cam, q = textureless(wall, world(), pos)
        g.on_frame(d, K, cam, q, 0.5 + 0.1 * i)
        v = g.check(pos, [2.0, 0.0, 0.0])
        assert v.kind == "unknown" and v.distance_m < 7.9 - x + 0.6, (x, y, v)
    assert g.check(pos, [3.0, 0.0, 0.0]).brake is not None           # 1.9 m ahead at 3 m/s: brake
