"""The Foxglove channels of a flight log (/tf, /scene), read back with the official `mcap` reader and its protobuf
decoder: the transform chain world -> body -> camera resolves at every depth frame's stamp, the scene holds every
obstacle of the world, and the older readers still read the log."""

from __future__ import annotations

import numpy as np
import pytest
from test_flight import build_models, load_parts, mission_goal, small_config

from mavrl_deploy.depth import camera_pose
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.flightlog.schemas import TOPICS
from mavrl_deploy.frames import quat_multiply, quat_rotate
from mavrl_deploy.viz.channels import SCENE_PERIOD_S
from mavrl_deploy.viz.transforms import BODY_FRAME, CAMERA_FRAME, OPTICAL_FRAME, WORLD_FRAME

pytestmark = pytest.mark.integration
# A depth frame is "resolved" when the tree has a world -> body transform this close to its stamp (Foxglove
# interpolates between the two nearest transforms, and holds the nearest past either end); the sim's telemetry
# comes every 20 ms. The first frame is exposed a tick before the first position fix arrives.
TF_MAX_GAP_S = 0.05


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def flown(flight_models, tmp_path_factory):
    """A lockstep flight through a sparse forest: (cfg, world, log path)."""
    from mavrl_deploy.dryrun import fly_lockstep
    from sim_bridge.world.generator import generate_world

    world = generate_world(3, poisson_radius_m=8.0)
    assert world.n_obstacles > 10
    cfg = small_config()
    policy, mpc = load_parts(cfg, flight_models["goal"])
    path = tmp_path_factory.mktemp("fox") / "flight.mcap"
    fly_lockstep(cfg, world, mission_goal(world, cfg, 3.0), policy, mpc, path, max_sim_s=40.0, settle_s=0.0)
    return cfg, world, path


