"""The proximity guard's cost in the flight loop's tick: lockstep flights of the shipped model on seeded medium-clutter
maps (mavrl_deploy.dryrun.fly_lockstep: the deployment loop, camera, MPC and supervisor over real UDP), the guard
on, then the same maps with it off, in one process.

Every avoid-phase tick records its whole time and the guard's share of it (its frame's back-projection on the ticks
that take a new frame, and its check along the commanded velocity: flight/loop.py, LoopCounters.avoid_guard_ms).
Figures (name=value, also in bench/results/proximity_guard.json):
  guard_ms_p50= / guard_ms_p99= (the guard's share per avoid tick), guard_frame_ticks_pct= (ticks that took a frame),
  tick_ms_p99= (avoid ticks, guard on), tick_without_guard_ms_p99= (the same ticks minus their guard time),
  tick_p99_delta_ms= (their difference: the guard's cost at p99 in one run),
  tick_ms_p99_guard_off= (the same maps flown with the guard off), tick_p99_ratio_on_off=,
  arrived_on= / arrived_off= (maps arrived, out of --maps), host_steal_pct=, load_avg_1min_end= (tick times on a
  machine shared with other jobs are theirs as much as the loop's: compare guard_ms with tick_ms on a quiet one).

    python bench/proximity_guard.py [--maps 2] [--seed-base 7000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "bench"))

RESULTS = REPO_ROOT / "bench" / "results" / "proximity_guard.json"


def fly(cfg, worlds, policy, mpc, out: Path):
    """(avoid tick ms, their guard ms, maps arrived) over the maps."""
    from mavrl_deploy.dryrun import fly_lockstep, summarize

    ticks, guard, arrived = [], [], 0
    for w in worlds:
        f = fly_lockstep(cfg, w, w.goal_enu_m, policy, mpc, out / f"seed{w.seed}.mcap",
                         max_sim_s=cfg.flight.mission_timeout_s + 60.0)
        ticks += list(f.loop.stats.avoid_tick_ms)
        guard += list(f.loop.stats.avoid_guard_ms)
        s = summarize(f.result, w, w.goal_enu_m, cfg.airframe.radius_m, crashed=f.sim.crash is not None)
        arrived += s.outcome == "arrived"
    return np.array(ticks), np.array(guard), arrived


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=2, help="seeded maps (default 2)")
    ap.add_argument("--seed-base", type=int, default=7000)
    args = ap.parse_args(argv)

    from dry_run_success import cpu_steal_jiffies

    from mavrl_deploy.config import load_sim_config
    from mavrl_deploy.dryrun import load_policy_and_mpc, lockstep_config
    from sim_bridge.world.generator import generate_world

    cfg = lockstep_config(load_sim_config())
    off = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, proximity_guard=False))
    policy, mpc = load_policy_and_mpc(cfg, REPO_ROOT / "models" / "default")
    radii = np.linspace(4.0, 5.0, args.maps)
    worlds = [generate_world(args.seed_base + i, poisson_radius_m=float(r)) for i, r in enumerate(radii)]
    steal0 = cpu_steal_jiffies()
    with tempfile.TemporaryDirectory(prefix="mavrl-guard-bench-") as d:
        ticks, guard, arrived_on = fly(cfg, worlds, policy, mpc, Path(d))
        ticks_off, _, arrived_off = fly(off, worlds, policy, mpc, Path(d))
    steal1 = cpu_steal_jiffies()
    p99 = float(np.percentile(ticks, 99))
    p99_without = float(np.percentile(ticks - guard, 99))
    p99_off = float(np.percentile(ticks_off, 99))
    steal = (100.0 * (steal1[0] - steal0[0]) / max(steal1[1] - steal0[1], 1)) if steal0 and steal1 else float("nan")
    figures = {
        "guard_ms_p50": float(np.percentile(guard, 50)), "guard_ms_p99": float(np.percentile(guard, 99)),
        "guard_frame_ticks_pct": float(100.0 * np.mean(guard > 3.0 * np.median(guard))),
        "tick_ms_p99": p99, "tick_without_guard_ms_p99": p99_without, "tick_p99_delta_ms": p99 - p99_without,
        "tick_ms_p99_guard_off": p99_off, "tick_p99_ratio_on_off": p99 / p99_off,
        "arrived_on": f"{arrived_on}/{args.maps}", "arrived_off": f"{arrived_off}/{args.maps}",
        "avoid_ticks": int(len(ticks)), "host_steal_pct": steal, "load_avg_1min_end": os.getloadavg()[0],
    }
    for k, v in figures.items():
        print(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"maps": args.maps, "seed_base": args.seed_base, **figures}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
