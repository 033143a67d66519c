"""`mavrl dry-run`: the flight daemon against the simulated drone in its own process, over UDP, with a summary and a plot."""

from __future__ import annotations

import argparse
import sys

from mavrl_deploy.commands.argtypes import finite_float, positive_float
from mavrl_deploy.viz.live import add_live_arguments

DESCRIPTION = """\
Start the simulated drone (`mavrl sim`) as its own process, fly the flight daemon's loop against it over
MAVLink/UDP and the camera socket (exactly as `mavrl fly` flies hardware), from take-off to the goal to
landing. Prints the outcome, mission time, path length, mean and max speed, loop timing p50/p99 and MPC
fallbacks, and writes OUT/flight.mcap (open it in Foxglove or with `mavrl log info`), OUT/trajectory.png
(the path over the obstacle map coloured by speed, as the paper's Fig. 4b), OUT/summary.json, OUT/sim.log, and
the after-flight report OUT/flight.html (`mavrl log report`: open it in any browser).
--lockstep runs the sim in this process instead, stepped while the loop waits: for machines too busy to keep
real time (the starvation failsafe lands a real-time dry run there). Exit status 0 = arrived and landed, 1 = anything else.
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dry-run", help="fly the daemon against the simulated drone (two processes, UDP): summary, log, plot",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", default="0", metavar="SEED_OR_FILE",
                   help="an integer seed for a generated forest or a world JSON file (default 0)")
    p.add_argument("--goal", nargs=3, type=finite_float, default=None, metavar=("E", "N", "U"),
                   help="goal ENU metres (default: the world's goal)")
    p.add_argument("--model", default=None, metavar="DIR",
                   help="model folder, relative to the working directory, as for `mavrl fly` (default: [policy] "
                        "model_dir, relative to the package root: models/default)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default logs/dry-run-DATE-TIME)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="calibration file of the simulated drone (default calibration/sim.toml)")
    p.add_argument("--max-flight-s", type=positive_float, default=None, metavar="S",
                   help="land after S seconds whatever happens (default mission_timeout_s + 60)")
    p.add_argument("--lockstep", action="store_true",
                   help="fly against the sim in this process, stepped while the loop waits (same loop, MAVLink over "
                        "UDP, camera, MPC): deterministic, and it flies on a machine too busy for real time")
    p.add_argument("--camera-bridge", action="store_true",
                   help="run the sim without its camera (`mavrl sim --no-camera`, standing in for PX4 or ArduPilot "
                        "SITL) and `mavrl camera-bridge` rendering the depth at the pose the sim reports on its "
                        "ground-station link (two-process runs only)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default=None,
                   help="fly against the simulated PX4 (default) or ArduCopter; sets [mavlink] autopilot")
    p.add_argument("--ardupilot-mode", choices=("GUIDED", "GUIDED_NOGPS"), default=None,
                   help="ArduPilot companion mode (default: [mavlink] ardupilot_mode, GUIDED)")
    add_live_arguments(p)
    p.set_defaults(func=_run)


def with_autopilot(cfg, autopilot: str | None, ardupilot_mode: str | None):
    """cfg with [mavlink] autopilot / ardupilot_mode replaced where the command line gave them."""
    import dataclasses

    changes = {k: v for k, v in (("autopilot", autopilot), ("ardupilot_mode", ardupilot_mode)) if v is not None}
    return dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, **changes)) if changes else cfg


def _run(args: argparse.Namespace) -> int:
    import datetime
    import logging
    from pathlib import Path

    from mavrl_deploy.config import load_drone_config, load_sim_config
    from mavrl_deploy.dryrun import DryRunError, dry_run, dry_run_lockstep
    from mavrl_deploy.manifest import ManifestError
    from mavrl_deploy.model_location import model_dir_for
    from mavrl_deploy.viz.live import LiveViewError, start_live
    from sim_bridge.server import load_world_arg

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.camera_bridge and args.lockstep:
        print("mavrl dry-run: --camera-bridge runs the bridge as its own process: not with --lockstep", file=sys.stderr)
        return 2
    cfg = load_drone_config(args.config) if args.config else load_sim_config()
    cfg = with_autopilot(cfg, args.autopilot, args.ardupilot_mode)
    try:
        world = load_world_arg(args.world)
    except (ValueError, OSError) as exc:
        print(f"mavrl dry-run: {exc}", file=sys.stderr)
        return 2
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path(cfg.logging.directory) / f"dry-run-{stamp}"
    model = model_dir_for(args.model, cfg.policy.model_dir)
    print(f"mavrl dry-run: world {args.world} ({world.n_obstacles} obstacles), output {out}", flush=True)
    try:
        live = start_live(args, lambda line: print(f"mavrl dry-run: {line}", flush=True))
    except (LiveViewError, ValueError) as exc:
        print(f"mavrl dry-run: {exc}", file=sys.stderr)
        return 2
    try:
        fly = dry_run_lockstep if args.lockstep else dry_run
        extra = {"camera_bridge": True} if args.camera_bridge else {}
        res = fly(cfg, world, out, goal_enu_m=args.goal, model_dir=model, max_flight_s=args.max_flight_s,
                  print_fn=lambda line: print(line, flush=True), log_sinks=(live,) if live else (), **extra)
    except (DryRunError, ManifestError) as exc:
        print(f"mavrl dry-run: {exc}", file=sys.stderr)
        return 1
    finally:
        if live is not None:
            live.close()
    return 0 if res.summary.outcome == "arrived" and res.result.phase.value == "done" else 1
