"""Dry runs: the flight daemon's loop against the simulated drone, two processes over UDP (`mavrl dry-run`) or in lockstep.

`dry_run()` starts `mavrl sim` as its own process (PX4-like autopilot over UDP + the depth camera socket),
runs `flight.FlightLoop` in this process against it exactly as `mavrl fly` would (only the endpoints
differ), then writes the MCAP log, a summary (outcome, time, path length, mean and max speed, loop timing
p50/p99, MPC fallbacks) and a PNG of the trajectory over the obstacle map coloured by speed (paper Fig. 4b).

`fly_lockstep()` runs the same loop against `sim_bridge.lockstep.LockstepSim` on a ManualClock (the sim
steps while the loop "sleeps"): deterministic and faster than real time, for tests, fault injection and
benchmarks. This module imports sim_bridge; the flight daemon (`mavrl fly`) does not import it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.clock import MonotonicClock
from mavrl_deploy.config import PACKAGE_ROOT, DroneConfig
from mavrl_deploy.dryrun_report import DryRunSummary, plot_trajectory, sim_log_motor_saturation_pct, summarize
from mavrl_deploy.flight.loop import FlightLoop
from mavrl_deploy.flight.stack import build_stack
from mavrl_deploy.flight.stats import FlightResult
from mavrl_deploy.model_location import model_metadata
from mavrl_deploy.records import EventCode
from mavrl_deploy.report.page import report_after_flight
from sim_bridge.autopilots import sim_kind_for

# The sim process needs a few seconds to import, build its camera child and compile (cached) the ray caster.
SIM_START_TIMEOUT_S = 90.0
# Scheduling niceness of the sim process relative to the daemon (see _lower_priority).
SIM_NICE = 5
# Sim time past the end of the flight that fly_lockstep keeps stepping (so tests see where it settles).
SETTLE_S = 3.0
# free_udp_port draws from the SPAN ports below the ephemeral range, up to TRIES times.
FREE_PORT_SPAN = 12000
FREE_PORT_TRIES = 200
# Lockstep: the largest MPC solve deadline the config allows (MpcConfig.solve_deadline_ms's range).
LOCKSTEP_MPC_DEADLINE_MS = 50.0
MODEL_MISSING_HELP = ("the model folder {path} does not exist (no manifest.json). Train and export one:\n"
                      "  mavrl train all --run-dir runs/main && mavrl train publish --run-dir runs/main\n"
                      "  mavrl export --checkpoint models/default/torch --out models/default\n"
                      "or pass another exported model with --model DIR.")


class DryRunError(RuntimeError):
    """The dry run could not start (no model, the sim did not come up, a port is taken)."""


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nobody holds right now, drawn below the kernel's ephemeral range.

    The caller binds it a moment later, after the sim has bound its own listen socket to port 0: a port from the
    ephemeral range could be handed to the sim in between (seen once in CI: "Address already in use")."""
    lo = _ephemeral_port_low()
    rng = random.Random()
    for _ in range(FREE_PORT_TRIES):
        port = rng.randrange(max(1024, lo - FREE_PORT_SPAN), lo)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:   # everything below taken: any free port
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ephemeral_port_low() -> int:
    """The first port the kernel hands out for bind(port 0) (Linux: ip_local_port_range; 32768 elsewhere)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return max(int(f.read().split()[0]), 1024 + FREE_PORT_SPAN // 4)
    except (OSError, ValueError, IndexError):
        return 32768


def config_to_toml(cfg: DroneConfig) -> str:
    """A DroneConfig as a TOML calibration file that load_config reads back to an equal config."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(float(v))
        return str(v)

    lines = []
    tables = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            tables.append((f.name, v))
        else:
            lines.append(f"{f.name} = {value(v)}")
    for name, table in tables:
        lines.append(f"\n[{name}]")
        hints = typing.get_type_hints(type(table))
        for f in dataclasses.fields(table):
            v = getattr(table, f.name)
            if hints[f.name] is float and isinstance(v, int):
                v = float(v)
            lines.append(f"{f.name} = {value(v)}")
    return "\n".join(lines) + "\n"


