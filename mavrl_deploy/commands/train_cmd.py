"""`mavrl train {ppo-free,collect,vae,memory,ppo,all,evaluate,publish}`: the MAVRL training stages, chained or one by one."""

from __future__ import annotations

import argparse
from pathlib import Path

_STAGE_OF = {"ppo-free": "ppo_free", "collect": "collect", "vae": "vae", "memory": "memory", "imitation": "imitation",
             "ppo": "ppo"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the VAE, memory LSTM and PPO policy (paper stages 1-5), evaluate, publish",
                       description="The MAVRL training pipeline in the kinematic simulator. Every stage logs to "
                                   "RUN_DIR/train.log, checkpoints, and continues with --resume.")
    s = p.add_subparsers(dest="train_cmd", required=True,
                         metavar="{ppo-free,collect,vae,memory,imitation,ppo,all,evaluate,publish}")
    helps = {"ppo-free": "stage 1: PPO with random frozen VAE/LSTM on obstacle-free maps",
             "collect": "stage 2: depth sequences flown by the stage-1 policy",
             "vae": "stage 3: train the VAE (Eq. 1) on the collected images",
             "memory": "stage 4: train the LSTM (Eq. 2) with the VAE frozen; prints Table II",
             "imitation": "stage 5a (--preset imitation): DAgger from a privileged map-aware expert before PPO",
             "ppo": "stage 5: retrain PPO with VAE+LSTM frozen over varying complexity",
             "all": "stages 1-5 in order (finished ones skipped), then evaluate"}
    for name, text in helps.items():
        c = s.add_parser(name, help=text)
        _common(c)
        if name in ("memory", "all"):
            c.add_argument("--recon", nargs=3, metavar=("PAST", "CURRENT", "FUTURE"), type=int, choices=(0, 1),
                           help="lambda per reconstruction term, e.g. --recon 1 1 0 (the default: I_t & I_t-T)")
            c.add_argument("--horizon", type=int, choices=(10, 20), help="T in policy steps (0.1 s each); default 10")
        c.set_defaults(func=_guarded(_run_stage), stage_name=name)
    e = s.add_parser("evaluate", help="fly a checkpoint on unseen seeded maps; prints success_sparse= ... speed_dense_m_s=")
    e.add_argument("--run-dir", type=Path, default=Path("runs/default"), help="run directory (default runs/default)")
    e.add_argument("--checkpoint", type=Path, help="checkpoint directory (default RUN_DIR/stage5_ppo/ckpt)")
    e.add_argument("--episodes", type=int, default=100, help="episodes per group (default 100)")
    e.add_argument("--maps", type=int, default=10, help="maps per group (default 10)")
    e.add_argument("--out", type=Path, help="where eval.json / eval.md go (default RUN_DIR/eval)")
    e.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    e.set_defaults(func=_guarded(_evaluate))
    pb = s.add_parser("publish", help="copy the stage-5 fp32 weights to models/default/torch/ (for export)")
    pb.add_argument("--run-dir", type=Path, default=Path("runs/default"), help="run directory (default runs/default)")
    pb.add_argument("--dest", type=Path, help="destination (default models/default/torch)")
    pb.add_argument("--checkpoint", type=Path, help="checkpoint to publish (default RUN_DIR/stage5_ppo/ckpt)")
    pb.add_argument("--eval-dir", type=Path, help="folder with its eval.md / eval.json (default RUN_DIR/eval)")
    pb.add_argument("--force", action="store_true", help="overwrite even when DEST's parent holds an exported model")
    pb.set_defaults(func=_guarded(_publish))


def _guarded(handler):  # noqa: ANN001, ANN202 - wraps a subcommand handler
    """Expected user errors (an existing run without --resume, a missing stage output or checkpoint) become one
    line on stderr and exit status 1 instead of a traceback."""

    def run(args: argparse.Namespace) -> int:
        import sys

        try:
            return handler(args)
        except (FileExistsError, FileNotFoundError, ValueError) as exc:
            print(f"mavrl train: {exc}", file=sys.stderr)
            return 1

    return run


def _common(c: argparse.ArgumentParser) -> None:
    c.add_argument("--run-dir", type=Path, default=Path("runs/default"), help="run directory (default runs/default)")
    c.add_argument("--preset", default="default", choices=("default", "paper", "imitation", "tiny", "tiny-imitation"),
                   help="recipe and budget for a new run: default = imitation, our recipe (DAgger warm start, "
                        "denser maps, room for speed: what the shipped model was trained with); paper = the "
                        "published stages 1-5 exactly; tiny* = CI-sized")
    c.add_argument("--encoders-from", type=Path, metavar="CHECKPOINT",
                   help="a new run only: take the VAE and LSTM from this checkpoint (e.g. models/default/torch) and "
                        "mark stages 1-4 done, so the run trains only the policy")
    c.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR (required when it exists)")
    c.add_argument("--free-steps", type=int, help="stage-1 total env steps (overrides the preset / saved config)")
    c.add_argument("--ppo-steps", type=int, help="stage-5 total env steps (e.g. 8000000 to extend a run)")
    c.add_argument("--warmup-iters", type=int, help="stage-5 iterations at the warm-up radius before the dense curriculum")
    c.add_argument("--imitation-rounds", type=int, help="stage-5a DAgger rounds (e.g. 20 to extend a run)")
    c.add_argument("--dense-rounds", type=int, help="stage-5a: the last N rounds on the dense maps (dense_radius_m)")
    c.add_argument("--expert-speed", nargs=2, type=float, metavar=("MIN", "MAX"),
                   help="stage-5a expert speed in clutter and in the open, m/s; MIN = MAX trains the fixed-speed "
                        "baseline (paper §V-B)")
    c.add_argument("--collect-files", type=int, help="stage-2 number of files")
    c.add_argument("--collect-envs", type=int, help="stage-2 drones per file")
    c.add_argument("--vae-minutes", type=float, help="stage-3 wall-clock budget")
    c.add_argument("--memory-minutes", type=float, help="stage-4 wall-clock budget")
    c.add_argument("--threads", type=int, help="torch threads (default 1)")
    c.add_argument("--no-eval", action="store_true", help="`all` only: skip the final evaluation")


