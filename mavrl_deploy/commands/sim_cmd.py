"""`mavrl sim`: run the PX4-like simulated autopilot and depth camera in real time, as their own process."""

from __future__ import annotations

import argparse

from mavrl_deploy.commands.argtypes import positive_float

DESCRIPTION = """\
Run the simulated drone in real time: a PX4-like MAVLink 2 autopilot (quadrotor dynamics, arming,
modes, OFFBOARD, failsafes) and a D435i-like depth camera stream over the world you give.

Ports (the same as PX4 SITL, so one `mavrl fly` command line flies either):
  MAVLink   listens on UDP 127.0.0.1:14580 and sends to 127.0.0.1:14540; the daemon connects with
            udpin:127.0.0.1:14540.
  ground    a second link as PX4 SITL's ground-station link: sends to 127.0.0.1:14550, where QGroundControl
  station   and MAVSDK (udpin://0.0.0.0:14550) listen, and answers them from an ephemeral port (PX4 SITL's
            is 18570: --gcs-listen 127.0.0.1:18570 for a tool that talks first). It takes what a
            ground station sends: modes and arming (as the pilot's switch), the mission protocol (upload,
            download, clear, current item), MAV_CMD_DO_REPOSITION, MANUAL_CONTROL sticks (position mode:
            arm in Position and raise the throttle to take off). Messages for the companion's component
            are forwarded between the links as PX4 does; STATUSTEXT reaches links that sent a GCS heartbeat.
  camera    a Unix socket, unix:/tmp/mavrl-sim-camera.sock (or tcp:HOST:PORT): 64-byte header + z16
            millimetres per frame, 30 Hz, stamped with the sim clock (format: sim_bridge/camera_stream.py).

Signing: --signing-key FILE (32 raw bytes or 64 hex digits, mode 0600, the same file as the daemon's
[mavlink] signing_key_file) signs everything sent and drops unsigned or wrongly signed input.

Stop with Ctrl-C (SIGINT) or SIGTERM.
"""


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HOST:PORT, e.g. 127.0.0.1:14580")
    return host, int(port)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run the simulated PX4-like autopilot and depth camera in real time",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", required=True, metavar="SEED_OR_FILE",
                   help="an integer seed for a generated forest, or a world JSON file")
    p.add_argument("--speed", type=positive_float, default=1.0, metavar="X", help="sim speed in x real time (default 1)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="calibration file of the simulated drone (default calibration/sim.toml)")
    p.add_argument("--listen", type=_hostport, default=("127.0.0.1", 14580), metavar="HOST:PORT",
                   help="MAVLink UDP address the autopilot listens on (default 127.0.0.1:14580, as PX4)")
    p.add_argument("--send-to", type=_hostport, default=("127.0.0.1", 14540), metavar="HOST:PORT",
                   help="where telemetry goes before anyone talks to us (default 127.0.0.1:14540, as PX4); "
                        "every address that sends to the autopilot gets telemetry too")
    p.add_argument("--gcs-listen", type=_hostport, default=("127.0.0.1", 0), metavar="HOST:PORT",
                   help="the ground-station link's UDP address (default 127.0.0.1:0, an ephemeral port; PX4 SITL: 18570)")
    p.add_argument("--gcs-send-to", type=_hostport, default=("127.0.0.1", 14550), metavar="HOST:PORT",
                   help="where the ground-station link sends (default 127.0.0.1:14550, QGroundControl's port)")
    p.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="which autopilot the simulated drone behaves as: px4 (default) or ardupilot (ArduCopter 4.5/4.6: "
                        "GUIDED / GUIDED_NOGPS, streams off until requested; docs/ardupilot.md)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", default="unix:/tmp/mavrl-sim-camera.sock", metavar="ADDRESS",
                     help="camera stream address: unix:PATH or tcp:HOST:PORT (default unix:/tmp/mavrl-sim-camera.sock)")
    cam.add_argument("--no-camera", action="store_true",
                     help="run the autopilot only (as an external autopilot's SITL: `mavrl camera-bridge` can follow "
                          "its ground-station link and serve the depth)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing secret (32 bytes or 64 hex digits, mode 0600); default: no signing")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S seconds of wall time (default: run until Ctrl-C / SIGTERM)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import signal
    import sys
    import time

    from mavrl_deploy.config import load_drone_config, load_sim_config
    from sim_bridge.server import SimServer, load_world_arg

    if not args.speed > 0.0:
        print(f"mavrl sim: --speed {args.speed}: expected > 0", file=sys.stderr)
        return 2
    signing_key = None
    if args.signing_key:
        from mavrl_deploy.mavlink.errors import SigningKeyError
        from mavrl_deploy.mavlink.signing import load_signing_key

        try:
            signing_key = load_signing_key(args.signing_key)
        except SigningKeyError as exc:
            print(f"mavrl sim: --signing-key: {exc}", file=sys.stderr)
            return 2
    cfg = load_drone_config(args.config) if args.config else load_sim_config()
    try:
        world = load_world_arg(args.world)
    except (ValueError, OSError) as exc:
        print(f"mavrl sim: {exc}", file=sys.stderr)
        return 2

    def statustext(severity: int, text: str) -> None:
        print(f"[sim {server.autopilot.time_s:8.2f} s] {text}", flush=True)

    try:
        server = SimServer(cfg, world, speed=args.speed, listen=args.listen, send_to=args.send_to,
                           camera_address=None if args.no_camera else args.camera, on_statustext=statustext,
                           signing_key=signing_key, gcs_listen=None if args.no_gcs else args.gcs_listen,
                           gcs_send_to=None if args.no_gcs else args.gcs_send_to, autopilot=args.autopilot)
    except OSError as exc:
        print(f"mavrl sim: {exc}", file=sys.stderr)
        return 1
    previous = {s: signal.signal(s, lambda *_: server.request_stop()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for line in server.describe():
            print(line, flush=True)
        server.start()
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not server.wait(0.2):
            if deadline is not None and time.monotonic() >= deadline:
                break
    finally:
        server.close()
        for s, h in previous.items():
            signal.signal(s, h)
    ap = server.autopilot
    print(f"stopped at sim time {ap.time_s:.2f} s; camera frames rendered {server.frames_rendered}, dropped "
          f"{server.frames_skipped} (render slower than the frame rate); autopilot ticks late {ap.overruns} "
          f"(worst {ap.max_overrun_s * 1e3:.1f} ms); {ap.quad.motor_stats.describe()}", flush=True)
    return 0
