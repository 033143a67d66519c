"""`mavrl bench`: AvoidBench-style evaluation of the stack and its baselines (tables, p-values, plots); trains the variants."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = """\
Fly the model under test and its baselines on seeded maps grouped by Poisson radius (AvoidBench's outdoor
task: six groups over r = 2.1-5.3 m, denser = lower TRAV), --trials goals per map, and write OUT/trials.csv
and trials.json (one row per trial with its seeds and the `mavrl dry-run --world SEED --goal E N U` line that
replays it), OUT/summary.md and summary.json (success, collision, timeout, speed, AGV, path excess, energy,
relative end distance and tick time per group; permutation-test p-values with 10,000 permutations for the
success difference of every pair of stacks) and PNGs (success and AGV per group, success vs speed Pareto
front, trajectories of chosen trials).

--mode kinematic flies the training environment with each model's torch weights; --mode full flies the
deployment stack (sim camera with stereo error -> depth.py -> ONNX policy -> MPC -> MAVLink/UDP -> simulated
autopilot and dynamics) in lockstep on a virtual clock, the FlightLoop of `mavrl fly`.

Stacks: --model (default models/default), the variants found in runs/bench_*/model (fixed_speed,
current_only, default_continued), and the reactive planner (motion primitives on the same depth, same MPC).

--train-variant {fixed-speed,current-only,continued} instead fine-tunes a baseline from --model's torch weights into
--run-dir (see mavrl_deploy/benchmark/variants.py); export it with
`mavrl export --checkpoint RUN_DIR/stage5_ppo/ckpt --out RUN_DIR/model`.
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="AvoidBench-style benchmark of the model and baselines (kinematic or full stack)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="models/default", metavar="DIR", help="model under test (default models/default)")
    p.add_argument("--mode", choices=("kinematic", "full"), default="kinematic", help="which simulator (default kinematic)")
    p.add_argument("--maps", type=int, default=6, help="maps in all, spread over the groups (default 6)")
    p.add_argument("--groups", type=int, default=6, help="radius groups over 2.1-5.3 m (default 6; at most --maps)")
    p.add_argument("--trials", type=int, default=5, help="goals per map (default 5)")
    p.add_argument("--stacks", default=None, metavar="NAMES",
                   help="comma-separated subset of the stacks found, e.g. default,reactive (default: all)")
    p.add_argument("--baseline", action="append", default=[], metavar="NAME=DIR",
                   help="another exported model to compare (repeatable)")
    p.add_argument("--variants-root", default="runs", metavar="DIR", help="where runs/bench_*/model are looked for")
    p.add_argument("--no-reactive", action="store_true", help="leave the reactive planner out")
    p.add_argument("--config", default="", metavar="FILE",
                   help="full mode: calibration file of the simulated drone (default calibration/sim.toml)")
    p.add_argument("--timeout-s", type=float, default=60.0, help="avoid-phase limit per trial (default 60 s)")
    p.add_argument("--seed-base", type=int, default=None, help="first map seed scanned (default 5000000)")
    p.add_argument("--permutations", type=int, default=10_000, help="permutation-test permutations (default 10000)")
    p.add_argument("--workers", type=int, default=0, help="local processes (default: one per CPU)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the trials as Ray tasks on this cluster ('local' starts one here); needs `pip install ray`")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default runs/bench/MODE)")
    p.add_argument("--trajectories", type=int, default=3, help="maps whose trial-0 paths are plotted (default 3)")
    p.add_argument("--gap-with", default=None, metavar="DIR",
                   help="a run of the other mode on the same maps: print full minus kinematic success on their common trials")
    p.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                   help="instead of flying: merge earlier runs of the same maps and trials (other stacks) into --out")
    t = p.add_argument_group("training a baseline variant (--train-variant)")
    t.add_argument("--train-variant", choices=("fixed-speed", "current-only", "continued"), default=None,
                   help="fine-tune this variant from --model's torch weights instead of benchmarking")
    t.add_argument("--run-dir", default=None, metavar="DIR", help="variant run folder (default runs/bench_VARIANT)")
    t.add_argument("--source-run", default="runs/default", metavar="DIR",
                   help="the model's training run (read only: collected depth, SB3 critic) (default runs/default)")
    t.add_argument("--steps", type=int, default=184_000, help="PPO env steps of fine-tuning (default 184000)")
    t.add_argument("--memory-minutes", type=float, default=10.0, help="current-only: LSTM training budget (default 10)")
    t.add_argument("--v-desire", type=float, default=None, help="fixed-speed: v_desire m/s (default 1.7)")
    p.set_defaults(func=_run)


