"""The camera bridge (sim_bridge/camera_bridge.py, `mavrl camera-bridge`): the sim depth camera following an
external autopilot's ground-station telemetry, with `mavrl sim --no-camera` standing in for PX4 / ArduPilot SITL.

Input checks are tested on real pymavlink messages through the daemon's own TelemetryParser and over real UDP;
the flights fly the goal-seeking test model (tests/test_flight.py) on an obstacle-free map, in lockstep (the
bridge in the test's thread on the sim's clock) and in real time (three processes: sim, bridge, daemon).
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from test_flight import build_models, mission_goal, small_config, with_autopilot

from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import PACKAGE_ROOT
from mavrl_deploy.dryrun import config_to_toml, free_udp_port
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.frames import enu_to_ned, quat_flu_enu_to_frd_ned, quat_from_yaw_enu
from mavrl_deploy.mavlink.parser import TelemetryParser
from mavrl_deploy.mavlink.wire import mavlink
from sim_bridge.bridge_pose import BridgeLimits, BridgePose, pose_from_telemetry, rotate_by_body_rates
from sim_bridge.world.generator import generate_world

ORIGIN = np.array([10.0, -5.0, 0.0])


class FakeAutopilotWire:
    """A PX4-like sender of real MAVLink 2 bytes (system 1, component 1); the tests choose every field."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def heartbeat(self):
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)

    def local_position(self, boot_ms, pos_enu_m, vel_enu_m_s=(0.0, 0.0, 0.0)):
        p, v = enu_to_ned(np.asarray(pos_enu_m, float)), enu_to_ned(np.asarray(vel_enu_m_s, float))
        return mavlink.MAVLink_local_position_ned_message(boot_ms, *p.tolist(), *v.tolist())

    def attitude(self, boot_ms, q_enu_flu=(1.0, 0.0, 0.0, 0.0), rates_frd=(0.0, 0.0, 0.0)):
        q = quat_flu_enu_to_frd_ned(np.asarray(q_enu_flu, float))
        return mavlink.MAVLink_attitude_quaternion_message(boot_ms, *q.tolist(), *rates_frd, [0.0] * 4)

    def encode(self, msg) -> bytes:
        return msg.pack(self.mav)


def parsed(messages, recv_t_s) -> TelemetryParser:
    """A TelemetryParser fed the messages as they come off the wire (packed, then decoded by pymavlink)."""
    wire, parser = FakeAutopilotWire(), TelemetryParser()
    rx = mavlink.MAVLink(None)
    for msg, t in zip(messages, recv_t_s, strict=True):
        for decoded in rx.parse_buffer(wire.encode(msg)) or []:
            parser.handle(decoded, t)
    return parser


# --- the pose check (pure, on the daemon's parser) ---------------------------------------------------------


def test_a_fresh_pose_is_rendered_at_the_newer_stamp_in_the_world_frame():
    w = FakeAutopilotWire()
    p = parsed([w.heartbeat(), w.local_position(1000, (1.0, 2.0, 3.0), (2.0, 0.0, 0.0)), w.attitude(1020)],
               [5.0, 5.001, 5.021])
    pose = pose_from_telemetry(p.snapshot(), 5.03, BridgeLimits(), ORIGIN)
    assert isinstance(pose, BridgePose), pose
    assert pose.stamp_boot_s == pytest.approx(1.020)          # the attitude is the newer sample
    # the position carried 20 ms forward at 2 m/s east, then placed at the origin's place in the world
    assert np.allclose(pose.pos_enu_m, np.array([1.04, 2.0, 3.0]) + ORIGIN, atol=1e-9)
    assert np.allclose(pose.q_enu_flu, [1.0, 0.0, 0.0, 0.0])


def test_an_older_attitude_turns_forward_by_its_body_rates():
    w = FakeAutopilotWire()
    # yaw rate 1 rad/s in FRD is -1 rad/s about FLU z; the position sample is 40 ms newer
    p = parsed([w.heartbeat(), w.attitude(1000, rates_frd=(0.0, 0.0, 1.0)), w.local_position(1040, (0.0, 0.0, 2.0))],
               [5.0, 5.001, 5.041])
    pose = pose_from_telemetry(p.snapshot(), 5.05, BridgeLimits(), np.zeros(3))
    assert pose.stamp_boot_s == pytest.approx(1.040)
    assert np.allclose(pose.q_enu_flu, quat_from_yaw_enu(-0.04), atol=1e-6)
    assert np.allclose(rotate_by_body_rates(np.array([1.0, 0, 0, 0]), np.zeros(3), 1.0), [1.0, 0, 0, 0])


