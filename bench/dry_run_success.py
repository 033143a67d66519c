"""Deployment success: `mavrl dry-run` (two processes, UDP, real time) on seeded medium-clutter maps vs the kinematic env.

For each of --maps seeded maps (Poisson radius spread evenly over 4-5 m, sim_bridge.world.generator.generate_world, seeds
from --seed-base) it flies the model through `mavrl_deploy.dryrun.dry_run` (the sim as its own process, the
daemon's loop over MAVLink/UDP and the camera socket, D435i camera, MPC, latency: the deployment path) from
the map's start to its goal, and flies the same model's torch weights (MODEL/torch, what export copied) on the
same maps in the kinematic training environment through the training engineer's evaluation code
(mavrl_deploy.learning.evaluate._fly_map; that env draws its own start/goal pairs on the map, --kin-episodes
per map). The kinematic figure is the baseline measured in the same process: the target is
dry_run_success >= 16/20 and no more than 2 below it.

Figures (one name=value line each, also in bench/results/dry_run_success.json):
  dry_run_success=K/N, dry_run_mean_speed_m_s= (path / time over the arrived runs), kinematic_success=K/N
  (success rate x N), success_gap= (kinematic - dry-run, in maps), dry_run_vs_kinematic_ratio=,
  tick_ms_p50= / tick_ms_p99= (the loop's whole tick: telemetry, supervisor, policy step, MPC and send, every
  tick of the avoid phases, read back from the MCAP logs; the policy step is the LSTM and actor on the newest
  frame's code, the VAE encoder having run on the frame's arrival in the depth worker, see
  mavrl_deploy/flight/pilot.py),
  mpc_fallbacks=, overruns=, motor_saturation_pct= (median over the maps of the share of airborne sim physics steps
  with a motor pinned at 0 or full thrust: the airframe asked for more torque or thrust than it has),
  host_steal_pct= (the share of CPU time the VM's host took from it during the
  flights, /proc/stat: wall-clock tick times include those stalls, tick_cpu_ms_p99 does not).

A dry run is real time (take-off, ~30 m at the policy's speed, landing): about 45 s a map, so the default
20 maps take ~15 minutes; `--maps 2` is the short form. On a machine too loaded for the sim to keep real time
(camera frames dropped -> stale-depth brakes), `--lockstep` flies the same loop, model, camera, MPC and
supervisor against the in-process lockstep sim (mavrl_deploy.dryrun.fly_lockstep over real UDP, the sim
stepping while the loop sleeps): the deployment path without the two processes' scheduling, deterministic;
time is virtual there, so the MPC's wall-clock solve deadline (mpc.solve_deadline_ms, whose misses on a loaded
machine swap the MPC for its geometric fallback) is lifted to its maximum (a quiet machine solves in ~1-2 ms).
Tick times are wall-clock in both; `tick_cpu_ms_p99=` is the ticks' own CPU time (thread_time), what a quiet
machine's wall time approaches.

    python bench/dry_run_success.py [--maps 20] [--model models/default] [--out runs/bench-dry-run] [--lockstep]
                                    [--autopilot px4|ardupilot] [--ardupilot-mode GUIDED|GUIDED_NOGPS]
                                    [--no-proximity-guard]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS = REPO_ROOT / "bench" / "results" / "dry_run_success.json"


def cpu_steal_jiffies() -> tuple[int, int] | None:
    """(steal, total) jiffies over all CPUs since boot from /proc/stat (Linux; None elsewhere): a VM's host stalls."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields)


def avoid_tick_ms(log_path: Path, field: str = "tick_ms") -> list[float]:
    """`field` (tick_ms, or cpu_ms) of every /loop_timing message between takeoff_done and the end of the avoid
    phase (the first transition out of it)."""
    from mavrl_deploy.flightlog.reader import FlightLogReader
    from mavrl_deploy.records import EventCode

    with FlightLogReader(log_path) as reader:
        events = list(reader.events())
        t0 = next((e["t_s"] for e in events if e["code"] == EventCode.TAKEOFF_DONE), None)
        if t0 is None:
            return []
        t1 = next((e["t_s"] for e in events if e["from_phase"] == "avoid" and e["to_phase"] != "avoid"
                   and e["t_s"] >= t0), math.inf)
        return [m.payload[field] for m in reader.messages(["/loop_timing"])
                if t0 < m.payload["t_s"] < t1 and m.payload.get(field) is not None]


