"""`mavrl camera-bridge`: the simulated depth camera following an external autopilot (PX4 / ArduPilot SITL)."""

from __future__ import annotations

import argparse

from mavrl_deploy.commands.argtypes import finite_float, positive_float

# The fastest pose stream worth asking for (PX4 and ArduPilot cap message rates well below it).
MAX_TELEMETRY_HZ = 500.0

DESCRIPTION = """\
Render the simulated D435i depth camera at the pose an external autopilot reports, and serve it to
`mavrl fly` ([camera] model = "sim") on the same socket and wire format as `mavrl sim`.

The autopilot's simulator (PX4 SITL, ArduCopter SITL, or `mavrl sim --no-camera`) knows no obstacles:
they exist only in this camera. The bridge reads LOCAL_POSITION_NED and ATTITUDE_QUATERNION from the
autopilot's ground-station link (it sends a ground-station heartbeat, and asks for both streams with
SET_MESSAGE_INTERVAL, which ArduPilot needs), places the autopilot's local origin at --origin in the
world, renders each frame at the newest pose and stamps it with the autopilot's boot time of that pose.
A pose that is missing, NaN, out of range, older than --max-pose-age-ms, or whose position and attitude
stamps lie more than --max-skew-ms apart gives no frame (the daemon then sees stale depth).

Every frame's pose and its distance to the nearest obstacle go to --pose-log (JSON lines) to score the
flight; a summary (frames, poses refused, closest obstacle, frames in contact) is printed at the end.

  PX4 SITL:        mavrl camera-bridge --world 3 --mavlink udpin:127.0.0.1:14550
  ArduCopter SITL: mavrl camera-bridge --world 3 --mavlink tcp:127.0.0.1:5763
  mavrl sim:       mavrl sim --world 3 --no-camera & mavrl camera-bridge --world 3
then `mavrl fly --config calibration/sim.toml --start auto --goal E N U` (the goal the bridge prints).
Stop with Ctrl-C (SIGINT) or SIGTERM. docs/px4.md and docs/ardupilot.md give the whole procedure.
"""


def _origin(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected E,N,U in metres, e.g. 0,0,0")
    return tuple(finite_float(p.strip()) for p in parts)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("camera-bridge", help="the sim depth camera following an external autopilot's pose "
                                             "(PX4 / ArduPilot SITL), served as `mavrl sim` serves it",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", required=True, metavar="SEED_OR_FILE",
                   help="an integer seed for a generated forest, or a world JSON file")
    p.add_argument("--mavlink", default="udpin:127.0.0.1:14550", metavar="URL",
                   help="the autopilot's ground-station link (default udpin:127.0.0.1:14550: PX4 SITL and "
                        "`mavrl sim` send there; ArduCopter SITL: tcp:127.0.0.1:5763)")
    p.add_argument("--camera", default="unix:/tmp/mavrl-sim-camera.sock", metavar="ADDRESS",
                   help="where to serve the frames: unix:PATH or tcp:HOST:PORT (default unix:/tmp/mavrl-sim-camera.sock, "
                        "`mavrl fly`'s default)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="calibration file: its [camera] (size, mounting, rate), [sim] depth noise and [mavlink] "
                        "target ids (default calibration/sim.toml)")
    p.add_argument("--origin", type=_origin, default=(0.0, 0.0, 0.0), metavar="E,N,U",
                   help="where the autopilot's local origin lies in the world, ENU metres (default 0,0,0, as in "
                        "`mavrl sim`; for a SITL that boots at its origin give the world's start the bridge prints, written "
                        "--origin=-1.3,0.2,0 when it begins with a minus)")
    p.add_argument("--max-pose-age-ms", type=positive_float, default=100.0, metavar="MS",
                   help="render no frame at a pose older than this (default 100)")
    p.add_argument("--max-skew-ms", type=positive_float, default=50.0, metavar="MS",
                   help="render no frame when position and attitude stamps lie further apart (default 50)")
    p.add_argument("--telemetry-hz", type=finite_float, default=50.0, metavar="HZ",
                   help="ask the autopilot for LOCAL_POSITION_NED and ATTITUDE_QUATERNION at this rate "
                        "(default 50; 0 = leave its rates alone)")
    p.add_argument("--pose-log", default=None, metavar="FILE",
                   help="write each frame's pose and obstacle clearance here (JSON lines; never over an existing file)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S seconds (default: run until Ctrl-C / SIGTERM)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import signal
    import sys
    import threading

    from mavrl_deploy.clock import MonotonicClock
    from mavrl_deploy.config import load_drone_config, load_sim_config
    from mavrl_deploy.mavlink.errors import MavlinkError
    from sim_bridge.bridge_pose import BridgeLimits
    from sim_bridge.camera_bridge import CameraBridge, open_bridge_link
    from sim_bridge.camera_stream import CameraStreamError
    from sim_bridge.server import load_world_arg

    if not 0.0 <= args.telemetry_hz <= MAX_TELEMETRY_HZ:
        print(f"mavrl camera-bridge: --telemetry-hz {args.telemetry_hz:g}: expected 0..{MAX_TELEMETRY_HZ:g} "
              "(0 = leave the autopilot's rates alone)", file=sys.stderr)
        return 2
    cfg = load_drone_config(args.config) if args.config else load_sim_config()
    try:
        world = load_world_arg(args.world)
    except (ValueError, OSError) as exc:
        print(f"mavrl camera-bridge: {exc}", file=sys.stderr)
        return 2
    limits = BridgeLimits(max_age_s=args.max_pose_age_ms * 1e-3, max_skew_s=args.max_skew_ms * 1e-3)
    clock = MonotonicClock()
    try:
        link = open_bridge_link(cfg, args.mavlink, clock)
    except MavlinkError as exc:
        print(f"mavrl camera-bridge: --mavlink: {exc}", file=sys.stderr)
        return 2
    try:
        bridge = CameraBridge(cfg, world, link, clock, camera_address=args.camera, origin_enu_m=args.origin,
                              limits=limits, telemetry_hz=args.telemetry_hz, pose_log=args.pose_log,
                              on_refusal=lambda why: print(f"no frame: {why}", flush=True))
    except FileExistsError:
        print(f"mavrl camera-bridge: --pose-log {args.pose_log}: exists; choose a new file", file=sys.stderr)
        return 2
    except CameraStreamError as exc:
        print(f"mavrl camera-bridge: --camera: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mavrl camera-bridge: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    timer = threading.Timer(args.duration, stop.set) if args.duration is not None else None
    try:
        for line in bridge.describe():
            print(line, flush=True)
        if timer is not None:
            timer.start()
        bridge.run(stop)
    finally:
        if timer is not None:
            timer.cancel()
        bridge.close()
        for s, h in previous.items():
            signal.signal(s, h)
    print(bridge.summary(), flush=True)
    return 0