# --- the parts both kinds of dry run share --------------------------------------------------------


def resolve_model(model_dir: str | Path) -> Path:
    """The model folder by PolicyConfig.model_dir's rule (an absolute path as is, a relative one against the
    package root; commands make --model absolute first: model_location.py); DryRunError if absent."""
    from mavrl_deploy.policy import resolve_model_dir

    path = resolve_model_dir(model_dir)
    if not (path / "manifest.json").is_file():
        raise DryRunError(MODEL_MISSING_HELP.format(path=path))
    return path


def _model_metadata(policy) -> dict[str, str]:
    """The log's model entries; none for a policy that is not a model folder (the reactive baseline, test doubles)."""
    model_dir = getattr(policy, "model_dir", None)
    if model_dir is None or not (Path(model_dir) / "manifest.json").is_file():
        return {}
    return model_metadata(model_dir)


def load_policy_and_mpc(cfg: DroneConfig, model_dir: str | Path, print_fn=None):
    """(OnnxPolicy, AccelMpc): load and warm up the model, build (or load the cached) MPC; a model that does not fit
    the config (model_fit.py: policy period, action scale, depth preprocessing) is a ModelConfigMismatch; print_fn
    gets the line naming the model loaded and its manifest's sha256."""
    from mavrl_deploy.model_fit import check_model_fits_config
    from mavrl_deploy.model_location import describe_model
    from mavrl_deploy.mpc.controller import AccelMpc
    from mavrl_deploy.policy import OnnxPolicy

    policy = OnnxPolicy.load(resolve_model(model_dir), cfg.policy)
    check_model_fits_config(policy.manifest, cfg, str(policy.model_dir))
    if print_fn is not None:
        print_fn(describe_model(policy.model_dir))
    return policy, AccelMpc(cfg.airframe, cfg.mpc)


# --- lockstep ---------------------------------------------------------------------------------------


class LockstepClock:
    """The flight loop's clock over a LockstepSim: `sleep_until` steps the simulation to that time.

    `hooks` are called after every step with (sim time s); fault-injection tests use them.
    """

    def __init__(self, sim) -> None:
        self.sim = sim
        self.hooks: list[Callable[[float], None]] = []

    def now(self) -> float:
        return self.sim.clock.now()

    def sleep_until(self, t_s: float) -> None:
        dt = t_s - self.now()
        if dt > 0.0:
            self.sim.step(dt)
        for hook in self.hooks:
            hook(self.now())


@dataclass
class LockstepFlight:
    """A lockstep flight's parts, kept so a test can inspect the sim after the loop has ended."""

    result: FlightResult
    sim: object
    loop: FlightLoop
    log_path: Path