def fly_lockstep_map(cfg, world, out: Path, policy, mpc):
    """One map in lockstep: (DryRunSummary, log path)."""
    from mavrl_deploy.dryrun import dry_run_lockstep

    res = dry_run_lockstep(cfg, world, out, policy=policy, mpc=mpc, print_fn=lambda line: None, title="lockstep")
    return res.summary, res.log_path


def kinematic_success(checkpoint: Path, worlds: list, episodes: int) -> float:
    """Success rate of the torch weights in the kinematic env (learning.evaluate) over the same maps."""
    import torch

    from mavrl_deploy.learning.checkpoint import load_checkpoint
    from mavrl_deploy.learning.evaluate import _fly_map
    from sim_bridge.env import EnvConfig, make_map_info

    torch.set_num_threads(1)
    vae, memory, actor, _ = load_checkpoint(checkpoint)
    env_cfg = EnvConfig()
    outcomes = []
    for world in worlds:
        m = make_map_info(world, env_cfg, world.seed)
        outcomes += [e["outcome"] == "arrived" for e in _fly_map(vae, memory, actor, m, episodes, world.seed, env_cfg)]
    return float(np.mean(outcomes)) if outcomes else math.nan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=20, help="seeded maps (default 20)")
    ap.add_argument("--model", default=None, help="exported model folder, relative to the working directory "
                                               "(default: the package's models/default)")
    ap.add_argument("--checkpoint", default=None, help="torch checkpoint for the kinematic figure (default MODEL/torch)")
    ap.add_argument("--radius", nargs=2, type=float, default=(4.0, 5.0), metavar=("LO", "HI"),
                    help="Poisson radius range in m (default 4 5: medium clutter)")
    ap.add_argument("--seed-base", type=int, default=7000, help="map seeds are seed-base + i")
    ap.add_argument("--kin-episodes", type=int, default=5, help="kinematic-env episodes per map")
    ap.add_argument("--out", default="runs/bench-dry-run", help="per-map dry-run folders (logs, plots)")
    ap.add_argument("--lockstep", action="store_true", help="fly against the in-process lockstep sim (see above)")
    ap.add_argument("--no-proximity-guard", action="store_true",
                    help="fly without [safety] proximity_guard (its own results file): the guard's effect per map")
    ap.add_argument("--setpoint", choices=("attitude", "rates"), default=None,
                    help="mavlink.setpoint (default: the sim config's); a non-default one gets its own results file")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                    help="the simulated autopilot flown against (default px4); ardupilot gets its own results file")
    ap.add_argument("--ardupilot-mode", choices=("GUIDED", "GUIDED_NOGPS"), default=None,
                    help="ArduPilot companion mode (default GUIDED)")
    args = ap.parse_args(argv)
    if args.maps < 1:
        print("dry_run_success: --maps must be >= 1", file=sys.stderr)
        return 2

    from mavrl_deploy.commands.dryrun_cmd import with_autopilot
    from mavrl_deploy.config import load_sim_config
    from mavrl_deploy.dryrun import DryRunError, dry_run, load_policy_and_mpc, lockstep_config, resolve_model
    from mavrl_deploy.model_location import model_dir_for
    from sim_bridge.world.generator import generate_world

    try:
        model_dir = resolve_model(model_dir_for(args.model, "models/default"))
    except DryRunError as exc:
        print(f"dry_run_success: {exc}", file=sys.stderr)
        return 2
    checkpoint = Path(args.checkpoint) if args.checkpoint else model_dir / "torch"
    cfg = load_sim_config()
    if args.lockstep:
        cfg = lockstep_config(cfg)
    default_setpoint = cfg.mavlink.setpoint
    if args.no_proximity_guard:
        cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, proximity_guard=False))
    if args.setpoint is not None:
        cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, setpoint=args.setpoint))
    if args.autopilot != "px4":
        cfg = with_autopilot(cfg, args.autopilot, args.ardupilot_mode)
    policy, mpc = load_policy_and_mpc(cfg, model_dir)
    lo, hi = args.radius
    worlds = [generate_world(args.seed_base + i, poisson_radius_m=lo + (hi - lo) * (i + 0.5) / args.maps)
              for i in range(args.maps)]
    out = Path(args.out)
    t_start = time.monotonic()
    steal0 = cpu_steal_jiffies()
    runs, ticks, cpu = [], [], []
    for i, world in enumerate(worlds):
        folder = out / f"map{i:02d}-seed{world.seed}"
        if args.lockstep:
            s, log_path = fly_lockstep_map(cfg, world, folder, policy, mpc)
        else:
            res = dry_run(cfg, world, folder, policy=policy, mpc=mpc, print_fn=lambda _l: None)
            s, log_path = res.summary, res.log_path
        runs.append({"seed": world.seed, "radius_m": world.poisson_radius_m, **s.as_dict()})
        ticks += avoid_tick_ms(log_path)
        cpu += avoid_tick_ms(log_path, "cpu_ms")
        left = (time.monotonic() - t_start) / (i + 1) * (args.maps - i - 1)
        print(f"[{i + 1}/{args.maps}] seed {world.seed} r {world.poisson_radius_m:.2f} m: {s.outcome}, "
              f"{s.mean_speed_m_s:.2f} m/s, closest obstacle {s.min_clearance_m:.2f} m (about {left / 60:.0f} min left)",
              flush=True)
    steal1 = cpu_steal_jiffies()
    steal_pct = (100.0 * (steal1[0] - steal0[0]) / max(steal1[1] - steal0[1], 1)
                 if steal0 is not None and steal1 is not None else math.nan)
    arrived = [r for r in runs if r["outcome"] == "arrived"]
    k = len(arrived)
    n = args.maps
    if checkpoint.is_dir():
        kin = kinematic_success(checkpoint, worlds, args.kin_episodes)
    else:
        print(f"dry_run_success: no torch checkpoint at {checkpoint}: kinematic figure skipped", file=sys.stderr)
        kin = math.nan
    figures = {
        "dry_run_success": f"{k}/{n}",
        "dry_run_mean_speed_m_s": float(np.mean([r["mean_speed_m_s"] for r in arrived])) if arrived else math.nan,
        "kinematic_success": f"{kin * n:.1f}/{n}" if math.isfinite(kin) else "nan",
        "success_gap": kin * n - k if math.isfinite(kin) else math.nan,
        "dry_run_vs_kinematic_ratio": k / (kin * n) if math.isfinite(kin) and kin > 0 else math.nan,
        "tick_ms_p50": float(np.percentile(ticks, 50)) if ticks else math.nan,
        "tick_ms_p99": float(np.percentile(ticks, 99)) if ticks else math.nan,
        "tick_cpu_ms_p50": float(np.percentile(cpu, 50)) if cpu else math.nan,
        "tick_cpu_ms_p99": float(np.percentile(cpu, 99)) if cpu else math.nan,
        "host_steal_pct": steal_pct,
        "loop_starved_events": int(sum(sum(": loop_starved:" in e for e in r["events"]) for r in runs)),
        "mpc_fallbacks": int(sum(r["mpc_fallbacks"] for r in runs)),
        "overruns": int(sum(r["overruns"] for r in runs)),
        # share of airborne physics steps with a motor pinned at 0 or full thrust, median over the maps
        "motor_saturation_pct": float(np.nanmedian([r["motor_saturation_pct"] for r in runs])),
    }
    for name, value in figures.items():
        print(f"{name}={value:.3f}" if isinstance(value, float) else f"{name}={value}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    results = RESULTS.with_name("dry_run_success_lockstep.json") if args.lockstep else RESULTS
    if cfg.mavlink.setpoint != default_setpoint:
        results = results.with_name(f"{results.stem}_{cfg.mavlink.setpoint}.json")
    if args.no_proximity_guard:
        results = results.with_name(f"{results.stem}_no_guard.json")
    if args.autopilot != "px4":
        mode = "" if cfg.mavlink.ardupilot_mode == "GUIDED" else f"_{cfg.mavlink.ardupilot_mode.lower()}"
        results = results.with_name(f"{results.stem}_{args.autopilot}{mode}.json")
    if Path(model_dir).resolve() != (REPO_ROOT / "models" / "default").resolve():
        # another model (a fine-tuned one, a candidate) never overwrites the shipped model's figures
        results = results.with_name(f"{results.stem}_{Path(model_dir).parent.name}_{Path(model_dir).name}.json")
    results.write_text(json.dumps({"figures": figures, "model": str(model_dir), "maps": n, "radius_m": [lo, hi],
                                   "mode": "lockstep" if args.lockstep else "two processes, real time",
                                   "setpoint": cfg.mavlink.setpoint, "autopilot": args.autopilot,
                                   "proximity_guard": cfg.safety.proximity_guard,
                                   "ardupilot_mode": cfg.mavlink.ardupilot_mode if args.autopilot == "ardupilot" else None,
                                   "loadavg_1min": os.getloadavg()[0],
                                   "seed_base": args.seed_base, "kin_episodes_per_map": args.kin_episodes,
                                   "wall_s": time.monotonic() - t_start, "runs": runs}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
