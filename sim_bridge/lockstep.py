"""In-process, faster-than-real-time lockstep simulation: the sim autopilot and depth camera on one ManualClock.

The same classes as `mavrl sim` (SimAutopilot over real UDP, SimDepthCamera, optionally the CameraServer
socket), but time only moves in `step(dt_s)`: each call runs control, physics and telemetry up to the new
time and renders every camera frame due on the way (frame k at k / fps_hz) at the pose of that moment.
A test or benchmark drives it from one thread, deterministically for a seed.
"""

from __future__ import annotations

from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import DroneConfig
from mavrl_deploy.records import DepthFrame
from sim_bridge.autopilots import sim_autopilot_class
from sim_bridge.camera_stream import CameraServer, SimDepthCamera


class LockstepSim:
    """Autopilot + camera stepped by the caller. `latest_frame` is the newest rendered frame."""

    def __init__(self, config: DroneConfig, world=None, *, listen: tuple[str, int] = ("127.0.0.1", 0),
                 send_to: tuple[str, int] | None = None, camera: bool = True, camera_address: str | None = None,
                 seed: int | None = None, start_enu_m=None, start_yaw_enu_rad: float = 0.0,
                 autopilot: str = "px4", gcs_listen: tuple[str, int] | None = None,
                 gcs_send_to: tuple[str, int] | None = None) -> None:
        """autopilot: which simulated autopilot ("px4" or "ardupilot", sim_bridge.autopilots); gcs_listen /
        gcs_send_to: the PX4 sim's ground-station link (off unless given)."""
        self.clock = ManualClock(0.0)
        gcs = {"gcs_listen": gcs_listen, "gcs_send_to": gcs_send_to} if gcs_listen is not None else {}
        self.autopilot = sim_autopilot_class(autopilot)(config, world, clock=self.clock, listen=listen, send_to=send_to,
                                                        start_enu_m=start_enu_m, start_yaw_enu_rad=start_yaw_enu_rad,
                                                        seed=seed, **gcs)
        self.camera: SimDepthCamera | None = None
        self.camera_server: CameraServer | None = None
        try:
            if camera:
                if world is None:
                    raise ValueError("LockstepSim: camera=True needs a world to render; pass world= or camera=False")
                self.camera = SimDepthCamera(config.camera, world, config.sim.depth_noise,
                                             config.sim.seed if seed is None else seed)
                if camera_address is not None:
                    self.camera_server = CameraServer(camera_address)
        except BaseException:
            self.autopilot.close()
            raise
        self.latest_frame: DepthFrame | None = None
        self.frames_rendered = 0
        self._next_seq = 0

    @property
    def time_s(self) -> float:
        return self.autopilot.time_s

    @property
    def state(self):
        return self.autopilot.state

    @property
    def crash(self):
        return self.autopilot.crash

    def step(self, dt_s: float) -> None:
        """Advance by dt_s, rendering (and publishing) every camera frame due in between."""
        if not dt_s >= 0.0:
            raise ValueError(f"LockstepSim.step: dt_s = {dt_s}; expected >= 0")
        ap = self.autopilot
        t_end = ap.goal_time_s + dt_s
        cam = self.camera
        if cam is not None:
            while cam.frame_time_s(self._next_seq) <= t_end + 1e-12:
                ap.advance_to(cam.frame_time_s(self._next_seq))
                self._render(self._next_seq)
                self._next_seq += 1
        ap.advance_to(t_end)

    def _render(self, seq: int) -> None:
        frame = self.camera.render(self.autopilot.state, seq, stamp_s=self.autopilot.time_s)
        self.latest_frame = frame
        self.frames_rendered += 1
        if self.camera_server is not None:
            self.camera_server.publish(frame)

    def close(self) -> None:
        if self.camera_server is not None:
            self.camera_server.close()
        self.autopilot.close()

    def __enter__(self) -> LockstepSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