def fly_lockstep(cfg: DroneConfig, world, goal_enu_m, policy, mpc, log_path: str | Path, *,
                 hooks: tuple[Callable[[FlightLoop, object, float], None], ...] = (), max_sim_s: float = 120.0,
                 settle_s: float = SETTLE_S, depth_source_factory=None, notifier=None, start_yaw_enu_rad: float = 0.0,
                 log_kind: str = "lockstep", clock_factory: Callable[[object], LockstepClock] | None = None,
                 pilot_start: bool = False, gcs_send_to: tuple[str, int] | None = None,
                 before_flight: Callable[[object], None] | None = None,
                 log_sinks: tuple = (), sim=None, sim_camera: bool = True) -> LockstepFlight:
    """Fly one mission in lockstep over real UDP; `hooks(loop, sim, t_s)` run after every sim step.

    After the loop ends, the sim keeps running `settle_s` more (nobody commanding), so the caller sees
    where the vehicle settles (hovering in the autopilot's failsafe mode, or landed). The sim is closed.
    start_yaw_enu_rad: the sim drone boots with this heading (0 = facing east); log_kind: the log's metadata kind;
    depth_source_factory(sim) / clock_factory(sim): another camera or clock over the sim (fault injection).
    pilot_start: fly `[flight] start = "pilot"` (the hooks play the pilot) instead of the dry run's "auto";
    gcs_send_to: the sim's ground-station link sends there; before_flight(sim): run once before the loop starts
    (e.g. a mission upload while a thread paces the sim).
    log_sinks: get every logged message as written (FlightLogWriter.add_sink: the live view).
    sim: fly against this LockstepSim as it is (the vehicle where it is, in the air or not: a daemon restarted
    mid-flight) on the port it sends to; the caller keeps it and closes it (world and the gcs arguments only
    describe it then).
    sim_camera=False: the sim renders nothing (an external autopilot's stand-in; depth_source_factory gives the camera).
    """
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.mavlink.link import MavlinkLink
    from mavrl_deploy.report.metadata import flight_metadata
    from mavrl_deploy.sensors.sim import LockstepDepthSource
    from mavrl_deploy.viz.channels import attach_foxglove_channels
    from sim_bridge.lockstep import LockstepSim

    owned = sim is None
    if owned:
        port = free_udp_port()
        sim = LockstepSim(cfg, world, listen=("127.0.0.1", 0), send_to=("127.0.0.1", port),
                          start_yaw_enu_rad=start_yaw_enu_rad, autopilot=sim_kind_for(cfg.mavlink.autopilot), camera=sim_camera,
                          gcs_listen=("127.0.0.1", 0) if gcs_send_to is not None else None, gcs_send_to=gcs_send_to)
    else:
        port = sim.autopilot.send_to[1]
    try:
        if before_flight is not None:
            before_flight(sim)
        clock = LockstepClock(sim) if clock_factory is None else clock_factory(sim)
        link = MavlinkLink(dataclasses.replace(cfg.mavlink, url=f"udpin:127.0.0.1:{port}"), clock)
        depth = LockstepDepthSource(sim) if depth_source_factory is None else depth_source_factory(sim)
        writer = FlightLogWriter(log_path, clock, cfg.logging, metadata={"kind": log_kind, "config": cfg.name,
                                                                          **_model_metadata(policy),
                                                                          **flight_metadata(cfg, policy, goal_enu_m, world)})
        attach_foxglove_channels(writer, cfg, goal_enu_m, world)
        for sink in log_sinks:
            writer.add_sink(sink)
        flown = (dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, start="pilot")) if pilot_start
                 else auto_start_config(cfg))
        loop = build_stack(flown, link=link, depth_source=depth, policy=policy, mpc=mpc, log=writer,
                           clock=clock, goal_enu_m=goal_enu_m, notifier=notifier)
        for hook in hooks:
            clock.hooks.append(lambda t, h=hook: h(loop, sim, t))
        result = loop.run(max_duration_s=max_sim_s)
        clock.hooks.clear()
        if settle_s > 0.0:
            sim.step(settle_s)
        return LockstepFlight(result, sim, loop, Path(log_path))
    finally:
        if owned:
            sim.close()


# --- two processes ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class DryRunOutput:
    summary: DryRunSummary
    result: FlightResult
    log_path: Path
    plot_path: Path
    summary_path: Path
    sim_log_path: Path | None        # None in lockstep (the sim runs in this process)
    bridge_log_path: Path | None = None   # the camera bridge's output (camera_bridge=True)


