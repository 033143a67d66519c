"""Real-time factor of the lockstep simulator (sim autopilot + quadrotor + MAVLink telemetry, with and without
the 848x480 depth camera), on one core, against the bare quadrotor physics in the same run.

What runs is what a dry-run flies: `sim_bridge.lockstep.LockstepSim` in OFFBOARD, fed SET_ATTITUDE_TARGET
(FRD rates + thrust) at 100 Hz over real UDP by a small attitude/altitude hold, with every telemetry stream
(~360 messages per sim second) sent to a UDP socket that the benchmark drains. "rtf" = sim seconds per wall
second: 1 s over the median wall time of one simulated second (the *_overall lines divide the totals), and
the p50/p99 lines are those wall times. The baseline is `Quadrotor.step` alone at the autopilot's 250 Hz
tick (no control, no MAVLink). The camera uses the
calibration's noise model ([sim] depth_noise, "parametric") unless --noise says otherwise.

The process pins itself to one CPU (sched_setaffinity) and numba to one thread, as the target is
"on one core".

    python bench/sim_speed.py            # about a minute
    python bench/sim_speed.py --long     # 4x the simulated time
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # before numba is imported: one core

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS = REPO_ROOT / "bench" / "results" / "sim_speed.json"


def _pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"cpu {cpu}"
    return "unpinned"


class _Companion:
    """Sends 100 Hz rate setpoints over UDP and drains (without parsing) the telemetry, like a thin daemon."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self.received = 0
        self._last: bytes | None = None

    def drain(self) -> None:
        while True:
            try:
                self.sock.recv(65535)
            except BlockingIOError:
                return
            self.received += 1

    def send(self, ap_addr, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ap_addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def command(self, ap_addr, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(ap_addr, self.mav.command_long_encode(1, 1, command, 0, *p))

    def setpoint(self, ap_addr, state, hover: float, alt_m: float, refresh: bool = True) -> None:
        """Velocity-damping hover from the true state, as FRD rates + thrust (what the daemon's MPC sends).

        refresh=False resends the last setpoint: the benchmark's stand-in daemon recomputes at 20 Hz so that
        its own cost stays small next to the simulator's; the autopilot still gets 100 Hz of messages.
        """
        from mavrl_deploy.frames import enu_to_ned, quat_flu_enu_to_frd_ned, quat_to_euler_zyx

        if not refresh and self._last is not None:
            self.sock.sendto(self._last, ap_addr)
            return

        roll, pitch, yaw = quat_to_euler_zyx(quat_flu_enu_to_frd_ned(state.q_enu_flu))
        vn, ve, _ = enu_to_ned(state.vel_enu_m_s)
        a_fwd = -1.5 * (math.cos(yaw) * vn + math.sin(yaw) * ve)
        a_right = -1.5 * (-math.sin(yaw) * vn + math.cos(yaw) * ve)
        acc = 2.0 * (alt_m - state.pos_enu_m[2]) - 2.0 * state.vel_enu_m_s[2]
        thrust = min(max(hover + 0.04 * acc, 0.0), 1.0)
        msg = self.mav.set_attitude_target_encode(
            0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 4.0 * (a_right / 9.81 - roll), 4.0 * (-a_fwd / 9.81 - pitch), 0.0, thrust)
        self._last = msg.pack(self.mav)
        self.sock.sendto(self._last, ap_addr)


def _fly(cfg, world, camera: bool, sim_s: float) -> dict:
    """Take off in OFFBOARD and hover for sim_s seconds; returns per-sim-second wall times and counts."""
    from sim_bridge.lockstep import LockstepSim

    comp = _Companion()
    sim = LockstepSim(cfg, world, camera=camera, send_to=("127.0.0.1", comp.port), seed=1)
    ap = sim.autopilot
    addr = ap.listen_addr
    hover = cfg.airframe.hover_thrust
    dt = 0.01  # 100 Hz setpoints
    # Warm-up (not timed): setpoint stream, OFFBOARD, arm, climb to 2 m; compiles and caches everything.
    for i in range(400):
        comp.setpoint(addr, sim.state, hover if i > 100 else 0.0, 2.0)
        if i == 100:
            comp.command(addr, 176, 1, 6, 0)
            comp.command(addr, 400, 1)
        sim.step(dt)
        comp.drain()
    if not ap.armed or abs(sim.state.pos_enu_m[2] - 2.0) > 0.5:
        raise RuntimeError(f"sim_speed: warm-up flight failed (armed {ap.armed}, z {sim.state.pos_enu_m[2]:.2f} m)")
    frames0, received0 = sim.frames_rendered, comp.received
    per_second = []
    steps_per_s = int(round(1.0 / dt))
    cpu_start = time.process_time()
    t_start = time.perf_counter()
    for _ in range(int(sim_s)):
        t0 = time.perf_counter()
        for i in range(steps_per_s):
            comp.setpoint(addr, sim.state, hover, 2.0, refresh=i % 5 == 0)
            sim.step(dt)
            comp.drain()
        per_second.append(time.perf_counter() - t0)
    wall = time.perf_counter() - t_start
    out = {"wall_s": wall, "cpu_s": time.process_time() - cpu_start, "sim_s": float(int(sim_s)), "per_second_s": per_second,
           "frames": sim.frames_rendered - frames0, "messages": comp.received - received0,
           "z_m": float(sim.state.pos_enu_m[2]), "crash": sim.crash is not None}
    sim.close()
    comp.sock.close()
    return out


def _physics_only(cfg, sim_s: float) -> dict:
    from sim_bridge.quadrotor import Quadrotor

    quad = Quadrotor(cfg.airframe, seed=1, physics_rate_hz=cfg.sim.physics_rate_hz)
    quad.reset((0.0, 0.0, 2.0))
    rates = (0.0, 0.0, 0.0)
    tick = 1.0 / 250.0
    per_second = []
    t_start = time.perf_counter()
    for _ in range(int(sim_s)):
        t0 = time.perf_counter()
        for _ in range(250):
            quad.step_flu(rates, cfg.airframe.hover_thrust, tick)
        per_second.append(time.perf_counter() - t0)
    return {"wall_s": time.perf_counter() - t_start, "sim_s": float(int(sim_s)), "per_second_s": per_second}


def _camera_render_ms(cfg, world, n: int) -> list[float]:
    from sim_bridge.camera_stream import SimDepthCamera
    from sim_bridge.quadrotor import QuadState

    cam = SimDepthCamera(cfg.camera, world, cfg.sim.depth_noise, 0)
    start = np.asarray(world.start_enu_m, dtype=float)
    times = []
    for i in range(n + 1):
        yaw = 0.5 * math.pi + 0.01 * i
        q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        state = QuadState(i / 30.0, np.array([start[0], start[1], 2.0]), np.zeros(3), q, np.zeros(3), 0.0, np.zeros(3))
        t0 = time.perf_counter()
        cam.render(state, i)
        if i:  # the first call may load the numba cache
            times.append((time.perf_counter() - t0) * 1e3)
    return times


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--long", action="store_true", help="4x the simulated time")
    ap.add_argument("--world", type=int, default=3, help="world seed for the camera run (default 3)")
    ap.add_argument("--noise", choices=("off", "parametric", "sgm"), default=None,
                    help="camera noise model (default: the calibration's [sim] depth_noise)")
    args = ap.parse_args(argv)
    pinned = _pin_one_core()
    warnings.simplefilter("ignore", UserWarning)  # the shipped thrust-curve note is not a bench figure

    from mavrl_deploy.config import load_sim_config
    from sim_bridge.world.generator import generate_world

    cfg = load_sim_config()
    if args.noise is not None:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, depth_noise=args.noise))
    k = 4 if args.long else 1
    world = generate_world(args.world)
    t0 = time.perf_counter()
    acc = 0
    for i in range(1_000_000):
        acc += i
    loop_ms = (time.perf_counter() - t0) * 1e3
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    # Not a figure: how busy this (shared) machine was, to read the figures by (an idle core: ~30-60 ms).
    print(f"# machine: load average {load:.2f} on {os.cpu_count()} CPUs, python 1M-add loop {loop_ms:.0f} ms", flush=True)
    print(f"# sim_speed: {pinned}, physics {cfg.sim.physics_rate_hz:g} Hz, telemetry {cfg.sim.telemetry_rate_hz:g} Hz, "
          f"camera {cfg.camera.width_px}x{cfg.camera.height_px} noise {cfg.sim.depth_noise}, world seed {args.world} "
          f"({world.n_obstacles} obstacles)", flush=True)

    phys = _physics_only(cfg, 20 * k)
    no_cam = _fly(cfg, world, camera=False, sim_s=120 * k)
    cam = _fly(cfg, world, camera=True, sim_s=20 * k)
    render = _camera_render_ms(cfg, world, 30 * k)

    def ms(stats, q):
        return float(np.percentile(np.asarray(stats["per_second_s"]) * 1e3, q))

    # The headline real-time factors are 1 s / the median wall time of a simulated second (robust to the
    # other jobs on a shared machine); the *_overall ones divide the totals.
    rtf_phys = 1e3 / ms(phys, 50)
    rtf_no = 1e3 / ms(no_cam, 50)
    rtf_cam = 1e3 / ms(cam, 50)
    figures = {
        "rtf_no_camera": rtf_no,
        "rtf_camera_848x480": rtf_cam,
        "rtf_no_camera_overall": no_cam["sim_s"] / no_cam["wall_s"],
        "rtf_camera_848x480_overall": cam["sim_s"] / cam["wall_s"],
        # Sim seconds per CPU second this process got (user + system): what an uncontended core would give.
        "rtf_no_camera_per_cpu_s": no_cam["sim_s"] / no_cam["cpu_s"],
        "rtf_camera_848x480_per_cpu_s": cam["sim_s"] / cam["cpu_s"],
        "sim_second_wall_ms_p50_no_camera": ms(no_cam, 50),
        "sim_second_wall_ms_p99_no_camera": ms(no_cam, 99),
        "sim_second_wall_ms_p50_camera_848x480": ms(cam, 50),
        "sim_second_wall_ms_p99_camera_848x480": ms(cam, 99),
        "camera_render_ms_p50_848x480": float(np.median(render)),
        "camera_render_ms_p99_848x480": float(np.percentile(render, 99)),
        "rtf_physics_only_baseline": rtf_phys,
        "ratio_no_camera_vs_physics_only": rtf_no / rtf_phys,
        "telemetry_msgs_per_sim_s": no_cam["messages"] / no_cam["sim_s"],
        "camera_frames_per_sim_s": cam["frames"] / cam["sim_s"],
    }
    for name, value in figures.items():
        print(f"{name}={value:.4g}", flush=True)
    if no_cam["crash"] or cam["crash"]:
        print("# warning: the benchmark flight crashed; figures cover a frozen vehicle", file=sys.stderr)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"figures": figures, "pinned": pinned, "long": args.long, "load_average": load,
                                   "python_loop_1m_ms": loop_ms,
                                   "noise": cfg.sim.depth_noise, "world_seed": args.world}, indent=2) + "\n")
    print(f"# wrote {RESULTS.relative_to(REPO_ROOT)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
