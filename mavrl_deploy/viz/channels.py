"""Adds the Foxglove 3D channels to a flight log: /tf at the telemetry rate and /scene once a second.

Both are taps on /telemetry (FlightLogWriter.add_tap): the flight loop logs telemetry as before and pays one
more queue put per record; the protobuf encoding (the official foxglove schemas from foxglove-sdk) runs on
the log's writer thread. /scene repeats so that a player seeking into the log, or a live client joining late,
gets the scene within a second.

| topic  | schema                     | what                                                          |
|--------|----------------------------|---------------------------------------------------------------|
| /tf    | foxglove.FrameTransforms   | world -> body (the autopilot's pose), body -> camera -> optical |
| /scene | foxglove.SceneUpdate       | take-off point, goal, route; the world's obstacles when known  |
"""

from __future__ import annotations

import numpy as np

from mavrl_deploy.viz.scene import Mission, Obstacles, encode_scene
from mavrl_deploy.viz.transforms import body_transform, camera_mount, encode_transforms

TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
SCENE_PERIOD_S = 1.0


def attach_foxglove_channels(writer, cfg, goal_enu_m, world=None) -> None:
    """Register /tf and /scene on `writer` (a FlightLogWriter) and tap /telemetry for them.

    cfg: DroneConfig (camera mount, goal tolerance, mission altitude); world: a sim_bridge World or None
    (a real flight: the scene then holds the mission only, its take-off point the first telemetry fix); goal_enu_m
    None: not known at take-off (then no goal marker)."""
    from foxglove.messages import FrameTransforms, SceneUpdate

    for topic, msg in ((TF_TOPIC, FrameTransforms), (SCENE_TOPIC, SceneUpdate)):
        schema = msg.get_schema()
        writer.register_encoded_topic(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf")
    mount = camera_mount(cfg.camera.position_body_m, cfg.camera.rpy_body_deg)

    def tf(tm) -> bytes | None:
        body = body_transform(tm.pos_enu_m, tm.q_enu_flu)
        return None if body is None else encode_transforms(tm.t_s, [body, *mount])

    obstacles = Obstacles.of(world) if world is not None else None
    goal = None if goal_enu_m is None else tuple(float(x) for x in np.asarray(goal_enu_m, dtype=float))
    start = {"enu_m": None if world is None else tuple(float(x) for x in world.start_enu_m)}

    def scene(tm) -> bytes | None:
        if start["enu_m"] is None:
            pos = np.asarray(tm.pos_enu_m, dtype=float)
            if not np.all(np.isfinite(pos)):
                return None
            start["enu_m"] = tuple(float(x) for x in pos)
        mission = Mission(start["enu_m"], goal, cfg.flight.goal_tolerance_m, cfg.flight.mission_altitude_m)
        return encode_scene(tm.t_s, mission, obstacles)

    writer.add_tap("/telemetry", TF_TOPIC, tf, nbytes=400)
    writer.add_tap("/telemetry", SCENE_TOPIC, scene, min_period_s=SCENE_PERIOD_S,
                   nbytes=2048 + 200 * (obstacles.count if obstacles is not None else 0))
