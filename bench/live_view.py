"""Live view cost: the flight loop's tick with `--live` on and off, in one run; and the /tf record's encoding cost.

For each of --maps seeded maps (the lockstep dry-run bench's maps: sim_bridge.world.generate_world, medium clutter,
seeds from --seed-base) it flies the shipped model twice in lockstep (mavrl_deploy.dryrun.fly_lockstep: the flight
loop, MAVLink over real UDP, camera, MPC, supervisor), once with the live view (mavrl_deploy/viz/live.py) as the
log's sink and a Foxglove client (viz/ws_client.py) subscribed to every channel, once without; which goes first
alternates map by map. The avoid phase's ticks are read back from the logs (wall clock, as in
bench/dry_run_success.py). The ratio is on/off of the p99 over all maps.

The /tf record is encoded on the log's writer thread; tf_encode_us_protobuf= (the official foxglove.FrameTransforms,
what the log carries) is measured beside tf_encode_us_json= (the same three transforms as a JSON object, the log's
other channels' encoding), each the median of --encode-reps encodings.

    python bench/live_view.py [--maps 3] [--model models/default]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "bench"))

RESULTS = REPO_ROOT / "bench" / "results" / "live_view.json"


def fly(cfg, world, out: Path, policy, mpc, live: bool) -> tuple[list[float], dict]:
    from dry_run_success import avoid_tick_ms

    from mavrl_deploy.dryrun import fly_lockstep
    from mavrl_deploy.viz.live import LiveView
    from mavrl_deploy.viz.ws_client import SubscribeAllClient

    view = LiveView(port=0) if live else None
    client = SubscribeAllClient(view.url) if view is not None else None
    try:
        f = fly_lockstep(cfg, world, world.goal_enu_m, policy, mpc, out / "flight.mcap",
                         max_sim_s=cfg.flight.mission_timeout_s + 60.0, log_kind="bench-live", settle_s=0.0,
                         log_sinks=(view,) if view is not None else ())
    finally:
        stats = view.close() if view is not None else None
        if client is not None:
            client.close()
    info = {"outcome": f.result.phase.value, "live": live}
    if stats is not None:
        info.update(published=stats.published, dropped=stats.dropped,
                    client_messages=sum(len(v) for v in client.messages.values()))
    return avoid_tick_ms(f.log_path), info


def encode_cost_us(reps: int) -> tuple[float, float]:
    from mavrl_deploy.viz.transforms import body_transform, camera_mount, encode_transforms

    tfs = [body_transform([1.0, 2.0, 3.0], [0.9, 0.1, 0.2, 0.3]), *camera_mount((0.1, 0.0, 0.0), (0.0, 5.0, 0.0))]

    def as_json() -> bytes:
        return json.dumps({"transforms": [{"timestamp": {"sec": 12, "nsec": 345}, "parent_frame_id": t.parent,
                                           "child_frame_id": t.child,
                                           "translation": dict(zip("xyz", t.translation_m, strict=True)),
                                           "rotation": dict(zip("wxyz", t.q_wxyz, strict=True))} for t in tfs]},
                          separators=(",", ":")).encode()

    out = []
    for fn in (lambda: encode_transforms(12.000000345, tfs), as_json):
        samples = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t0) * 1e6)
        out.append(statistics.median(samples))
    return out[0], out[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=3, help="seeded maps, each flown with the live view on and off (default 3)")
    ap.add_argument("--model", default="models/default", help="exported model folder (default models/default)")
    ap.add_argument("--seed-base", type=int, default=7000, help="map seeds are seed-base + i")
    ap.add_argument("--radius", nargs=2, type=float, default=(4.0, 5.0), metavar=("LO", "HI"),
                    help="Poisson radius range in m (default 4 5)")
    ap.add_argument("--encode-reps", type=int, default=20000, help="encodings timed per /tf encoding (default 20000)")
    ap.add_argument("--out", default="runs/bench-live-view", help="per-flight folders (logs)")
    args = ap.parse_args(argv)
    if args.maps < 1 or args.encode_reps < 1:
        print("live_view: --maps and --encode-reps must be >= 1", file=sys.stderr)
        return 2

    from mavrl_deploy.config import load_sim_config
    from mavrl_deploy.dryrun import load_policy_and_mpc, lockstep_config, resolve_model
    from sim_bridge.world.generator import generate_world

    cfg = lockstep_config(load_sim_config())
    policy, mpc = load_policy_and_mpc(cfg, resolve_model(args.model))
    lo, hi = args.radius
    ticks = {False: [], True: []}
    runs = []
    t_start = time.monotonic()
    for i in range(args.maps):
        world = generate_world(args.seed_base + i, poisson_radius_m=lo + (hi - lo) * (i + 0.5) / args.maps)
        for live in ((True, False) if i % 2 == 0 else (False, True)):
            folder = Path(args.out) / f"map{i:02d}-{'on' if live else 'off'}"
            t, info = fly(cfg, world, folder, policy, mpc, live)
            ticks[live] += t
            runs.append({"seed": world.seed, "avoid_ticks": len(t),
                         "tick_ms_p99": float(np.percentile(t, 99)) if t else None, **info})
            print(f"[{i + 1}/{args.maps}] seed {world.seed} live {'on ' if live else 'off'}: {len(t)} avoid ticks, p99 "
                  f"{np.percentile(t, 99) if t else float('nan'):.2f} ms, {info}", flush=True)
    pb_us, json_us = encode_cost_us(args.encode_reps)
    p99 = {k: float(np.percentile(v, 99)) if v else float("nan") for k, v in ticks.items()}
    p50 = {k: float(np.percentile(v, 50)) if v else float("nan") for k, v in ticks.items()}
    on_runs = [r for r in runs if r["live"]]
    figures = {
        "tick_ms_p50_live_off": p50[False], "tick_ms_p50_live_on": p50[True],
        "tick_ms_p99_live_off": p99[False], "tick_ms_p99_live_on": p99[True],
        "tick_p99_ratio_live_on_off": p99[True] / p99[False] if p99[False] > 0 else float("nan"),
        "live_published": int(sum(r["published"] for r in on_runs)),
        "live_dropped": int(sum(r["dropped"] for r in on_runs)),
        "live_client_messages": int(sum(r["client_messages"] for r in on_runs)),
        "tf_encode_us_protobuf": pb_us, "tf_encode_us_json": json_us,
        "tf_encode_ratio_protobuf_json": pb_us / json_us,
    }
    for name, value in figures.items():
        print(f"{name}={value:.3f}" if isinstance(value, float) else f"{name}={value}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"figures": figures, "maps": args.maps, "model": str(args.model),
                                   "mode": "lockstep, live on/off alternating per map", "loadavg_1min": os.getloadavg()[0],
                                   "wall_s": time.monotonic() - t_start, "runs": runs}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
