"""Soak: fly repeated dry-run missions for N minutes and check that nothing accumulates and nothing is lost.

Each mission is the flight daemon's loop (`flight.FlightLoop`) against the simulated drone over real UDP, with a
real ONNX Runtime policy, the real MPC and a real MCAP log: in lockstep (`dryrun.fly_lockstep`, the default:
deterministic per seed and as fast as this machine allows) or, with --realtime, `dryrun.dry_run` against a
`mavrl sim` process. One policy and one MPC serve every mission, as one daemon process would over many flights.
Worlds are seeded forests (Poisson radius 4-5 m, world seed = --seed + mission index) flown to their goal.

Figures (one `name=value` line each, also in bench/results/soak.json):
- soak_missions: missions flown in the time; soak_arrived: of those, arrived at the goal;
- soak_failsafes: supervisor events of severity failsafe or error (depth_stale, geofence, brake_timeout, ...:
  safety.FAILSAFE_TABLE);
- soak_deadline_misses: control deadlines missed: the loop's overruns (real time only: in lockstep the loop
  sleeps on the sim clock and cannot be late) plus the MPC's wall-clock solve deadline (mpc.solve_deadline_ms),
  which binds in both modes; soak_loop_overruns / soak_mpc_deadline_misses give the two parts;
- rss_growth_pct: resident memory at the end against after the warm-up missions (--warmup, default 2: the first
  missions build caches: ONNX Runtime arenas, numba, the MPC's codegen); target <= 5 %; rss_end_vs_warmup_ratio
  is the same as a ratio, and rss_*_mb the values;
- log_messages_lost: messages each log writer says it wrote minus messages read back from its MCAP file (summed
  over missions); target 0; log_messages_dropped: records the writer refused (queue full), a separate count;
- mission_wall_s_p50 / _p99, and mission_wall_ratio_last_vs_first (the last mission's wall time over the first
  post-warm-up one: a loop that slows down with age shows here).

    python bench/soak.py                  # 10 minutes
    python bench/soak.py --minutes 1      # the short form
    python bench/soak.py --realtime       # two processes over UDP in real time
    python bench/soak.py --small-camera   # 212x120 frames: several times more missions on a small machine
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS = REPO_ROOT / "bench" / "results" / "soak.json"
# --small-camera: the D435i 848x480 field of view at 1/16 of the pixels (as tests/test_flight.py's SMALL_CAMERA).
SMALL_CAMERA = {"width_px": 212, "height_px": 120, "fx_px": 106.0, "fy_px": 106.0, "cx_px": 106.0, "cy_px": 60.0}


def rss_mb() -> float:
    """Resident set size of this process now (Linux /proc; ru_maxrss is a peak, not the current size)."""
    with open("/proc/self/statm", encoding="ascii") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


@dataclasses.dataclass
class Mission:
    index: int
    world_seed: int
    outcome: str
    phase: str
    wall_s: float
    failsafes: int
    loop_overruns: int
    mpc_deadline_misses: int
    log_written: int
    log_read: int
    log_dropped: int
    log_complete: bool
    rss_mb: float


def _world(seed: int, empty: bool):
    from sim_bridge.world.generator import generate_world

    if empty:
        return generate_world(seed, obstacle_free=True)
    return generate_world(seed, poisson_radius_m=4.0 + (seed % 11) / 10.0)


def run_soak(minutes: float, *, cfg=None, model_dir: str | Path = "models/default", missions: int | None = None,
             warmup: int = 2, seed: int = 0, realtime: bool = False, empty_world: bool = False,
             goal_fn: Callable | None = None, max_flight_s: float = 90.0, logs_dir: str | Path | None = None,
             results_path: str | Path | None = RESULTS, print_fn=print) -> dict:
    """Fly missions until `minutes` have passed (or `missions` are done); return (and print, and write) the figures.

    cfg defaults to calibration/sim.toml; goal_fn(world, cfg) -> goal ENU (default: the world's goal).
    Logs go to logs_dir (kept) or a temporary folder (removed)."""
    from mavrl_deploy.config import load_sim_config
    from mavrl_deploy.dryrun import dry_run, fly_lockstep, load_policy_and_mpc
    from mavrl_deploy.dryrun_report import summarize
    from mavrl_deploy.flightlog.reader import FlightLogReader
    from mavrl_deploy.records import Severity

    cfg = cfg or load_sim_config()
    policy, mpc = load_policy_and_mpc(cfg, model_dir)
    tmp = None
    if logs_dir is None:
        tmp = tempfile.mkdtemp(prefix="mavrl-soak-")
        logs = Path(tmp)
    else:
        logs = Path(logs_dir)
        logs.mkdir(parents=True, exist_ok=True)
    done: list[Mission] = []
    rss_start = rss_mb()
    rss_warm: float | None = None
    t_end = time.monotonic() + minutes * 60.0
    try:
        i = 0
        while (missions is None or i < missions) and (time.monotonic() < t_end or i < warmup + 1):
            world_seed = seed + i
            world = _world(world_seed, empty_world)
            goal = np.asarray(goal_fn(world, cfg) if goal_fn is not None else world.goal_enu_m, dtype=float)
            deadline_before = int(mpc.counters.get("deadline", 0))
            t0 = time.monotonic()
            if realtime:
                out = dry_run(cfg, world, logs / f"m{i:04d}", goal_enu_m=goal, policy=policy, mpc=mpc,
                              max_flight_s=max_flight_s, print_fn=lambda *_: None)
                result, log_path, outcome = out.result, out.log_path, out.summary.outcome
                stats = None
            else:
                log_path = logs / f"m{i:04d}.mcap"
                f = fly_lockstep(cfg, world, goal, policy, mpc, log_path, max_sim_s=max_flight_s)
                result = f.result
                outcome = summarize(result, world, goal, cfg.airframe.radius_m, crashed=f.sim.crash is not None).outcome
                stats = f.loop.log.stats()
            wall = time.monotonic() - t0
            with FlightLogReader(log_path) as reader:
                summary = reader.summary()
            read, complete = int(sum(summary.topics.values())), summary.complete
            written = stats.written if stats is not None else read
            m = Mission(i, world_seed, outcome, result.phase.value, wall,
                        sum(e.code.severity >= Severity.FAILSAFE for e in result.events), int(result.stats.overruns),
                        int(mpc.counters.get("deadline", 0)) - deadline_before, int(written), read,
                        int(stats.dropped) if stats is not None else int(result.stats.log_dropped),
                        complete, rss_mb())
            done.append(m)
            if i + 1 == warmup:
                rss_warm = m.rss_mb
            print(f"soak: mission {i} world {world_seed}: {outcome} ({m.phase}) in {wall:.1f} s wall, "
                  f"failsafes {m.failsafes}, log {m.log_read}/{m.log_written} messages, rss {m.rss_mb:.1f} MB",
                  file=sys.stderr, flush=True)
            if tmp is not None:
                if realtime:
                    shutil.rmtree(logs / f"m{i:04d}", ignore_errors=True)
                else:
                    log_path.unlink(missing_ok=True)
            i += 1
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if rss_warm is None:
        rss_warm = done[0].rss_mb if done else rss_start
    post = done[warmup:] if len(done) > warmup else done[-1:]
    walls = np.array([m.wall_s for m in done]) if done else np.zeros(1)
    rss_end = done[-1].rss_mb if done else rss_start
    figures = {
        "soak_missions": len(done),
        "soak_arrived": sum(m.outcome == "arrived" for m in done),
        "soak_failsafes": sum(m.failsafes for m in done),
        "soak_deadline_misses": sum(m.loop_overruns + m.mpc_deadline_misses for m in done),
        "soak_loop_overruns": sum(m.loop_overruns for m in done),
        "soak_mpc_deadline_misses": sum(m.mpc_deadline_misses for m in done),
        "rss_growth_pct": round(100.0 * (rss_end - rss_warm) / rss_warm, 2),
        "rss_end_vs_warmup_ratio": round(rss_end / rss_warm, 4),
        "rss_start_mb": round(rss_start, 1),
        "rss_warmup_mb": round(rss_warm, 1),
        "rss_end_mb": round(rss_end, 1),
        "log_messages_lost": sum(m.log_written - m.log_read for m in done),
        "log_messages_dropped": sum(m.log_dropped for m in done),
        "log_incomplete_files": sum(not m.log_complete for m in done),
        "mission_wall_s_p50": round(float(np.percentile(walls, 50)), 2),
        "mission_wall_s_p99": round(float(np.percentile(walls, 99)), 2),
        "mission_wall_ratio_last_vs_first": round(post[-1].wall_s / post[0].wall_s, 3) if post else math.nan,
    }
    for k, v in figures.items():
        print_fn(f"{k}={v}")
    report = {"figures": figures, "mode": "realtime" if realtime else "lockstep", "minutes": minutes,
              "warmup_missions": warmup, "model": str(model_dir), "load_average": os.getloadavg(),
              "missions": [dataclasses.asdict(m) for m in done]}
    if results_path is not None:
        Path(results_path).parent.mkdir(parents=True, exist_ok=True)
        Path(results_path).write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="how long to keep flying missions (default 10)")
    ap.add_argument("--missions", type=int, default=None, help="stop after this many missions")
    ap.add_argument("--warmup", type=int, default=2, help="missions before the RSS baseline (default 2)")
    ap.add_argument("--model", default="models/default", help="exported model folder (default models/default)")
    ap.add_argument("--seed", type=int, default=0, help="world seed of the first mission")
    ap.add_argument("--realtime", action="store_true", help="fly `mavrl dry-run`s (a sim process, real time)")
    ap.add_argument("--logs", default=None, help="keep the flight logs here (default: a temporary folder, removed)")
    ap.add_argument("--small-camera", action="store_true",
                    help="a 212x120 camera with the D435i's field of view instead of the calibration's 848x480 (1/16 of "
                         "the rendering and preprocessing: many more missions per minute on a small machine)")
    args = ap.parse_args(argv)
    if args.minutes <= 0 or (args.missions is not None and args.missions < 1) or args.warmup < 0:
        ap.error("--minutes must be > 0, --missions >= 1, --warmup >= 0")
    cfg = None
    if args.small_camera:
        from mavrl_deploy.config import load_sim_config

        base = load_sim_config()
        cfg = dataclasses.replace(base, camera=dataclasses.replace(base.camera, **SMALL_CAMERA))
    figures = run_soak(args.minutes, cfg=cfg, model_dir=args.model, missions=args.missions, warmup=args.warmup,
                       seed=args.seed, realtime=args.realtime, logs_dir=args.logs)["figures"]
    ok = figures["log_messages_lost"] == 0 and figures["rss_growth_pct"] <= 5.0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