def _overrides(args: argparse.Namespace) -> tuple[dict, dict]:
    ov: dict[str, dict] = {"ppo_free": {}, "ppo": {}, "collect": {}, "vae": {}, "memory": {}, "imitation": {}}
    if args.free_steps is not None:
        ov["ppo_free"]["total_steps"] = args.free_steps
    if args.ppo_steps is not None:
        ov["ppo"]["total_steps"] = args.ppo_steps
    if args.warmup_iters is not None:
        ov["ppo"]["warmup_iters"] = args.warmup_iters
    if args.imitation_rounds is not None:
        ov["imitation"]["rounds"] = args.imitation_rounds
    if args.dense_rounds is not None:
        ov["imitation"]["dense_rounds"] = args.dense_rounds
    if args.expert_speed is not None:
        ov["imitation"]["expert_v_min_m_s"], ov["imitation"]["expert_v_max_m_s"] = args.expert_speed
    if args.collect_files is not None:
        ov["collect"]["n_files"] = args.collect_files
    if args.collect_envs is not None:
        ov["collect"]["n_envs"] = args.collect_envs
    if args.vae_minutes is not None:
        ov["vae"]["max_minutes"] = args.vae_minutes
    if args.memory_minutes is not None:
        ov["memory"]["max_minutes"] = args.memory_minutes
    if getattr(args, "recon", None) is not None:
        ov["memory"]["recon_terms"] = tuple(bool(v) for v in args.recon)
    if getattr(args, "horizon", None) is not None:
        ov["memory"]["horizon_steps"] = args.horizon
    top = {"torch_threads": args.threads} if args.threads else {}
    return ov, top


def _quiet_openmp() -> None:
    """Idle OpenMP workers sleep instead of spinning. The camera's numba kernels run on an OpenMP pool whose
    threads otherwise spin after every frame and take the core from the torch encoder: measured 7.2 -> 1.7
    CPU ms per rendered + encoded frame (bench/train_throughput.py). Must run before numba or torch load."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _graceful_signals() -> None:
    """SIGTERM (and SIGINT, which a nohup'd background job ignores) raise KeyboardInterrupt, so every stage's
    `finally` writes its checkpoint before the process exits."""
    import signal

    def _raise(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, _raise)
    signal.signal(signal.SIGINT, _raise)


def _run_stage(args: argparse.Namespace) -> int:
    _quiet_openmp()
    import dataclasses

    from mavrl_deploy.learning.pipeline import load_or_init_config, run_all, run_stage
    from mavrl_deploy.learning.runio import setup_logging, write_json
    from mavrl_deploy.learning.train_config import to_dict

    if getattr(args, "recon", None) is not None and not any(args.recon):
        raise SystemExit("mavrl train: --recon needs at least one 1 (past, current, future)")
    setup_logging(args.run_dir)
    _graceful_signals()
    ov, top = _overrides(args)
    # `all` always resumes its own stages; a stage command needs --resume to touch an existing run.
    resume = args.resume
    new_run = not (args.run_dir / "train_config.json").is_file()
    cfg = load_or_init_config(args.run_dir, args.preset, resume, ov)
    if args.encoders_from is not None:
        if not new_run:
            raise ValueError(f"--encoders-from: {args.run_dir} is an existing run; seed the encoders into a new one")
        from mavrl_deploy.learning.pipeline import seed_encoders

        seed_encoders(args.run_dir, args.encoders_from)
    if top:
        cfg = dataclasses.replace(cfg, **top)
        write_json(args.run_dir / "train_config.json", to_dict(cfg))
    if args.stage_name == "all":
        run_all(args.run_dir, cfg, resume=True, evaluate=not args.no_eval)
    else:
        run_stage(_STAGE_OF[args.stage_name], args.run_dir, cfg, resume=True)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    _quiet_openmp()
    import dataclasses

    from mavrl_deploy.learning.evaluate import evaluate_checkpoint
    from mavrl_deploy.learning.runio import setup_logging
    from mavrl_deploy.learning.train_config import EvalConfig

    setup_logging(args.run_dir)
    ck = args.checkpoint or args.run_dir / "stage5_ppo" / "ckpt"
    cfg = dataclasses.replace(EvalConfig(), episodes_per_group=args.episodes, maps_per_group=min(args.maps, args.episodes))
    evaluate_checkpoint(ck, cfg, args.out or args.run_dir / "eval", threads=args.threads)
    return 0


def _publish(args: argparse.Namespace) -> int:
    from mavrl_deploy.learning.pipeline import DEFAULT_PUBLISH_DIR, publish

    for path in publish(args.run_dir, args.dest or DEFAULT_PUBLISH_DIR, args.checkpoint, args.eval_dir, force=args.force):
        print(path)
    return 0
