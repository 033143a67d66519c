"""The camera bridge: the simulated depth camera following an external autopilot's reported pose.

A real autopilot's simulator (PX4 SITL, ArduCopter SITL, or `mavrl sim --no-camera` standing in for one) knows
no obstacles and has no camera. The bridge listens to its ground-station link (a GCS heartbeat so PX4 counts it
as one; SET_MESSAGE_INTERVAL for LOCAL_POSITION_NED and ATTITUDE_QUATERNION, which ArduPilot streams only when
asked), places the autopilot's local origin in the world, renders the world at the reported pose with the sim
camera and its noise model (`SimDepthCamera`) and serves the frames on the `mavrl sim` camera socket and wire
format (`CameraServer`, camera_stream.py), which `mavrl fly` reads with [camera] model = "sim".

A frame is stamped with the autopilot's boot time of the pose it shows (the clock of MAVLink time_boot_ms, as
`mavrl sim` stamps its frames) and numbered floor(stamp * fps): one frame per frame period at most, the newest
pose of that period. A pose that fails bridge_pose.py's checks (missing, NaN, out of range, stale, position and
attitude too far apart in time) gives no frame, so the daemon sees stale depth rather than a wrong picture.
Every frame's pose and its clearance to the nearest obstacle (the obstacles exist only here) go to the pose log,
so a flight on an external simulator can be scored.
"""

from __future__ import annotations

import dataclasses
import json
import math
import select
import threading
from pathlib import Path

import numpy as np

from mavrl_deploy.clock import Clock
from mavrl_deploy.config import DroneConfig
from mavrl_deploy.mavlink.link import MavlinkLink
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.records import DepthFrame
from sim_bridge.bridge_pose import BridgeLimits, BridgePose, pose_from_telemetry
from sim_bridge.camera_stream import CameraServer, SimDepthCamera

# Our ids on the autopilot's link: a camera component, and not ArduPilot's SYSID_MYGCS (255 by default), so
# ArduCopter's ground-station failsafe never waits on the bridge's heartbeat.
BRIDGE_SYSTEM_ID = 246
BRIDGE_COMPONENT_ID = mavlink.MAV_COMP_ID_CAMERA
# Ask for the pose streams again this often while no whole pose arrives (ArduPilot after a reboot).
STREAM_REQUEST_EVERY_S = 3.0
# A boot stamp this far below the last frame's is an autopilot reboot: numbering starts again.
REBOOT_BACKSTEP_S = 1.0
# The real-time loop waits at most this long for the next datagram.
IDLE_WAIT_S = 0.005
# No pose for this long after the last one: say so once (no frames go out meanwhile).
SILENCE_REPORT_S = 1.0


class GcsTelemetryLink(MavlinkLink):
    """A MavlinkLink that announces itself as a ground station (MAV_TYPE_GCS): PX4 treats the link as one."""

    def _send_heartbeat(self) -> None:
        self._send(lambda: self._conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))


def open_bridge_link(cfg: DroneConfig, url: str, clock: Clock) -> GcsTelemetryLink:
    """The bridge's link to the autopilot's ground-station port (MavlinkError if it cannot be opened)."""
    link_cfg = dataclasses.replace(cfg.mavlink, url=url, source_system=BRIDGE_SYSTEM_ID,
                                   source_component=BRIDGE_COMPONENT_ID, silence_streams=False)
    return GcsTelemetryLink(link_cfg, clock)


@dataclasses.dataclass
class BridgeStats:
    frames: int = 0
    refused: int = 0                    # frame periods with a new pose that failed the checks
    last_refusal: str = ""
    reboots: int = 0
    stream_requests: int = 0
    contacts: int = 0                   # frames whose pose is within the airframe radius of an obstacle
    min_clearance_m: float = math.inf   # vehicle centre to the nearest obstacle surface over all frames


