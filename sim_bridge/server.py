"""`mavrl sim` in real time: the PX4-like sim autopilot and the depth camera stream, as their own process.

The autopilot (control, physics and telemetry at 250 Hz, paced by the monotonic clock at `speed` x real
time) runs in a thread of this process. The camera renders in a child process, because the numba ray
caster holds the GIL for a whole 848x480 frame (20-45 ms here), which would stall the 4 ms autopilot tick:
a thread here sends the true state to the child when the sim clock passes frame time k / fps_hz, and the
child renders it and publishes it on the camera socket. When rendering falls behind, the child takes the
newest pose and drops the older ones, which shows as a sequence gap. For tests and benchmarks use
`sim_bridge.lockstep.LockstepSim` (everything in one thread, deterministic).
"""

from __future__ import annotations

import math
import multiprocessing
import threading
from pathlib import Path

from mavrl_deploy.clock import Clock, MonotonicClock
from mavrl_deploy.config import DroneConfig
from sim_bridge.autopilots import sim_autopilot_class
from sim_bridge.camera_stream import DEFAULT_CAMERA_ADDRESS, CameraServer, SimDepthCamera
from sim_bridge.px4.ids import DEFAULT_LISTEN, DEFAULT_SEND_TO

CAMERA_START_TIMEOUT_S = 60.0  # a cold numba cache compiles the ray caster in the child first


def load_world_arg(arg: str):
    """`--world SEED_OR_FILE`: an integer seed (generate_world) or a world JSON file."""
    from sim_bridge.world.generator import generate_world
    from sim_bridge.world.model import World

    text = str(arg).strip()
    if text.lstrip("-").isdigit():
        seed = int(text)
        if seed < 0:
            raise ValueError(f"--world {arg}: a seed must be >= 0")
        return generate_world(seed)
    path = Path(text)
    if not path.is_file():
        raise ValueError(f"--world {arg}: neither an integer seed nor an existing world JSON file")
    return World.load(path)


