"""Fine-tuning across a domain shift: record flights in a shifted sim domain, fine-tune the encoder, compare errors and flights.

Two shifted domains (--domain), both with the D435i in its 424x240 @ 15 fps depth mode while the shipped model
was trained on the parametric error model at the 256x256 training camera:
- "hall" (default): the paper's real-world case, a background standing close behind the obstacles (section V):
  every forest map walled in as an indoor arena (`sim_bridge.world.generator.enclose_in_hall`: walls 6 m either side of
  the start-goal line, 2 m behind the goal, 3 m behind the start), depth from the parametric error model;
- "sgm": the forest maps as in training, depth from the sim camera's SGM stereo (`[sim] depth_noise = "sgm"`:
  OpenCV's semi-global matcher on rendered IR pairs, sim_bridge/stereo.py), ~10x slower to fly.
Every flight is the flight daemon's own loop against the in-process lockstep sim (`mavrl_deploy.dryrun.fly_lockstep`:
MAVLink over UDP, MPC, supervisor, MCAP log), so the logs are what `mavrl fly` / `mavrl dry-run` write.

1. record: the parent model flies seeded maps (seeds from --train-seed-base, Poisson radius --train-radius,
   sparser than the evaluation maps so that flights last) in the shifted domain until --log-minutes of flight
   logs are recorded (at most --train-maps flights; the paper's fine-tuning data came from flights too);
2. fine-tune: `learning.finetune.run.run_finetune` on those logs (split by flight, the last 20% held out) into
   OUT/model (never models/default); held-out Table II before/after, wall time;
3. fly: the parent and the fine-tuned model on the same --eval-maps maps (seeds from --eval-seed-base,
   Poisson radius 4-5 m as bench/dry_run_success.py, none of them a recording map) in the shifted domain.

Figures (name=value, also in bench/results/finetune_domain_shift_DOMAIN.json): finetune_current_err_before= /
_after= / _drop_pct= (target >= 20), finetune_past_err_*, finetune_minutes= (reading + both stages, CPU),
logged_minutes= (flight logs), logged_policy_minutes= (of which policy ticks),
dryrun_success_parent=K/N, dryrun_success_finetuned=K/N, dryrun_mean_speed_parent_m_s= / _finetuned_m_s=.
A hall flight takes ~20-80 s of wall time here, an SGM one ~1-10 min; the hall run with 10 evaluation maps
(7 + 2 x 10 flights, 2 workers) ~35 minutes.

    python bench/finetune_domain_shift.py [--domain hall|sgm] [--out runs/finetune_shift] [--eval-maps 5] [--workers 2]
The run of record: `--out runs/finetune_hall3 --eval-maps 10 --workers 2` (its budgets are the defaults).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

RESULTS_DIR = REPO_ROOT / "bench" / "results"
SHIFT_CAMERA_WIDTH_PX = 424    # D435i depth mode 424x240 (the 848x480 intrinsics halved)
SHIFT_CAMERA_FPS = 15.0        # a D435i depth rate; 15 frames per sim second keep an SGM flight near 1-2 min here
HALL_HALF_WIDTH_M = 6.0        # the hall domain's side walls, either side of the start-goal line
DOMAINS = {"hall": "forest maps walled in as an indoor arena (walls 6 m either side, 2 m behind the goal), parametric noise",
           "sgm": "forest maps as in training, SGM stereo depth"}


def shifted_config(domain: str):
    """calibration/sim.toml with the D435i at 424x240 @ 15 fps; SGM stereo depth in the "sgm" domain."""
    from mavrl_deploy.config import load_sim_config

    cfg = load_sim_config()
    s = SHIFT_CAMERA_WIDTH_PX / cfg.camera.width_px
    cam = dataclasses.replace(cfg.camera, width_px=SHIFT_CAMERA_WIDTH_PX, height_px=round(cfg.camera.height_px * s),
                              fx_px=cfg.camera.fx_px * s, fy_px=cfg.camera.fy_px * s, cx_px=cfg.camera.cx_px * s,
                              cy_px=cfg.camera.cy_px * s, fps_hz=SHIFT_CAMERA_FPS)
    noise = "sgm" if domain == "sgm" else cfg.sim.depth_noise
    return dataclasses.replace(cfg, camera=cam, sim=dataclasses.replace(cfg.sim, depth_noise=noise))


def shifted_world(domain: str, seed: int, radius: float):
    from sim_bridge.world.generator import enclose_in_hall, generate_world

    world = generate_world(seed, poisson_radius_m=radius)
    return enclose_in_hall(world, half_width_m=HALL_HALF_WIDTH_M) if domain == "hall" else world


def fly_one(job: tuple[str, int, float, str, str]) -> dict:
    """One lockstep mission (model, map seed, Poisson radius, log path, domain) -> summary dict; cached next to the log."""
    model_dir, seed, radius, log_path, domain = job
    out = Path(log_path)
    done = out.with_suffix(".json")
    if done.is_file() and out.is_file():
        return json.loads(done.read_text())
    import torch

    torch.set_num_threads(1)
    from mavrl_deploy.dryrun import fly_lockstep, load_policy_and_mpc
    from mavrl_deploy.dryrun_report import summarize
    from mavrl_deploy.flightlog.reader import FlightLogReader

    cfg = shifted_config(domain)
    world = shifted_world(domain, seed, radius)
    policy, mpc = load_policy_and_mpc(cfg, model_dir)
    t0 = time.monotonic()
    f = fly_lockstep(cfg, world, np.asarray(world.goal_enu_m), policy, mpc, out, max_sim_s=cfg.flight.mission_timeout_s + 30)
    s = summarize(f.result, world, world.goal_enu_m, cfg.airframe.radius_m)
    with FlightLogReader(out) as r:
        ticks = sum(1 for _ in r.observations())
    res = {"model": model_dir, "seed": seed, "radius_m": radius, "outcome": s.outcome, "mission_time_s": s.mission_time_s,
           "path_length_m": s.path_length_m, "mean_speed_m_s": s.mean_speed_m_s, "min_clearance_m": s.min_clearance_m,
           "policy_ticks": ticks, "sim_s": f.sim.time_s, "wall_s": time.monotonic() - t0, "log": str(out)}
    done.write_text(json.dumps(res, indent=2, default=str))
    print(f"  {Path(model_dir).name} seed {seed} r {radius:.2f} m: {s.outcome}, {s.mean_speed_m_s:.2f} m/s, "
          f"{ticks} ticks, {res['wall_s']:.0f} s wall", flush=True)
    return res


def fly_all(pool, jobs: list) -> list[dict]:
    return list(pool.map(fly_one, jobs, chunksize=1)) if pool is not None else [fly_one(j) for j in jobs]


def success(runs: list[dict]) -> tuple[int, float]:
    arrived = [r for r in runs if r["outcome"] == "arrived"]
    speed = float(np.mean([r["mean_speed_m_s"] for r in arrived])) if arrived else math.nan
    return len(arrived), speed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/default", help="parent model folder (default models/default)")
    ap.add_argument("--out", default="runs/finetune_shift", help="logs, fine-tuning run and the fine-tuned model/")
    ap.add_argument("--log-minutes", type=float, default=5.0,
                    help="minutes of flight logs (sim time from start to landing) to record (default 5)")
    ap.add_argument("--train-maps", type=int, default=10, help="at most this many recording maps")
    ap.add_argument("--eval-maps", type=int, default=5, help="maps both models fly (default 5)")
    ap.add_argument("--train-seed-base", type=int, default=8000)
    ap.add_argument("--eval-seed-base", type=int, default=7000, help="bench/dry_run_success.py's maps")
    ap.add_argument("--radius", nargs=2, type=float, default=(4.0, 5.0), metavar=("LO", "HI"),
                    help="Poisson radius of the evaluation maps (default 4 5, as bench/dry_run_success.py)")
    ap.add_argument("--train-radius", nargs=2, type=float, default=(7.0, 10.0), metavar=("LO", "HI"),
                    help="Poisson radius of the recording maps (default 7 10: the parent survives long enough there "
                         "to log whole flights; in 4-5 m maps it often collides within seconds in this domain)")
    ap.add_argument("--domain", choices=sorted(DOMAINS), default="hall",
                    help="the shift: " + "; ".join(f"{k}: {v}" for k, v in DOMAINS.items()) + " (default hall)")
    ap.add_argument("--workers", type=int, default=3, help="flights in parallel (processes)")
    # Batch budgets with generous minute caps: the figures then do not depend on how loaded the machine is (with
    # FinetuneConfig's minute budgets a loaded run got 386 VAE batches instead of 693 and a 16.8% drop, not 20.2%).
    ap.add_argument("--vae-minutes", type=float, default=20.0, help="stage 1 wall-clock cap (default 20)")
    ap.add_argument("--memory-minutes", type=float, default=20.0, help="stage 2 wall-clock cap (default 20)")
    ap.add_argument("--vae-batches", type=int, default=700, help="stage 1 batch budget (default 700)")
    ap.add_argument("--memory-batches", type=int, default=150, help="stage 2 batch budget (default 150)")
    args = ap.parse_args(argv)

    from mavrl_deploy.learning.finetune.config import FinetuneConfig
    from mavrl_deploy.learning.finetune.run import run_finetune

    out = Path(args.out)
    model = Path(args.model)
    tuned = out / "model"
    if tuned.resolve() == model.resolve():
        print("finetune_domain_shift: --out would overwrite the parent model", file=sys.stderr)
        return 2
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "eval").mkdir(parents=True, exist_ok=True)
    lo, hi = args.radius
    t_all = time.monotonic()
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(args.workers) if args.workers > 1 else None
    try:
        eval_jobs = [(str(model), args.eval_seed_base + i, lo + (hi - lo) * (i + 0.5) / args.eval_maps,
                      str(out / "eval" / f"parent_seed{args.eval_seed_base + i}.mcap"), args.domain)
                     for i in range(args.eval_maps)]
        # 1. record (and, in the same pool, the parent's evaluation flights)
        print(f"recording >= {args.log_minutes:g} min of flight logs in the shifted domain ({args.domain}: "
              f"{DOMAINS[args.domain]}; 424x240 @ 15 fps)", flush=True)
        tlo, thi = args.train_radius
        train_jobs = [(str(model), args.train_seed_base + j, tlo + (thi - tlo) * ((j * 0.618) % 1.0),
                       str(out / "logs" / f"train_seed{args.train_seed_base + j}.mcap"), args.domain)
                      for j in range(args.train_maps)]
        # A recording flight lasts ~45 s of sim time (take-off, ~30 m, landing) when it does not collide.
        n_first = max(1, min(args.train_maps, math.ceil(args.log_minutes * 60.0 / 45.0)))
        res = fly_all(pool, train_jobs[:n_first] + eval_jobs)
        train_runs, parent_runs = res[:n_first], res[n_first:]
        k = n_first
        while k < args.train_maps and sum(r["sim_s"] for r in train_runs) / 60.0 < args.log_minutes:
            n = min(args.workers, args.train_maps - k)
            train_runs += fly_all(pool, train_jobs[k:k + n])
            k += n
        logged_min = sum(r["sim_s"] for r in train_runs) / 60.0
        tick_min = sum(r["policy_ticks"] for r in train_runs) * 0.1 / 60.0
        print(f"recorded {len(train_runs)} flights: {logged_min:.2f} min of flight logs, {tick_min:.2f} min of policy ticks",
              flush=True)
        # 2. fine-tune
        cfg = FinetuneConfig()
        over = {k: v for k, v in (("vae_max_minutes", args.vae_minutes), ("memory_max_minutes", args.memory_minutes),
                                  ("vae_max_batches", args.vae_batches), ("memory_max_batches", args.memory_batches))
                if v is not None}
        cfg = dataclasses.replace(cfg, **over)
        logs = [r["log"] for r in train_runs if r["policy_ticks"] >= cfg.min_steps_per_log]
        t0 = time.monotonic()
        report = run_finetune(logs, model, tuned, run_dir=out / "finetune_run", cfg=cfg, overwrite=True,
                              resume=(out / "finetune_run" / "finetune_state.json").is_file(), progress=False)
        export_s = time.monotonic() - t0 - report.minutes * 60.0
        # 3. fly the fine-tuned model on the same maps
        tuned_runs = fly_all(pool, [(str(tuned), s, r, str(out / "eval" / f"finetuned_seed{s}.mcap"), d)
                                    for _m, s, r, _p, d in eval_jobs])
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    kp, vp = success(parent_runs)
    kf, vf = success(tuned_runs)
    n = args.eval_maps
    figures: dict[str, object] = {}
    for line in report.lines:
        name, value = line.split("=", 1)
        figures[name] = float(value)
    figures.update({"logged_minutes": logged_min, "logged_policy_minutes": tick_min, "logged_flights": len(logs),
                    "export_minutes": export_s / 60.0,
                    "dryrun_success_parent": f"{kp}/{n}", "dryrun_success_finetuned": f"{kf}/{n}",
                    "dryrun_mean_speed_parent_m_s": vp, "dryrun_mean_speed_finetuned_m_s": vf})
    for name, value in figures.items():
        print(f"{name}={value:.3f}" if isinstance(value, float) else f"{name}={value}")
    results = RESULTS_DIR / f"finetune_domain_shift_{args.domain}.json"
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps({"figures": figures, "model": str(model), "finetuned": str(tuned),
                                   "domain": {"name": args.domain, "what": DOMAINS[args.domain],
                                              "camera": f"{SHIFT_CAMERA_WIDTH_PX}x240 @ {SHIFT_CAMERA_FPS:g} fps",
                                              "depth_noise": shifted_config(args.domain).sim.depth_noise},
                                   "table2_before": report.before, "table2_after": report.after,
                                   "held_out_flights": report.held_out_flights, "train_flights": report.train_flights,
                                   "train_runs": train_runs, "parent_runs": parent_runs, "finetuned_runs": tuned_runs,
                                   "wall_s": time.monotonic() - t_all}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