def _sim_command(config_path: Path, world_path: Path, listen_port: int, send_port: int, camera: str | None,
                 autopilot: str = "px4", gcs_port: int | None = None) -> list[str]:
    """camera None: `--no-camera`; gcs_port: the ground-station link sends there (else to the default 14550)."""
    return [sys.executable, "-m", "mavrl_deploy.cli", "sim", "--world", str(world_path), "--config", str(config_path),
            "--listen", f"127.0.0.1:{listen_port}", "--send-to", f"127.0.0.1:{send_port}",
            *(["--no-camera"] if camera is None else ["--camera", camera]), "--autopilot", autopilot,
            *(["--gcs-send-to", f"127.0.0.1:{gcs_port}"] if gcs_port is not None else [])]


def _bridge_command(config_path: Path, world_path: Path, gcs_port: int, camera: str, pose_log: Path) -> list[str]:
    """`mavrl camera-bridge` following the sim's ground-station link and serving the camera socket."""
    return [sys.executable, "-m", "mavrl_deploy.cli", "camera-bridge", "--world", str(world_path), "--config",
            str(config_path), "--mavlink", f"udpin:127.0.0.1:{gcs_port}", "--camera", camera, "--pose-log", str(pose_log)]


def auto_start_config(cfg: DroneConfig) -> DroneConfig:
    """A dry run is one command: it arms, takes off, flies and lands by itself (`[flight] start = "auto"`), whatever
    the config file says for the real drone."""
    return dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, start="auto"))