def read_official(path):
    """(transforms by child frame: [(stamp_s, parent, translation, q_wxyz)], scene updates, depth stamps) via mcap."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    tfs: dict[str, list] = {}
    scenes, depth_stamps = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=["/tf", "/scene"]):
            if channel.topic == "/tf":
                assert schema.name == "foxglove.FrameTransforms" and channel.message_encoding == "protobuf"
                for t in decoded.transforms:
                    stamp = t.timestamp.seconds + t.timestamp.nanos * 1e-9
                    tr, r = t.translation, t.rotation
                    tfs.setdefault(t.child_frame_id, []).append(
                        (stamp, t.parent_frame_id, np.array([tr.x, tr.y, tr.z]), np.array([r.w, r.x, r.y, r.z])))
            else:
                assert schema.name == "foxglove.SceneUpdate"
                scenes.append((message.log_time * 1e-9, decoded))
    with FlightLogReader(path) as reader:
        for m in reader.messages(["/depth"]):
            assert m.payload["frame_id"] == OPTICAL_FRAME
            depth_stamps.append(m.payload["timestamp"]["sec"] + m.payload["timestamp"]["nsec"] * 1e-9)
    return tfs, scenes, depth_stamps


def nearest(samples, t):
    return min(samples, key=lambda s: abs(s[0] - t)) if samples else None


def test_transform_chain_resolves_at_every_depth_frame(flown):
    cfg, world, path = flown
    tfs, _, depth_stamps = read_official(path)
    assert len(depth_stamps) > 20
    for child, parent in ((BODY_FRAME, WORLD_FRAME), (CAMERA_FRAME, BODY_FRAME), (OPTICAL_FRAME, CAMERA_FRAME)):
        assert tfs.get(child), f"no transform to {child}"
        assert {s[1] for s in tfs[child]} == {parent}, (child, {s[1] for s in tfs[child]})
    states = [s for s in FlightLogReader(path).states("/telemetry") if np.all(np.isfinite(s.pos_enu_m))]
    for t in depth_stamps:
        body, cam, opt = (nearest(tfs[k], t) for k in (BODY_FRAME, CAMERA_FRAME, OPTICAL_FRAME))
        assert abs(t - body[0]) <= TF_MAX_GAP_S, (t, body[0])
        assert abs(t - cam[0]) <= TF_MAX_GAP_S and abs(t - opt[0]) <= TF_MAX_GAP_S, t
        # Composed, the chain is the camera's optical pose depth.py computes from the same body pose and mount.
        q = quat_multiply(quat_multiply(body[3], cam[3]), opt[3])
        p = body[2] + quat_rotate(body[3], cam[2] + quat_rotate(cam[3], opt[2]))
        tm = next(s for s in states if abs(s.t_s - body[0]) < 1e-6 and np.allclose(s.pos_enu_m, body[2]))
        want_p, want_q = camera_pose(tm.pos_enu_m, tm.q_enu_flu, cfg.camera.position_body_m, cfg.camera.rpy_body_deg)
        np.testing.assert_allclose(p, want_p, atol=1e-6)
        assert abs(abs(float(np.dot(q / np.linalg.norm(q), want_q))) - 1.0) < 1e-9
    # at the telemetry rate: one world -> body transform per /telemetry record with a position
    assert len(tfs[BODY_FRAME]) == len(states)


def test_scene_holds_every_obstacle_goal_and_takeoff(flown):
    cfg, world, path = flown
    _, scenes, _ = read_official(path)
    assert len(scenes) >= 2
    span = scenes[-1][0] - scenes[0][0]
    assert len(scenes) == pytest.approx(span / SCENE_PERIOD_S + 1, abs=2)
    entities = {e.id: e for e in scenes[-1][1].entities}
    trees, blocks, bushes = (entities[f"obstacles/{k}"] for k in ("trees", "blocks", "bushes"))
    got = sorted((c.pose.position.x, c.pose.position.y, c.size.x / 2, c.size.z) for c in trees.cylinders)
    want = sorted(tuple(float(v) for v in row) for row in world.cylinders_m)
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert len(blocks.cubes) == len(world.boxes_m) and len(bushes.spheres) == len(world.ellipsoids_m)
    assert len(trees.cylinders) + len(blocks.cubes) + len(bushes.spheres) == world.n_obstacles
    for c, row in zip(sorted(bushes.spheres, key=lambda s: s.pose.position.x), sorted(world.ellipsoids_m.tolist()), strict=True):
        np.testing.assert_allclose([c.pose.position.x, c.pose.position.y, c.pose.position.z, c.size.x / 2, c.size.y / 2,
                                    c.size.z / 2], row, atol=1e-9)
    goal = mission_goal(world, cfg, 3.0)
    g = entities["mission/goal"].spheres[0]
    np.testing.assert_allclose([g.pose.position.x, g.pose.position.y, g.pose.position.z], goal, atol=1e-9)
    assert g.size.x == pytest.approx(2 * cfg.flight.goal_tolerance_m)
    pad = entities["mission/takeoff"].cylinders[0].pose.position
    np.testing.assert_allclose([pad.x, pad.y], world.start_enu_m[:2], atol=1e-9)


def test_log_with_protobuf_channels_reads_as_before(flown):
    """The JSON reader (mavrl log, finetune, calibrate use it) skips the protobuf channels without a problem."""
    _, _, path = flown
    with FlightLogReader(path) as reader:
        s = reader.summary()
        n = sum(1 for _ in reader.messages())
        frames = sum(1 for _ in reader.depth_frames())
        problems = list(reader.problems)
    assert s.complete and not s.problems and not problems
    assert set(TOPICS) | {"/tf", "/scene"} <= set(s.topics)
    assert n == sum(c for t, c in s.topics.items() if t not in ("/tf", "/scene"))
    assert frames == s.topics["/depth"]


def _panel_ids(node) -> list[str]:
    return [node] if isinstance(node, str) else _panel_ids(node["first"]) + _panel_ids(node["second"])


def test_shipped_layout_opens_3d_depth_plots_and_events_on_logged_topics(flown):
    """docs/foxglove-layout.json: every panel it lays out is configured, and every topic and frame it names is in a log."""
    import json
    import re

    from conftest import REPO_ROOT

    _, _, path = flown
    layout = json.loads((REPO_ROOT / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert sorted(_panel_ids(layout["layout"])) == sorted(panels)
    assert {p.split("!")[0] for p in panels} >= {"3D", "Image", "Plot", "RosOut", "StateTransitions"}
    named = set()
    for cfg in panels.values():
        named |= set(cfg.get("topics", {}))
        named |= {v for k, v in cfg.get("imageMode", {}).items() if k == "imageTopic"}
        named |= {t["cameraInfoTopic"] for t in cfg.get("topics", {}).values() if "cameraInfoTopic" in t}
        named |= {re.match(r"(/[^.\[]+)", p["value"]).group(1) for p in cfg.get("paths", [])}
        if "topicToRender" in cfg:
            named.add(cfg["topicToRender"])
    with FlightLogReader(path) as reader:
        topics = set(reader.summary().topics)
    assert named <= topics, named - topics
    three_d = next(cfg for pid, cfg in panels.items() if pid.startswith("3D!"))
    assert three_d["followTf"] == BODY_FRAME and "/scene" in three_d["topics"]
    assert {f"frame:{f}" for f in (WORLD_FRAME, BODY_FRAME, CAMERA_FRAME, OPTICAL_FRAME)} == set(three_d["transforms"])