class CameraBridge:
    """Follow the autopilot on `link`, render at its pose, publish on `camera_address` (None: keep `latest_frame`).

    `tick()` does one step (poll the link, maybe render one frame); `run(stop)` ticks in real time."""

    def __init__(self, cfg: DroneConfig, world, link: MavlinkLink, clock: Clock, *,
                 camera_address: str | None = None, origin_enu_m=(0.0, 0.0, 0.0),
                 limits: BridgeLimits = BridgeLimits(), telemetry_hz: float = 50.0,
                 pose_log: str | Path | None = None, on_refusal=None) -> None:
        origin = np.asarray(origin_enu_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"camera bridge: origin {origin.tolist()}: expected finite ENU metres")
        if not (math.isfinite(telemetry_hz) and telemetry_hz >= 0.0):
            raise ValueError(f"camera bridge: telemetry rate {telemetry_hz} Hz: expected >= 0 (0 = do not ask)")
        self.world = world
        self.link = link
        self.clock = clock
        self.origin_enu_m = origin
        self.limits = limits
        self.telemetry_hz = float(telemetry_hz)
        self.radius_m = float(cfg.airframe.radius_m)
        self.camera = SimDepthCamera(cfg.camera, world, cfg.sim.depth_noise, cfg.sim.seed)
        self.stats = BridgeStats()
        self.latest_frame: DepthFrame | None = None
        self.latest_pose: BridgePose | None = None
        self._on_refusal = on_refusal
        self._last_seq = -1
        self._last_stamp = -math.inf
        self._last_new_stamp = math.nan
        self._next_request_s = -math.inf
        self._last_pose_recv_s = math.nan
        self._pose_log = None
        self.server: CameraServer | None = None
        try:
            if pose_log is not None:
                self._pose_log = open(pose_log, "x", encoding="utf-8")   # never over a log someone recorded
            self._warm_up()
            if camera_address is not None:
                self.server = CameraServer(camera_address)
        except BaseException:
            self.close()
            raise

    def _warm_up(self) -> None:
        """Render and score one pose now: the first call compiles (or loads) the ray caster and the distance
        kernel, which would otherwise hold the first real frame for seconds."""
        start = np.asarray(getattr(self.world, "start_enu_m", (0.0, 0.0, 0.0)), float).reshape(3)
        pose = BridgePose(0.0, start + np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
        self.camera.render(pose, 0, stamp_s=0.0)
        from sim_bridge.world.sdf import distance_to_obstacles

        distance_to_obstacles(self.world, pose.pos_enu_m.reshape(1, 3))

    @property
    def camera_address(self) -> str | None:
        return self.server.address if self.server is not None else None

    def describe(self) -> list[str]:
        """What the bridge follows and serves, one line each."""
        o = self.origin_enu_m
        w, h = self.camera.intrinsics.width_px, self.camera.intrinsics.height_px
        lines = [f"MAVLink: following {self.link.cfg.url} (autopilot system {self.link.cfg.target_system}, "
                 f"as ground station {BRIDGE_SYSTEM_ID}/{BRIDGE_COMPONENT_ID})",
                 f"camera:  {self.camera_address or 'in process'}  ({w}x{h} z16 mm at {self.camera.fps_hz:g} Hz, "
                 "stamped with the autopilot's boot clock)",
                 f"origin:  the autopilot's local origin at world ENU ({o[0]:.2f}, {o[1]:.2f}, {o[2]:.2f}) m"]
        start = np.asarray(getattr(self.world, "start_enu_m", (0.0, 0.0, 0.0)), float) - o
        lines.append(f"world:   {self.world.n_obstacles} obstacles; its start is local ENU ({start[0]:.2f}, "
                     f"{start[1]:.2f}) m")
        goal = getattr(self.world, "goal_enu_m", None)
        if goal is not None:
            g = np.asarray(goal, float) - o
            lines.append(f"goal:    local ENU {g[0]:.2f} {g[1]:.2f} {g[2]:.2f}  (mavrl fly --goal)")
        return lines

    def tick(self) -> DepthFrame | None:
        """Poll the link; render and publish a frame when a new frame period has a pose that passes the checks."""
        self.link.poll()
        now = self.clock.now()
        tm = self.link.telemetry
        self._request_streams(tm, now)
        if tm is None or not math.isfinite(tm.stamp_boot_s) or tm.stamp_boot_s == self._last_new_stamp:
            if now - self._last_pose_recv_s > SILENCE_REPORT_S:     # NaN before the first pose: never
                self._last_pose_recv_s = math.nan
                self._refuse(f"no pose from the autopilot for over {SILENCE_REPORT_S:g} s", count=False)
            return None
        self._last_new_stamp = tm.stamp_boot_s
        self._last_pose_recv_s = now
        if tm.stamp_boot_s < self._last_stamp - REBOOT_BACKSTEP_S:
            self.stats.reboots += 1
            self._last_seq, self._last_stamp = -1, -math.inf
        if math.floor(tm.stamp_boot_s * self.camera.fps_hz + 1e-9) <= self._last_seq:
            return None                      # this frame period has its frame
        pose = pose_from_telemetry(tm, now, self.limits, self.origin_enu_m)
        if isinstance(pose, str):
            self._refuse(pose)
            return None
        seq = int(math.floor(pose.stamp_boot_s * self.camera.fps_hz + 1e-9))
        if seq <= self._last_seq or not pose.stamp_boot_s > self._last_stamp:
            return None
        frame = self.camera.render(pose, seq, stamp_s=pose.stamp_boot_s)
        self._last_seq, self._last_stamp = seq, pose.stamp_boot_s
        self.latest_frame, self.latest_pose = frame, pose
        if self.server is not None:
            self.server.publish(frame)
        self._record(pose, seq)
        return frame

    def run(self, stop: threading.Event) -> None:
        """Tick until `stop` is set, waking for each datagram (or every IDLE_WAIT_S)."""
        fd = self.link.fileno()
        while not stop.is_set():
            self.tick()
            if fd is None:
                stop.wait(IDLE_WAIT_S)
                continue
            try:
                select.select([fd], [], [], IDLE_WAIT_S)
            except (OSError, ValueError):
                stop.wait(IDLE_WAIT_S)

    def _request_streams(self, tm, now: float) -> None:
        if self.telemetry_hz <= 0.0 or tm is None or now < self._next_request_s:
            return
        if self.stats.stream_requests and math.isfinite(tm.pos_t_s) and math.isfinite(tm.att_t_s) \
                and now - min(tm.pos_t_s, tm.att_t_s) < STREAM_REQUEST_EVERY_S:
            return
        for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            self.link.request_message_interval(msg_id, self.telemetry_hz)
        self.stats.stream_requests += 1
        self._next_request_s = now + STREAM_REQUEST_EVERY_S

    def _refuse(self, why: str, count: bool = True) -> None:
        self.stats.refused += count
        if why != self.stats.last_refusal and self._on_refusal is not None:
            self._on_refusal(why)
        self.stats.last_refusal = why

    def _record(self, pose: BridgePose, seq: int) -> None:
        from sim_bridge.world.sdf import distance_to_obstacles

        clearance = float(distance_to_obstacles(self.world, pose.pos_enu_m.reshape(1, 3))[0])
        st = self.stats
        st.frames += 1
        st.min_clearance_m = min(st.min_clearance_m, clearance)
        st.contacts += clearance < self.radius_m
        if self._pose_log is not None:
            self._pose_log.write(json.dumps({
                "seq": seq, "stamp_boot_s": round(pose.stamp_boot_s, 6),
                "pos_enu_m": [round(float(v), 4) for v in pose.pos_enu_m],
                "q_enu_flu": [round(float(v), 6) for v in pose.q_enu_flu],
                "clearance_m": round(clearance, 4) if math.isfinite(clearance) else None}) + "\n")

    def summary(self) -> str:
        st = self.stats
        clear = (f"{st.min_clearance_m:.2f} m" if math.isfinite(st.min_clearance_m)
                 else "none in the world" if st.frames else "none (no frame)")
        return (f"camera bridge: frames {st.frames}, poses refused {st.refused}"
                + (f" (last: {st.last_refusal})" if st.last_refusal else "")
                + f", autopilot reboots {st.reboots}; closest obstacle {clear}, frames in contact {st.contacts}")

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
            self.server = None
        if self._pose_log is not None:
            self._pose_log.close()
            self._pose_log = None
        self.link.close()

    def __enter__(self) -> CameraBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