@pytest.mark.parametrize("case, expect", [
    ("no_attitude", "no ATTITUDE"), ("no_position", "no LOCAL_POSITION_NED"), ("nan_position", "no LOCAL_POSITION_NED"),
    ("huge_position", "beyond"), ("huge_speed", "m/s is beyond"), ("huge_rates", "rad/s are beyond"),
    ("stale", "ms old"), ("skewed", "ms apart"),
])
def test_a_bad_or_stale_pose_gives_no_frame(case, expect):
    w = FakeAutopilotWire()
    pos = {"huge_position": (3e7, 0.0, 1.0)}.get(case, (1.0, 2.0, 3.0))
    vel = (0.0, 1e4, 0.0) if case == "huge_speed" else (0.0, 0.0, 0.0)
    msgs = [w.heartbeat()]
    if case != "no_position":
        msgs.append(w.local_position(1000, (math.nan, 0.0, 0.0) if case == "nan_position" else pos, vel))
    if case != "no_attitude":
        msgs.append(w.attitude(1200 if case == "skewed" else 1010, rates_frd=(1e3, 0.0, 0.0) if case == "huge_rates"
                               else (0.0, 0.0, 0.0)))
    p = parsed(msgs, [5.0 + 0.01 * k for k in range(len(msgs))])
    now = 5.5 if case == "stale" else 5.05
    why = pose_from_telemetry(p.snapshot(), now, BridgeLimits(), np.zeros(3))
    assert isinstance(why, str) and expect in why, why


def test_no_heartbeat_and_bad_limits_are_refused():
    assert "no heartbeat" in pose_from_telemetry(None, 0.0, BridgeLimits(), np.zeros(3))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="max_age_s"):
            BridgeLimits(max_age_s=bad)


# --- the bridge over real UDP --------------------------------------------------------------------------------


def udp_bridge(tmp_path, world):
    """(bridge, send(msg), clock, wire): a CameraBridge on a ManualClock on a free UDP port, and a sender."""
    from sim_bridge.camera_bridge import CameraBridge, open_bridge_link

    cfg, port, clock = small_config(), free_udp_port(), ManualClock(100.0)
    bridge = CameraBridge(cfg, world, open_bridge_link(cfg, f"udpin:127.0.0.1:{port}", clock), clock,
                          pose_log=tmp_path / "poses.jsonl")
    wire, sock = FakeAutopilotWire(), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(*msgs):
        for m in msgs:
            sock.sendto(wire.encode(m), ("127.0.0.1", port))
        time.sleep(0.02)      # loopback delivery, before the bridge drains its socket
    return bridge, send, clock, wire, sock


@pytest.fixture()
def bridge_on_udp(tmp_path):
    bridge, send, clock, wire, sock = udp_bridge(tmp_path, generate_world(1, obstacle_free=True))
    yield bridge, send, clock, wire
    bridge.close()
    sock.close()


def test_the_bridge_renders_fresh_poses_and_refuses_nan_and_late_ones(bridge_on_udp, tmp_path):
    bridge, send, clock, w = bridge_on_udp
    send(w.heartbeat(), w.local_position(1000, (1.0, 0.0, 2.0)), w.attitude(1005))
    frame = bridge.tick()
    assert frame is not None and frame.stamp_s == pytest.approx(1.005) and frame.seq == 30   # floor(1.005 * 30)
    assert np.allclose(bridge.latest_pose.pos_enu_m, [1.0, 0.0, 2.0])
    # a NaN position is dropped by the parser: the newest attitude is then 85 ms newer than the last position, no frame
    clock.advance(0.08)
    send(w.local_position(1080, (math.nan, 0.0, 2.0)), w.attitude(1085))
    assert bridge.tick() is None and bridge.latest_frame is frame and "ms apart" in bridge.stats.last_refusal
    # telemetry that arrives half a second late (the autopilot's stamps lag the receipt): stale, no frame
    clock.advance(0.5)
    send(w.local_position(1120, (1.1, 0.0, 2.0)), w.attitude(1125))
    assert bridge.tick() is None and "ms old" in bridge.stats.last_refusal
    # fresh again: a frame, later stamp and sequence number
    send(w.local_position(1600, (1.2, 0.0, 2.0)), w.attitude(1600))
    clock.advance(0.001)
    later = bridge.tick()
    assert later is not None and later.stamp_s == pytest.approx(1.6) and later.seq == 48
    assert bridge.stats.frames == 2 and bridge.stats.refused == 2
    # then the autopilot falls silent: no frame, and it says so once (not counted as a refused pose)
    clock.advance(1.5)
    assert bridge.tick() is None and "no pose from the autopilot" in bridge.stats.last_refusal
    assert bridge.stats.refused == 2
    assert bridge.stats.stream_requests >= 1       # it asked for the pose streams (ArduPilot sends none unasked)
    bridge.close()
    lines = [json.loads(s) for s in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in lines] == [30, 48] and lines[1]["pos_enu_m"] == [1.2, 0.0, 2.0]
    assert lines[0]["clearance_m"] is None      # an obstacle-free world


