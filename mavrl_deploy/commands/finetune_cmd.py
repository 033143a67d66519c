"""`mavrl finetune --logs A.mcap [B.mcap ...] --model models/NAME --out models/NEW`: encoder fine-tuning on flight logs."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from mavrl_deploy.commands.argtypes import open_fraction, positive_float, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "finetune", help="fine-tune the VAE and LSTM of a model on MCAP flight logs (policy frozen) and export it",
        description="Read the depth frames and states of MCAP flight logs (through the same preprocessing the daemon "
                    "uses), split them by flight into training and held-out sets, fine-tune the VAE (paper Eq. 1) and "
                    "then the LSTM and its reconstruction head with the new encoder frozen (Eq. 2, the model's T and "
                    "terms), with early stopping on the held-out flights; print the held-out Table II errors before "
                    "and after, write a reconstruction figure, and export the result (ONNX, manifest naming the parent, "
                    "the logs by sha256 and the errors, MODEL_CARD.md). The policy is never touched.")
    p.add_argument("--logs", nargs="+", required=True, metavar="MCAP", help="flight logs (mavrl fly / dry-run flight.mcap)")
    p.add_argument("--model", required=True, metavar="DIR", help="the parent model folder (with its torch/ weights)")
    p.add_argument("--out", required=True, metavar="DIR", help="the fine-tuned model folder to write (not the parent)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="checkpoints, curves, figure and report (default runs/finetune-<out name>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir (same logs)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--torch", default=None, metavar="DIR",
                   help="the parent's torch weights (vae.pt, memory.pt, policy.pt, config.json); default MODEL/torch")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="the drone's calibration file: its [camera] is the resolution every log must have, and with "
                        "[policy] gravity_align = true the frames are re-levelled as in flight")
    p.add_argument("--skip-bad", action="store_true",
                   help="leave out unusable logs with a warning instead of stopping (at least 2 must remain)")
    p.add_argument("--preset", choices=("default", "tiny"), default="default", help="budgets (tiny: smoke tests)")
    p.add_argument("--vae-minutes", type=positive_float, default=None, help="stage 1 wall-clock budget")
    p.add_argument("--memory-minutes", type=positive_float, default=None, help="stage 2 wall-clock budget")
    p.add_argument("--vae-batches", type=positive_int, default=None,
                   help="stage 1 batch budget (default 1200; whichever of batches and minutes ends first stops it: "
                        "give batches and generous minutes for a result that does not depend on the machine's load)")
    p.add_argument("--memory-batches", type=positive_int, default=None, help="stage 2 batch budget (default 600)")
    p.add_argument("--held-out-fraction", type=open_fraction, default=None, help="share of the flights held out (default 0.2)")
    p.add_argument("--seed", type=int, default=None, help="seed of batch sampling")
    p.add_argument("--fused", choices=("auto", "always", "never"), default="auto",
                   help="export: keep the fused step.onnx (auto = only if it measured faster), as `mavrl export`")
    p.add_argument("--name", default=None, help="model name in the manifest (default: the --out folder name)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from mavrl_deploy.learning.finetune.config import TINY_CONFIG, FinetuneConfig, FinetuneError
    from mavrl_deploy.learning.finetune.run import run_finetune

    cfg = TINY_CONFIG if args.preset == "tiny" else FinetuneConfig()
    overrides = {k: v for k, v in (("vae_max_minutes", args.vae_minutes), ("memory_max_minutes", args.memory_minutes),
                                   ("vae_max_batches", args.vae_batches), ("memory_max_batches", args.memory_batches),
                                   ("held_out_fraction", args.held_out_fraction), ("seed", args.seed)) if v is not None}
    expected_camera = align_camera = None
    try:
        cfg = dataclasses.replace(cfg, **overrides)
        if args.config is not None:
            from mavrl_deploy.config import load_drone_config
            from mavrl_deploy.records import CameraIntrinsics

            drone = load_drone_config(args.config)
            expected_camera = CameraIntrinsics.from_config(drone.camera)
            align_camera = drone.camera if drone.policy.gravity_align else None
        report = run_finetune(args.logs, args.model, args.out, run_dir=args.run_dir, cfg=cfg, torch_dir=args.torch,
                              resume=args.resume, overwrite=args.overwrite, skip_bad=args.skip_bad,
                              expected_camera=expected_camera, gravity_align_camera=align_camera, name=args.name,
                              fused=args.fused, progress=not args.no_progress)
    except FinetuneError as exc:
        print(f"mavrl finetune: {exc}", file=sys.stderr)
        return 1
    print((report.run_dir / "table2.md").read_text(encoding="utf-8"), end="")
    for line in report.lines:
        print(line)
    print(f"finetune_figure={report.figure}")
    return 0