def _stacks(args: argparse.Namespace):
    from mavrl_deploy.benchmark.trial import StackSpec, default_stacks

    stacks = default_stacks(args.model, args.variants_root, reactive=not args.no_reactive)
    for item in args.baseline:
        name, sep, d = item.partition("=")
        if not sep or not name or not d:
            raise ValueError(f"--baseline {item!r}: expected NAME=DIR, e.g. fast=models/fast")
        stacks.insert(-1 if not args.no_reactive else len(stacks), StackSpec(name, "mavrl", d, "--baseline"))
    if args.stacks:
        want = [s.strip() for s in args.stacks.split(",") if s.strip()]
        names = [s.name for s in stacks]
        unknown = [w for w in want if w not in names]
        if unknown:
            raise ValueError(f"--stacks: unknown {unknown}; the stacks found are {names}")
        stacks = [s for s in stacks if s.name in want]
    return stacks


def _train(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from mavrl_deploy.benchmark.variants import DEFAULT_V_DESIRE_M_S, train_variant

    run_dir = Path(args.run_dir or f"runs/bench_{args.train_variant.replace('-', '_')}")
    out = train_variant(args.train_variant, run_dir, Path(args.model), Path(args.source_run), steps=args.steps,
                        memory_minutes=args.memory_minutes,
                        v_desire_m_s=args.v_desire if args.v_desire is not None else DEFAULT_V_DESIRE_M_S,
                        threads=1)
    print(f"bench_variant={args.train_variant} run_dir={run_dir} ppo_steps={out.get('ppo', {}).get('num_timesteps')}")
    return 0


def _print_gap(other_dir: str | None, out: Path, mode: str) -> None:
    """With --gap-with DIR (a run of the other mode): full minus kinematic success on the trials both flew."""
    from mavrl_deploy.benchmark import report
    from mavrl_deploy.benchmark.run import success_gap_lines

    if not other_dir:
        return
    mine, _ = report.read_rows(out)
    other, _ = report.read_rows(Path(other_dir))
    full, kin = (mine, other) if mode == "full" else (other, mine)
    for line in success_gap_lines(full, kin):
        print(line)


def _merge(args: argparse.Namespace) -> int:
    from mavrl_deploy.benchmark import plots, report

    if not args.out:
        print("mavrl bench: --merge needs --out DIR", file=sys.stderr)
        return 2
    try:
        rows, meta = report.merge_runs([Path(d) for d in args.merge])
    except ValueError as exc:
        print(f"mavrl bench: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out)
    summary = report.write_rows(out, rows, meta, args.permutations)
    summary["trav"] = meta.get("group_trav_m", {})
    plots.plot_groups(summary, out / "groups.png", meta["mode"])
    plots.plot_pareto(summary, out / "pareto.png", meta["mode"])
    for line in report.figure_lines(summary, meta["mode"]):
        print(line)
    _print_gap(args.gap_with, out, meta["mode"])
    print(f"wrote {out}/trials.csv, trials.json, summary.json, summary.md, groups.png, pareto.png ({len(rows)} trials)")
    return 0


def _run(args: argparse.Namespace) -> int:
    import dataclasses
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.train_variant:
        try:
            return _train(args)
        except (FileNotFoundError, ValueError) as exc:
            print(f"mavrl bench: {exc}", file=sys.stderr)
            return 1
    if args.merge:
        return _merge(args)
    from mavrl_deploy.benchmark.run import BenchError, run_bench
    from mavrl_deploy.benchmark.trial import BenchConfig

    if args.maps < 1 or args.groups < 1:
        print("mavrl bench: --maps and --groups must be >= 1", file=sys.stderr)
        return 2
    groups = min(args.groups, args.maps)
    if args.maps % groups:
        print(f"mavrl bench: --maps {args.maps} does not split evenly over {groups} groups; pass a multiple of --groups",
              file=sys.stderr)
        return 2
    try:
        cfg = BenchConfig(mode=args.mode, groups=groups, maps=args.maps // groups, trials=args.trials,
                          timeout_s=args.timeout_s, permutations=args.permutations, workers=args.workers,
                          drone_config=str(Path(args.config).resolve()) if args.config else "")
        if args.seed_base is not None:
            cfg = dataclasses.replace(cfg, seed_base=args.seed_base)
        stacks = _stacks(args)
        out = Path(args.out or f"runs/bench/{args.mode}")
        run_bench(cfg, stacks, out, ray_address=args.ray, print_fn=lambda s: print(s, flush=True),
                  trajectories=args.trajectories)
    except (BenchError, ValueError, RuntimeError) as exc:
        print(f"mavrl bench: {exc}", file=sys.stderr)
        return 1
    _print_gap(args.gap_with, out, args.mode)
    return 0