def test_the_pose_log_scores_clearance_and_the_frame_sees_the_obstacle(tmp_path):
    """The obstacles exist only in the bridge: a trunk 2.5 m ahead shows in the frame at that depth, and a pose inside
    it is a contact in the pose log and the summary."""
    from sim_bridge.world.model import World

    trunk = World(cylinders_m=np.array([[3.0, 0.0, 0.5, 6.0]]), boxes_m=np.zeros((0, 7)), ellipsoids_m=np.zeros((0, 6)),
                  bounds_xy_m=(-10.0, 10.0, -10.0, 10.0), height_limit_m=6.0, start_enu_m=(0.0, 0.0, 0.0),
                  goal_enu_m=(8.0, 0.0, 2.0))
    bridge, send, clock, w, sock = udp_bridge(tmp_path, trunk)
    try:
        send(w.heartbeat(), w.local_position(1000, (0.0, 0.0, 2.0)), w.attitude(1000))   # facing east, at the trunk
        frame = bridge.tick()
        h, wd = frame.depth_mm.shape
        centre = frame.depth_mm[h // 2 - 2:h // 2 + 3, wd // 2 - 2:wd // 2 + 3].astype(float)
        assert np.median(centre[centre > 0]) == pytest.approx(2500.0, rel=0.1)
        clock.advance(0.1)
        send(w.local_position(1100, (3.2, 0.0, 2.0)), w.attitude(1100))                 # inside the trunk
        assert bridge.tick() is not None
    finally:
        bridge.close()
        sock.close()
    rows = [json.loads(s) for s in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert [r["clearance_m"] for r in rows] == pytest.approx([2.5, -0.3], abs=1e-3)
    assert bridge.stats.contacts == 1 and bridge.stats.min_clearance_m == pytest.approx(-0.3, abs=1e-3)
    assert "closest obstacle -0.30 m, frames in contact 1" in bridge.summary()


def test_camera_bridge_cli_refuses_bad_values(tmp_path, capsys):
    from mavrl_deploy.cli import main

    existing = tmp_path / "poses.jsonl"
    existing.write_text("recorded\n")
    for argv, says in ((["--origin", "1,2"], "--origin"), (["--origin", "nan,0,0"], "--origin"),
                       (["--max-pose-age-ms", "0"], "--max-pose-age-ms"), (["--telemetry-hz", "-1"], "--telemetry-hz"),
                       (["--telemetry-hz", "1e9"], "--telemetry-hz"), (["--world", "-3"], "seed must be >= 0"),
                       (["--camera", "bogus"], "--camera"), (["--mavlink", "udpin:127.0.0.1:99999"], "--mavlink"),
                       (["--pose-log", str(existing)], "exists")):
        args = ["camera-bridge", "--world", "1", "--mavlink", "udpin:127.0.0.1:0", *argv]
        try:
            rc = main(args)
        except SystemExit as exc:
            rc = exc.code
        assert rc == 2, argv
        assert says in capsys.readouterr().err, argv
    assert existing.read_text() == "recorded\n"


# --- flights ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bridge_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


def fly_lockstep_with_bridge(model_dir, out, autopilot: str = "px4"):
    """(LockstepFlight, pose-log rows, true (t, x, y, z) after every step): the sim without a camera, the bridge in
    the loop's thread on the sim's clock following the sim's ground-station link over UDP, the daemon's only depth."""
    from mavrl_deploy.dryrun import fly_lockstep, load_policy_and_mpc, lockstep_config
    from mavrl_deploy.sensors.sim import LockstepDepthSource
    from sim_bridge.camera_bridge import CameraBridge, open_bridge_link

    cfg = lockstep_config(with_autopilot(small_config(), autopilot))
    world = generate_world(1, obstacle_free=True)
    policy, mpc = load_policy_and_mpc(cfg, model_dir)
    gcs_port, parts, truth = free_udp_port(), {}, []
    out.mkdir(parents=True, exist_ok=True)

    def depth_source(sim):
        parts["bridge"] = CameraBridge(cfg, world, open_bridge_link(cfg, f"udpin:127.0.0.1:{gcs_port}", sim.clock),
                                       sim.clock, pose_log=out / "poses.jsonl")
        return LockstepDepthSource(parts["bridge"])     # the bridge's newest frame, as the sim's would be

    def hook(loop, sim, t):
        truth.append((sim.time_s, *sim.state.pos_enu_m))
        parts["bridge"].tick()

    try:
        f = fly_lockstep(cfg, world, mission_goal(world, cfg, 3.0), policy, mpc, out / "flight.mcap",
                         hooks=(hook,), sim_camera=False, gcs_send_to=("127.0.0.1", gcs_port),
                         depth_source_factory=depth_source, max_sim_s=60.0)
    finally:
        if "bridge" in parts:
            parts["bridge"].close()
    return f, [json.loads(s) for s in (out / "poses.jsonl").read_text().splitlines()], np.array(truth)


@pytest.mark.integration
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_lockstep_flight_with_the_bridge_following_the_sims_gcs_link(bridge_models, tmp_path, autopilot):
    """The flight arrives on the bridge's frames alone, and every frame shows the true pose of its stamp; on PX4 and on
    ArduPilot (whose streams start off: the daemon and the bridge each ask for theirs)."""
    f, rows, t = fly_lockstep_with_bridge(bridge_models["goal"], tmp_path, autopilot)
    assert f.result.phase.value == "done" and "goal_reached" in [e.code.value for e in f.result.events]
    assert f.sim.camera is None and f.sim.frames_rendered == 0 and f.sim.crash is None
    stamps = np.array([r["stamp_boot_s"] for r in rows])
    assert len(rows) > 200 and np.all(np.diff(stamps) > 0) and np.all(np.diff([r["seq"] for r in rows]) > 0)
    assert np.median(np.diff(stamps)) == pytest.approx(1 / 30.0, abs=0.01)   # about one frame a 30 Hz period
    keep = (stamps > t[0, 0]) & (stamps < t[-1, 0])
    pos = np.array([r["pos_enu_m"] for r in rows])[keep]
    true_pos = np.stack([np.interp(stamps[keep], t[:, 0], t[:, k]) for k in (1, 2, 3)], axis=1)
    assert np.max(np.linalg.norm(pos - true_pos, axis=1)) < 0.05
    assert np.ptp(pos[:, 0]) > 2.5 and np.ptp(pos[:, 2]) > 1.0    # it followed the take-off and the flight east


@pytest.mark.slow
@pytest.mark.integration
def test_lockstep_flight_with_the_bridge_is_deterministic(bridge_models, tmp_path):
    """Two lockstep flights with the bridge render the same frames at the same poses (the pose logs are equal)."""
    _, first, _ = fly_lockstep_with_bridge(bridge_models["goal"], tmp_path / "a")
    _, second, _ = fly_lockstep_with_bridge(bridge_models["goal"], tmp_path / "b")
    assert len(first) > 200 and first == second


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.flaky(reruns=2)
def test_real_time_dry_run_with_sim_no_camera_and_the_bridge(bridge_models, tmp_path):
    """`mavrl dry-run --camera-bridge`: `mavrl sim --no-camera` + `mavrl camera-bridge` following its ground-station
    link + the daemon's loop, three processes over UDP and the camera socket: the flight arrives on the bridge's
    frames, whose poses follow the telemetry from the start to the goal."""
    cfg = small_config()
    cfg_path, world_path, out = tmp_path / "small.toml", tmp_path / "empty.json", tmp_path / "run"
    cfg_path.write_text(config_to_toml(cfg))
    world = generate_world(1, obstacle_free=True)
    world.save(world_path)
    goal = mission_goal(world, cfg, 3.0)
    r = subprocess.run([sys.executable, "-m", "mavrl_deploy.cli", "dry-run", "--camera-bridge", "--world",
                        str(world_path), "--config", str(cfg_path), "--model", str(bridge_models["goal"]), "--out",
                        str(out), "--goal", *(f"{g:.3f}" for g in goal)],
                       capture_output=True, text=True, timeout=240, env={**os.environ, "PYTHONPATH": str(PACKAGE_ROOT)})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "outcome: arrived" in r.stdout and "camera bridge: frames" in r.stdout
    sim_log = (out / "sim.log").read_text()
    assert "camera:  off" in sim_log and "Takeoff detected" in sim_log
    rows = [json.loads(s) for s in (out / "bridge_poses.jsonl").read_text().splitlines()]
    stamps = np.array([r["stamp_boot_s"] for r in rows])
    assert len(rows) > 100 and np.all(np.diff(stamps) > 0)
    pos = np.array([r["pos_enu_m"] for r in rows])
    assert np.linalg.norm(pos[0, :2] - world.start_enu_m[:2]) < 0.1          # on the ground at the start
    assert pos[:, 2].max() > cfg.flight.mission_altitude_m - 0.5
    assert pos[-1, 0] - pos[0, 0] > 2.5                                      # and flew east to the goal
    # the daemon logged the sim's telemetry with the autopilot's boot stamps: the bridge's frames show those poses
    with FlightLogReader(out / "flight.mcap") as reader:
        tel = [(m.payload["stamp_boot_s"], *m.payload["pos_enu_m"]) for m in reader.messages(["/telemetry"])]
    tel = np.array(sorted(t for t in tel if math.isfinite(t[0]) and math.isfinite(t[1])))
    keep = (stamps > tel[0, 0]) & (stamps < tel[-1, 0])
    logged = np.stack([np.interp(stamps[keep], tel[:, 0], tel[:, k]) for k in (1, 2, 3)], axis=1)
    assert keep.sum() > 100 and np.max(np.linalg.norm(pos[keep] - logged, axis=1)) < 0.1
    assert json.loads((out / "summary.json").read_text())["outcome"] == "arrived"


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.flaky(reruns=2)
def test_mavrl_fly_against_sim_no_camera_through_the_bridge(bridge_models, tmp_path):
    """The three commands as an operator types them: `mavrl sim --no-camera` standing in for PX4 SITL, `mavrl
    camera-bridge` on its ground-station link, `mavrl fly` on its companion link and the bridge's socket: it arrives."""
    import shutil
    import tempfile

    from mavrl_deploy.outcome import EXIT_ARRIVED

    cfg = small_config()
    cfg_path, world_path = tmp_path / "small.toml", tmp_path / "empty.json"
    cfg_path.write_text(config_to_toml(cfg))
    world = generate_world(1, obstacle_free=True)
    world.save(world_path)
    goal = mission_goal(world, cfg, 3.0)
    sock_dir = tempfile.mkdtemp(prefix="mavrl-br-")          # AF_UNIX paths are <= 107 bytes
    camera, daemon_port, gcs_port = f"unix:{sock_dir}/cam.sock", free_udp_port(), free_udp_port()
    mavrl = [sys.executable, "-m", "mavrl_deploy.cli"]
    env = {**os.environ, "PYTHONPATH": str(PACKAGE_ROOT)}
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("sim", "bridge")}
    sim = subprocess.Popen([*mavrl, "sim", "--world", str(world_path), "--config", str(cfg_path), "--no-camera",
                            "--listen", "127.0.0.1:0", "--send-to", f"127.0.0.1:{daemon_port}",
                            "--gcs-send-to", f"127.0.0.1:{gcs_port}"], stdout=logs["sim"], stderr=subprocess.STDOUT,
                           env=env)
    bridge = subprocess.Popen([*mavrl, "camera-bridge", "--world", str(world_path), "--config", str(cfg_path),
                               "--mavlink", f"udpin:127.0.0.1:{gcs_port}", "--camera", camera],
                              stdout=logs["bridge"], stderr=subprocess.STDOUT, env=env)
    try:
        r = subprocess.run([*mavrl, "fly", "--config", str(cfg_path), "--start", "auto", "--mavlink",
                            f"udpin:127.0.0.1:{daemon_port}", "--camera", camera, "--model", str(bridge_models["goal"]),
                            "--log-dir", str(tmp_path / "logs"), "--goal", *(f"{g:.3f}" for g in goal)],
                           capture_output=True, text=True, timeout=240, env=env)
    finally:
        for proc in (bridge, sim):
            proc.terminate()
            proc.wait(timeout=20)
        for f in logs.values():
            f.close()
        shutil.rmtree(sock_dir, ignore_errors=True)
    said = {name: (tmp_path / f"{name}.log").read_text() for name in ("sim", "bridge")}
    assert r.returncode == EXIT_ARRIVED, r.stdout + r.stderr + said["bridge"]
    assert "mavrl fly: outcome arrived" in r.stdout.strip().splitlines()[-1]
    assert "camera:  off" in said["sim"] and "Takeoff detected" in said["sim"]
    frames = int(said["bridge"].split("camera bridge: frames ")[1].split(",")[0])
    assert frames > 100, said["bridge"]