def dry_run(cfg: DroneConfig, world, out_dir: str | Path, *, goal_enu_m=None, model_dir: str | Path | None = None,
            max_flight_s: float | None = None, print_fn=print, policy=None, mpc=None,
            notifier=None, report: bool = True, log_sinks: tuple = (), camera_bridge: bool = False) -> DryRunOutput:
    """Start `mavrl sim` as its own process, fly the flight loop against it over UDP, summarise and plot.

    camera_bridge=True: the sim runs without its camera (`--no-camera`, as an external autopilot's SITL would) and
    `mavrl camera-bridge`, a third process, renders the depth at the pose the sim reports on its ground-station link
    (bridge.log, bridge.pid and bridge_poses.jsonl: each frame's pose and obstacle clearance).

    goal_enu_m defaults to the world's goal; model_dir to cfg.policy.model_dir. `policy`/`mpc` may be passed
    in already loaded (benchmarks fly many maps with one). Writes flight.mcap, summary.json, trajectory.png,
    sim.log, sim.pid and world.json to out_dir, and (report=True) the after-flight report flight.html.
    """
    from mavrl_deploy.flightlog.writer import FlightLogWriter
    from mavrl_deploy.mavlink.link import MavlinkLink
    from mavrl_deploy.report.metadata import flight_metadata
    from mavrl_deploy.sensors.sim import SimCameraSource, telemetry_boot_offset
    from mavrl_deploy.viz.channels import attach_foxglove_channels

    goal = np.asarray(world.goal_enu_m if goal_enu_m is None else goal_enu_m, dtype=float)
    if policy is None or mpc is None:
        policy, mpc = load_policy_and_mpc(cfg, model_dir if model_dir is not None else cfg.policy.model_dir, print_fn)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world_path, config_path = out / "world.json", out / "sim_config.toml"
    world.save(world_path)
    config_path.write_text(config_to_toml(cfg), encoding="utf-8")
    sock_dir = Path(tempfile.mkdtemp(prefix="mavrl-dry-"))   # short path: AF_UNIX addresses are <= 107 bytes
    camera = f"unix:{sock_dir / 'camera.sock'}"
    sim_port, daemon_port = free_udp_port(), free_udp_port()
    gcs_port = free_udp_port() if camera_bridge else None
    sim_log, bridge_log, pose_log = out / "sim.log", out / "bridge.log", out / "bridge_poses.jsonl"
    if camera_bridge and pose_log.exists():
        raise DryRunError(f"{pose_log} exists (a camera bridge's pose log): choose another output folder")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PACKAGE_ROOT), env.get("PYTHONPATH")]))
    clock = MonotonicClock()
    log_path = out / "flight.mcap"
    with open(sim_log, "wb") as sim_out:
        proc = subprocess.Popen(_sim_command(config_path, world_path, sim_port, daemon_port,
                                             None if camera_bridge else camera, sim_kind_for(cfg.mavlink.autopilot),
                                             gcs_port), stdout=sim_out,
                                stderr=subprocess.STDOUT, env=env, start_new_session=True, preexec_fn=_lower_priority)
    (out / "sim.pid").write_text(f"{proc.pid}\n")     # so whoever kills this process can stop the sim too
    bridge = None
    if camera_bridge:
        with open(bridge_log, "wb") as bridge_out:
            bridge = subprocess.Popen(_bridge_command(config_path, world_path, gcs_port, camera, pose_log),
                                      stdout=bridge_out, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                      preexec_fn=_lower_priority)
        (out / "bridge.pid").write_text(f"{bridge.pid}\n")
    try:
        link = MavlinkLink(dataclasses.replace(cfg.mavlink, url=f"udpin:127.0.0.1:{daemon_port}"), clock)
        depth = SimCameraSource(camera, lambda: telemetry_boot_offset(link), clock)
        try:
            _wait_for_sim(proc, link, depth, sim_log, *((bridge, bridge_log) if bridge is not None else ()))
        except BaseException:
            depth.close()
            link.close()
            raise
        writer = FlightLogWriter(log_path, clock, cfg.logging,
                                 metadata={"kind": "dry-run", "config": cfg.name, "world_seed": str(world.seed),
                                           "goal_enu_m": json.dumps(goal.tolist()),
                                           **_model_metadata(policy),
                                           **flight_metadata(cfg, policy, goal, world)})
        attach_foxglove_channels(writer, cfg, goal, world)
        for sink in log_sinks:
            writer.add_sink(sink)
        loop = build_stack(auto_start_config(cfg), link=link, depth_source=depth, policy=policy, mpc=mpc, log=writer,
                           clock=clock, goal_enu_m=goal, notifier=notifier)
        previous = signal.getsignal(signal.SIGTERM) if _main_thread() else None
        if previous is not None:
            signal.signal(signal.SIGTERM, lambda *_: loop.request_abort("SIGTERM"))
        try:
            result = loop.run(max_duration_s=max_flight_s or cfg.flight.mission_timeout_s + 60.0)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    finally:
        if bridge is not None:
            _stop(bridge)
        _stop(proc)
        shutil.rmtree(sock_dir, ignore_errors=True)
    sim_text = sim_log.read_text(errors="replace")
    summary = summarize(result, world, goal, cfg.airframe.radius_m, crashed="Crash detected" in sim_text,
                        motor_saturation_pct=sim_log_motor_saturation_pct(sim_text))
    plot_path = out / "trajectory.png"
    plot_trajectory(world, result, goal, plot_path,
                    title=f"dry run, world seed {world.seed} (Poisson r = {world.poisson_radius_m:.1f} m): {summary.outcome}")
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps({**summary.as_dict(), "stats": result.stats.as_dict()}, indent=2, default=str))
    for line in summary.lines():
        print_fn(line)
    print_fn(f"log {log_path}, plot {plot_path}, summary {summary_path}")
    if report:
        report_after_flight(log_path, print_fn)
    if EventCode.LOOP_STARVED in result.event_codes():
        print_fn("this machine could not run the loop in real time beside the sim (loop_starved above): "
                 "`mavrl dry-run --lockstep` flies the same loop with the sim stepping while the loop waits")
    if bridge is not None:
        said = bridge_log.read_text(errors="replace").strip().splitlines()
        print_fn(said[-1] if said else "camera bridge: no output")
    return DryRunOutput(summary, result, log_path, plot_path, summary_path, sim_log, bridge_log if bridge else None)


