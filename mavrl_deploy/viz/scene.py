"""The 3D scene as a foxglove.SceneUpdate: the world's obstacles (a simulated world), the take-off point and the goal.

Obstacle layouts as sim_bridge.world.World holds them: cylinders (x, y, r, h) standing on z = 0, boxes
(cx, cy, cz, hx, hy, hz, yaw), ellipsoids (cx, cy, cz, rx, ry, rz); all in world ENU metres. Colours
match the report's map (trees brown, blocks grey, bushes green).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.viz.transforms import WORLD_FRAME, _timestamp

SCENE_SCHEMA = "foxglove.SceneUpdate"
TREE_RGBA = (0.55, 0.27, 0.07, 1.0)
BLOCK_RGBA = (0.44, 0.50, 0.56, 1.0)
BUSH_RGBA = (0.13, 0.55, 0.13, 0.85)
GOAL_RGBA = (0.90, 0.10, 0.10, 0.45)
START_RGBA = (0.10, 0.30, 0.90, 0.8)
ROUTE_RGBA = (0.95, 0.75, 0.10, 0.9)


@dataclass(frozen=True)
class Obstacles:
    """The world's obstacles (arrays as sim_bridge.world.World holds them); empty arrays for none."""

    cylinders_m: np.ndarray     # (N, 4)
    boxes_m: np.ndarray         # (N, 7)
    ellipsoids_m: np.ndarray    # (N, 6)

    @staticmethod
    def of(world) -> Obstacles:
        return Obstacles(np.asarray(world.cylinders_m, float).reshape(-1, 4), np.asarray(world.boxes_m, float).reshape(-1, 7),
                         np.asarray(world.ellipsoids_m, float).reshape(-1, 6))

    @property
    def count(self) -> int:
        return len(self.cylinders_m) + len(self.boxes_m) + len(self.ellipsoids_m)


@dataclass(frozen=True)
class Mission:
    """What the 3D panel marks always: the take-off point, the goal and its tolerance, in world ENU."""

    start_enu_m: tuple[float, float, float]
    goal_enu_m: tuple[float, float, float] | None     # None: not known at take-off
    goal_tolerance_m: float
    mission_altitude_m: float


def _pose(x: float, y: float, z: float, yaw_rad: float = 0.0):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=float(x), y=float(y), z=float(z)),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw_rad / 2.0), w=math.cos(yaw_rad / 2.0)))


def _color(rgba):
    from foxglove.messages import Color

    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _vec(x: float, y: float, z: float):
    from foxglove.messages import Vector3

    return Vector3(x=float(x), y=float(y), z=float(z))


def obstacle_entities(obstacles: Obstacles, stamp_s: float) -> list:
    """Three entities (trees, blocks, bushes), one primitive per obstacle."""
    from foxglove.messages import CubePrimitive, CylinderPrimitive, SceneEntity, SpherePrimitive

    ts = _timestamp(stamp_s)
    trees = [CylinderPrimitive(pose=_pose(x, y, h / 2.0), size=_vec(2 * r, 2 * r, h), bottom_scale=1.0, top_scale=1.0,
                               color=_color(TREE_RGBA)) for x, y, r, h in obstacles.cylinders_m]
    blocks = [CubePrimitive(pose=_pose(cx, cy, cz, yaw), size=_vec(2 * hx, 2 * hy, 2 * hz), color=_color(BLOCK_RGBA))
              for cx, cy, cz, hx, hy, hz, yaw in obstacles.boxes_m]
    bushes = [SpherePrimitive(pose=_pose(cx, cy, cz), size=_vec(2 * rx, 2 * ry, 2 * rz), color=_color(BUSH_RGBA))
              for cx, cy, cz, rx, ry, rz in obstacles.ellipsoids_m]
    return [SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="obstacles/trees", cylinders=trees),
            SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="obstacles/blocks", cubes=blocks),
            SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="obstacles/bushes", spheres=bushes)]


def mission_entities(mission: Mission, stamp_s: float) -> list:
    """The goal (a sphere of the goal tolerance), the take-off pad, the straight route between them, and labels."""
    from foxglove.messages import (
        CylinderPrimitive,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        SceneEntity,
        SpherePrimitive,
        TextPrimitive,
    )

    ts = _timestamp(stamp_s)
    sx, sy, sz = mission.start_enu_m
    cruise = max(mission.mission_altitude_m, 0.0)
    label = dict(billboard=True, font_size=14.0, scale_invariant=True, color=_color((1.0, 1.0, 1.0, 1.0)))
    out = [SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="mission/takeoff",
                       cylinders=[CylinderPrimitive(pose=_pose(sx, sy, sz + 0.02), size=_vec(0.8, 0.8, 0.04),
                                                    bottom_scale=1.0, top_scale=1.0, color=_color(START_RGBA))],
                       texts=[TextPrimitive(pose=_pose(sx, sy, sz + 0.5), text="take-off", **label)])]
    route = [Point3(x=sx, y=sy, z=sz), Point3(x=sx, y=sy, z=sz + cruise)]
    if mission.goal_enu_m is not None:
        gx, gy, gz = mission.goal_enu_m
        d = 2.0 * mission.goal_tolerance_m
        out.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="mission/goal",
                               spheres=[SpherePrimitive(pose=_pose(gx, gy, gz), size=_vec(d, d, d), color=_color(GOAL_RGBA))],
                               texts=[TextPrimitive(pose=_pose(gx, gy, gz + d), text="goal", **label)]))
        route.append(Point3(x=gx, y=gy, z=gz))
    out.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="mission/route",
                           lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                                                points=route, color=_color(ROUTE_RGBA))]))
    return out


def encode_scene(stamp_s: float, mission: Mission, obstacles: Obstacles | None) -> bytes:
    """foxglove.SceneUpdate (protobuf): the mission markers, and the obstacles when the world is known."""
    from foxglove.messages import SceneUpdate

    entities = mission_entities(mission, stamp_s)
    if obstacles is not None:
        entities += obstacle_entities(obstacles, stamp_s)
    return SceneUpdate(entities=entities).encode()