class SimServer:
    """Autopilot + camera stream in real time; `start()`, then `close()` (idempotent)."""

    def __init__(self, config: DroneConfig, world, *, speed: float = 1.0,
                 listen: tuple[str, int] = DEFAULT_LISTEN, send_to: tuple[str, int] | None = DEFAULT_SEND_TO,
                 camera_address: str | None = DEFAULT_CAMERA_ADDRESS, clock: Clock | None = None,
                 on_statustext=None, on_crash=None, signing_key: bytes | None = None,
                 gcs_listen: tuple[str, int] | None = None, gcs_send_to: tuple[str, int] | None = None,
                 autopilot: str = "px4") -> None:
        if not (speed > 0.0 and math.isfinite(speed)):
            raise ValueError(f"SimServer: speed = {speed}; expected > 0")
        self.speed = float(speed)
        self.world = world
        self.autopilot = sim_autopilot_class(autopilot)(
            config, world, clock=clock or MonotonicClock(), listen=listen, send_to=send_to, on_statustext=on_statustext,
            on_crash=on_crash, signing_key=signing_key, gcs_listen=gcs_listen, gcs_send_to=gcs_send_to)
        self.camera_fps_hz = float(config.camera.fps_hz)
        self.camera_size = (config.camera.width_px, config.camera.height_px)
        self.camera_address: str | None = None
        self._stop = threading.Event()
        self._camera_thread: threading.Thread | None = None
        self._camera_proc = None
        self._camera_conn = None
        self.frames_sent = 0
        self.frames_rendered = 0
        self.frames_skipped = 0
        self._closed = False
        if camera_address is not None:
            try:
                self._start_camera_process(config, world, camera_address)
            except BaseException:
                self.close()
                raise

    def _start_camera_process(self, config: DroneConfig, world, address: str) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process with threads and sockets
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_camera_process, name="mavrl-sim-camera", daemon=True,
                           args=(child, config.camera, world.to_dict(), config.sim.depth_noise, config.sim.seed, address))
        proc.start()
        child.close()
        self._camera_proc, self._camera_conn = proc, parent
        if not parent.poll(CAMERA_START_TIMEOUT_S):
            raise RuntimeError(f"sim camera process did not start within {CAMERA_START_TIMEOUT_S:.0f} s")
        try:
            kind, value = parent.recv()
        except EOFError as exc:
            raise RuntimeError("sim camera process exited while starting") from exc
        if kind != "ready":
            raise OSError(f"sim camera process: {value}")
        self.camera_address = value

    def describe(self) -> list[str]:
        """Where the daemon connects, one line each."""
        ap = self.autopilot
        lines = [f"MAVLink: listening on udp {ap.listen_addr[0]}:{ap.listen_addr[1]}"
                 + (f", sending to {ap.send_to[0]}:{ap.send_to[1]}" if ap.send_to else "")
                 + (f"  (connect with --mavlink udpin:{ap.send_to[0]}:{ap.send_to[1]})" if ap.send_to else "")
                 + ("; MAVLink 2 signing on (unsigned or wrongly signed input is dropped)" if ap.signing else "")]
        if ap.gcs_listen_addr is not None:
            gcs = ap.gcs_send_to
            lines.append(f"ground station: listening on udp {ap.gcs_listen_addr[0]}:{ap.gcs_listen_addr[1]}"
                         + (f", sending to {gcs[0]}:{gcs[1]}  (QGroundControl and MAVSDK listen there: "
                            f"udpin://0.0.0.0:{gcs[1]})" if gcs else ""))
        if self.camera_address is not None:
            w, h = self.camera_size
            lines.append(f"camera:  {self.camera_address}  ({w}x{h} z16 mm at {self.camera_fps_hz:g} Hz, "
                         "see sim_bridge/camera_stream.py)")
        else:
            lines.append("camera:  off")
        start = self.autopilot.home_enu_m
        lines.append(f"vehicle: disarmed on the ground at ENU ({start[0]:.2f}, {start[1]:.2f}) m, mode Hold; "
                     f"speed {self.speed:g}x real time")
        goal = getattr(self.world, "goal_enu_m", None)
        if goal is not None:
            lines.append(f"world:   {self.world.n_obstacles} obstacles, goal ENU ({goal[0]:.2f}, {goal[1]:.2f}, "
                         f"{goal[2]:.2f}) m")
        return lines

    def start(self) -> None:
        self.autopilot.start(self.speed)
        if self._camera_conn is not None:
            self._camera_thread = threading.Thread(target=self._camera_loop, name="sim-camera-poses", daemon=True)
            self._camera_thread.start()

    def _camera_loop(self) -> None:
        ap, fps = self.autopilot, self.camera_fps_hz
        seq = max(int(math.ceil(ap.time_s * fps - 1e-9)), 0)
        while not self._stop.is_set():
            t = ap.time_s
            due = seq / fps
            if t < due:
                self._stop.wait(min((due - t) / self.speed, 0.05))
                continue
            seq = max(seq, int(math.floor(t * fps + 1e-9)))  # this thread fell behind: newest frame only
            try:
                self._camera_conn.send((seq, ap.state))
            except (OSError, EOFError, BrokenPipeError):
                return
            self.frames_sent += 1
            seq += 1
    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until close() (or timeout); True if stopped."""
        return self._stop.wait(timeout_s)

    def request_stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._camera_thread is not None:
            self._camera_thread.join(timeout=5.0)
        if self._camera_conn is not None:
            try:
                self._camera_conn.send(None)
                if self._camera_conn.poll(5.0):
                    kind, value = self._camera_conn.recv()
                    if kind == "stats":
                        self.frames_rendered, self.frames_skipped = value
            except (OSError, EOFError, BrokenPipeError):
                pass
            self._camera_conn.close()
        if self._camera_proc is not None:
            self._camera_proc.join(timeout=5.0)
            if self._camera_proc.is_alive():
                self._camera_proc.terminate()
                self._camera_proc.join(timeout=2.0)
        self.autopilot.close()

    def __enter__(self) -> SimServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _camera_process(conn, camera_cfg, world_dict: dict, noise: str, seed: int, address: str) -> None:
    """Child process: render the poses the parent sends ((seq, QuadState); None = stop) and publish them."""
    import signal

    from sim_bridge.world.model import World

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the whole group; the parent stops us
    try:
        camera = SimDepthCamera(camera_cfg, World.from_dict(world_dict), noise, seed)
        server = CameraServer(address)
    except (OSError, ValueError) as exc:
        conn.send(("error", str(exc)))
        return
    rendered = skipped = 0
    try:
        conn.send(("ready", server.address))
        while True:
            try:
                msg = conn.recv()
                while msg is not None and conn.poll():  # rendering fell behind: newest pose only
                    newer = conn.recv()
                    skipped += newer is not None
                    msg = newer
            except EOFError:
                break
            if msg is None:
                break
            seq, state = msg
            server.publish(camera.render(state, seq, stamp_s=state.t_s))
            rendered += 1
        conn.send(("stats", (rendered, skipped)))
    except (OSError, BrokenPipeError):
        pass
    finally:
        server.close()