def lockstep_config(cfg: DroneConfig) -> DroneConfig:
    """cfg for a lockstep flight: time is virtual there, so the MPC's wall-clock solve deadline (whose misses on a
    loaded machine swap in the geometric fallback) is lifted to the largest the config allows."""
    return dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_deadline_ms=LOCKSTEP_MPC_DEADLINE_MS))


def dry_run_lockstep(cfg: DroneConfig, world, out_dir: str | Path, *, goal_enu_m=None, model_dir: str | Path | None = None,
                     max_flight_s: float | None = None, print_fn=print, policy=None, mpc=None,
                     title: str = "lockstep dry run", report: bool = True, log_sinks: tuple = ()) -> DryRunOutput:
    """`dry_run` against the in-process lockstep sim (`fly_lockstep`: the same loop, MAVLink over UDP, camera,
    MPC and supervisor, the sim stepping while the loop sleeps): deterministic, and it flies on a machine too
    busy for real time. Writes flight.mcap, summary.json, trajectory.png, world.json and flight.html to out_dir.
    `policy`/`mpc` passed in must come from lockstep_config(cfg)."""
    goal = np.asarray(world.goal_enu_m if goal_enu_m is None else goal_enu_m, dtype=float)
    cfg = lockstep_config(cfg)
    if policy is None or mpc is None:
        policy, mpc = load_policy_and_mpc(cfg, model_dir if model_dir is not None else cfg.policy.model_dir, print_fn)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world.save(out / "world.json")
    f = fly_lockstep(cfg, world, goal, policy, mpc, out / "flight.mcap",
                     max_sim_s=max_flight_s or cfg.flight.mission_timeout_s + 60.0, log_kind="dry-run-lockstep",
                     log_sinks=log_sinks)
    summary = summarize(f.result, world, goal, cfg.airframe.radius_m, crashed=f.sim.crash is not None,
                        motor_saturation_pct=100.0 * f.sim.autopilot.quad.motor_stats.saturated_fraction)
    plot_path, summary_path = out / "trajectory.png", out / "summary.json"
    plot_trajectory(world, f.result, goal, plot_path,
                    title=f"{title}, world seed {world.seed} (Poisson r = {world.poisson_radius_m:.1f} m): {summary.outcome}")
    summary_path.write_text(json.dumps({**summary.as_dict(), "stats": f.result.stats.as_dict()}, indent=2, default=str))
    for line in summary.lines():
        print_fn(line)
    print_fn(f"log {f.log_path}, plot {plot_path}, summary {summary_path}")
    if report:
        report_after_flight(f.log_path, print_fn)
    return DryRunOutput(summary, f.result, f.log_path, plot_path, summary_path, None)


def _lower_priority() -> None:
    """In the sim's child before exec: on the drone the autopilot and the camera have their own processors, so
    on a shared dry-run machine the daemon, not the simulator, should win the CPU (the sim then drops camera
    frames, which the supervisor handles as stale depth, as it would a real camera's)."""
    os.nice(SIM_NICE)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _wait_for_sim(proc: subprocess.Popen, link, depth, sim_log: Path, bridge: subprocess.Popen | None = None,
                  bridge_log: Path | None = None) -> None:
    """Until the sim's heartbeat and first camera frame arrive (or it, or the camera bridge, dies / times out)."""
    deadline = time.monotonic() + SIM_START_TIMEOUT_S
    while time.monotonic() < deadline:
        for name, p, log in (("sim", proc, sim_log), ("camera bridge", bridge, bridge_log)):
            if p is not None and p.poll() is not None:
                raise DryRunError(f"the {name} process exited with status {p.returncode}; its output:\n"
                                  + log.read_text(errors="replace")[-2000:])
        link.poll()
        if link.telemetry is not None and depth.latest() is not None:
            return
        time.sleep(0.02)
    raise DryRunError(f"no heartbeat and camera frame from the sim within {SIM_START_TIMEOUT_S:.0f} s; its output:\n"
                      + sim_log.read_text(errors="replace")[-2000:])


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
