"""`mavrl fly --config FILE [--goal E N U]`: the flight daemon against any MAVLink endpoint (the drone, PX4 SITL, `mavrl sim`)."""

from __future__ import annotations

import argparse
import sys

from mavrl_deploy.commands.argtypes import finite_float
from mavrl_deploy.outcome import EXIT_CODES_HELP
from mavrl_deploy.viz.live import add_live_arguments

DESCRIPTION = """\
[flight] start = "pilot" (the default; --start overrides it): never arm, never switch modes by itself. After
the preflight checks it streams stand-by setpoints (hold where the vehicle is) and waits. The pilot takes
off in a position mode and switches to OFFBOARD (PX4) / GUIDED (ArduPilot) by RC switch or ground station:
the daemon flies the autopilot's mission (uploaded from QGroundControl or MAVSDK; --goal when there is
none) waypoint by waypoint with the policy, takes "go to" (MAV_CMD_DO_REPOSITION addressed to it) while
engaged, holds at the last goal, then hands back (Hold / BRAKE). A pilot's switch away releases at once;
it then waits for the next engage and does not exit. Every event goes to the ground station as STATUSTEXT
"mavrl: ..." and into the systemd status line (docs/hardware.md, the operator's checklist).

[flight] start = "auto" (dry runs, the sim, benchmarks): fly one mission: preflight checks, arm in the
companion mode (PX4 OFFBOARD / ArduPilot GUIDED), take off
to [flight] mission_altitude_m, let the policy fly to the goal (E N U metres in the autopilot's local ENU
frame), hover, land. Every failsafe of mavrl_deploy/safety.py applies. The camera comes from [camera] model:
"d435i" = the RealSense (mavrl_deploy/sensors/realsense.py), "sim" = the `mavrl sim` camera socket (--camera).

Under systemd (Type=notify) it sends READY=1, WATCHDOG=1 from the control loop and STATUS lines.
After the flight (log closed) it writes the report beside the log (`mavrl log report`: LOG.html).
SIGTERM or Ctrl-C: land if flying (give up if still on the ground), close the log, exit; a second Ctrl-C
stops commanding at once (the autopilot's offboard-loss failsafe takes over). The last line names the
outcome (arrived, aborted and why, landed by signal, released to the pilot) and the exit status its class
(below; mavrl_deploy/outcome.py, docs/faults.md); start = "pilot" stopped by the signal while waiting is 0.

The goal and the altitude are in the autopilot's local frame (PX4 LOCAL_POSITION_NED turned to ENU: origin where
its estimator started, usually the take-off point; U = height above that origin).
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fly", help="fly a mission with the flight daemon (hardware or any MAVLink endpoint)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog=EXIT_CODES_HELP)
    p.add_argument("--config", required=True, metavar="FILE", help="the drone's calibration file (TOML)")
    p.add_argument("--goal", nargs=3, type=finite_float, metavar=("E", "N", "U"), default=None,
                   help="goal in the autopilot's local ENU frame, metres (U = altitude above the local origin); "
                        "required with start = \"auto\"; with \"pilot\" the autopilot's mission replaces it")
    p.add_argument("--start", choices=("pilot", "auto"), default=None,
                   help="override [flight] start: pilot = wait for the pilot's engage, auto = arm and take off")
    p.add_argument("--log-dir", default=None, metavar="DIR", help="flight log folder (default [logging] directory)")
    p.add_argument("--mavlink", default=None, metavar="URL", help="override [mavlink] url, e.g. udpin:127.0.0.1:14540")
    p.add_argument("--camera", default="unix:/tmp/mavrl-sim-camera.sock", metavar="ADDRESS",
                   help="sim camera address when [camera] model = \"sim\" (default unix:/tmp/mavrl-sim-camera.sock)")
    p.add_argument("--model", default=None, metavar="DIR",
                   help="model folder, relative to the working directory (default: [policy] model_dir, relative to "
                        "the package root)")
    add_live_arguments(p)
    p.set_defaults(func=_run)


def make_depth_source(cfg, args, link, clock):
    """The DepthSource [camera] model names; raises SystemExit-worthy RuntimeError with the fix when unavailable."""
    model = cfg.camera.model
    if model == "sim":
        from mavrl_deploy.sensors.sim import SimCameraSource, telemetry_boot_offset

        return SimCameraSource(args.camera, lambda: telemetry_boot_offset(link))
    if model == "d435i":
        try:
            from mavrl_deploy.sensors.realsense import RealSenseDepthSource
        except ImportError as exc:
            raise RuntimeError(f"[camera] model = \"d435i\" needs mavrl_deploy/sensors/realsense.py and pyrealsense2 "
                               f"(pip install 'mavrl[realsense]'): {exc}") from exc
        return RealSenseDepthSource(cfg.camera, clock, realsense=cfg.realsense)
    raise RuntimeError(f"[camera] model = {model!r} cannot fly: use \"d435i\" on the drone or \"sim\" against `mavrl sim`")


def _run(args: argparse.Namespace) -> int:
    import dataclasses
    import logging
    import signal
    from pathlib import Path

    from mavrl_deploy.clock import MonotonicClock
    from mavrl_deploy.config import load_drone_config
    from mavrl_deploy.flight.stack import build_stack
    from mavrl_deploy.flightlog.format import FlightLogError
    from mavrl_deploy.flightlog.writer import FlightLogWriter, default_log_path
    from mavrl_deploy.manifest import ManifestError
    from mavrl_deploy.mavlink.errors import MavlinkError
    from mavrl_deploy.mavlink.link import MavlinkLink
    from mavrl_deploy.model_fit import check_model_fits_config
    from mavrl_deploy.model_location import describe_model, model_dir_for, model_metadata
    from mavrl_deploy.mpc.controller import AccelMpc
    from mavrl_deploy.outcome import classify
    from mavrl_deploy.policy import OnnxPolicy
    from mavrl_deploy.records import Phase
    from mavrl_deploy.report.metadata import flight_metadata
    from mavrl_deploy.report.page import report_after_flight
    from mavrl_deploy.systemd_notify import SystemdNotifier
    from mavrl_deploy.viz.channels import attach_foxglove_channels
    from mavrl_deploy.viz.live import LiveViewError, start_live

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = load_drone_config(args.config)
    if args.start:
        cfg = dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, start=args.start))
    if args.goal is None and cfg.flight.start != "pilot":
        print("mavrl fly: --goal E N U is required with [flight] start = \"auto\"", file=sys.stderr)
        return 2
    if args.mavlink:
        cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, url=args.mavlink))
    if args.log_dir:
        cfg = dataclasses.replace(cfg, logging=dataclasses.replace(cfg.logging, directory=args.log_dir))
    notifier = SystemdNotifier()
    notifier.status("loading the model and the MPC")
    try:
        policy = OnnxPolicy.load(model_dir_for(args.model, cfg.policy.model_dir), cfg.policy)
        check_model_fits_config(policy.manifest, cfg, str(policy.model_dir))
    except (ManifestError, OSError) as exc:   # a model that does not fit the config is a ManifestError too
        print(f"mavrl fly: cannot load the model: {exc}", file=sys.stderr)
        return 1
    print(f"mavrl fly: {describe_model(policy.model_dir)}", flush=True)
    mpc = AccelMpc(cfg.airframe, cfg.mpc)
    clock = MonotonicClock()
    try:
        link = MavlinkLink(cfg.mavlink, clock)
    except MavlinkError as exc:
        print(f"mavrl fly: {exc}", file=sys.stderr)
        return 1
    try:
        depth = make_depth_source(cfg, args, link, clock)
    except (RuntimeError, ValueError, OSError) as exc:
        link.close()
        print(f"mavrl fly: {exc}", file=sys.stderr)
        return 1
    log_path = default_log_path(cfg.logging, "flight")
    try:
        writer = FlightLogWriter(log_path, clock, cfg.logging,
                                 metadata={"kind": "flight", "config": str(Path(args.config).resolve()), "name": cfg.name,
                                           "goal_enu_m": " ".join(str(g) for g in args.goal or ()),
                                           "start": cfg.flight.start,
                                           **model_metadata(policy.model_dir),
                                           **flight_metadata(cfg, policy, args.goal)})
    except FlightLogError as exc:
        depth.close()
        link.close()
        print(f"mavrl fly: {exc}", file=sys.stderr)
        return 1
    attach_foxglove_channels(writer, cfg, args.goal)
    try:
        live = start_live(args, lambda line: print(f"mavrl fly: {line}", flush=True))
    except (LiveViewError, ValueError) as exc:
        writer.close()
        depth.close()
        link.close()
        print(f"mavrl fly: {exc}", file=sys.stderr)
        return 1
    if live is not None:
        writer.add_sink(live)
    loop = build_stack(cfg, link=link, depth_source=depth, policy=policy, mpc=mpc, log=writer, clock=clock,
                       goal_enu_m=args.goal, notifier=notifier)
    signals = {"n": 0}

    def on_signal(signum, _frame):
        signals["n"] += 1
        if signals["n"] > 1 and signum == signal.SIGINT:
            raise KeyboardInterrupt
        loop.request_abort(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    goal_text = f"goal ENU {args.goal}" if args.goal else "goals from the autopilot's mission"
    print(f"mavrl fly: {cfg.name} on {cfg.mavlink.url}, start = {cfg.flight.start}, {goal_text}, log {log_path}",
          flush=True)
    try:
        result = loop.run()
    except KeyboardInterrupt:
        print("mavrl fly: interrupted twice: stopped commanding (the autopilot's offboard-loss failsafe takes over)",
              file=sys.stderr)
        return 1
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        notifier.close()
        if live is not None:
            live.close()
    report_after_flight(log_path, lambda line: print(f"mavrl fly: {line}", flush=True))
    st = result.stats
    print(f"mavrl fly: ended in {result.phase.value}; tick p50 {st.tick_ms_p50:.2f} ms, p99 {st.tick_ms_p99:.2f} ms, "
          f"overruns {st.overruns}, MPC fallbacks {st.mpc_fallbacks}; log {log_path}", flush=True)
    if cfg.flight.start == "pilot" and result.phase == Phase.ABORTED and signals["n"] > 0:
        print("mavrl fly: outcome stopped by signal while waiting for the pilot", flush=True)
        return 0
    outcome = classify(result.phase, result.events)
    print(outcome.line(), flush=True)
    return outcome.exit_code
