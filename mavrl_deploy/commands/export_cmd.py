"""`mavrl export --checkpoint DIR --out models/NAME`: torch checkpoint -> verified ONNX model folder (parity-checked)."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a torch checkpoint to an ONNX model folder, verified against torch",
                       description="Trace the checkpoint's encoder, memory LSTM step, policy and decoder to ONNX "
                                   "(fixed opset, onnx.checker), write manifest.json (sha256 of every file, I/O, "
                                   "preprocessing, action scale), MODEL_CARD.md and a copy of the torch weights, and "
                                   "check torch vs ONNX Runtime on rendered depth sequences with the LSTM state "
                                   "carried (max action error <= 1e-4); on failure nothing is written.")
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="checkpoint folder (vae.pt, memory.pt, policy.pt, config.json), e.g. runs/train/final")
    p.add_argument("--out", required=True, metavar="DIR", help="model folder to write, e.g. models/NAME (replaced whole)")
    p.add_argument("--name", default=None, help="model name in the manifest (default: the --out folder name)")
    p.add_argument("--parent", default=None, metavar="DIR",
                   help="model folder this one was fine-tuned from (recorded in the manifest)")
    p.add_argument("--fused", choices=("auto", "always", "never"), default="auto",
                   help="keep the fused step.onnx: auto = only if it measured faster than the three graphs")
    p.add_argument("--sequences", type=int, default=2, help="rendered depth sequences for the parity check")
    p.add_argument("--steps", type=int, default=200, help="steps per parity sequence (LSTM state carried)")
    p.add_argument("--seed", type=int, default=0, help="seed of the rendered parity worlds")
    p.add_argument("--overwrite", action="store_true",
                   help="write into --out even if it is a non-empty folder that is not a model folder (files export "
                        "does not write are kept and hashed, as for an existing model folder)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from mavrl_deploy.learning.checkpoint import CheckpointError
    from mavrl_deploy.learning.export import export_model
    from mavrl_deploy.learning.export_errors import ExportError
    from mavrl_deploy.manifest import ManifestError

    if args.sequences < 1 or args.steps < 1:
        print("mavrl export: --sequences and --steps must be >= 1", file=sys.stderr)
        return 2
    try:
        report = export_model(args.checkpoint, args.out, name=args.name, parent_model_dir=args.parent, fused=args.fused,
                              n_sequences=args.sequences, steps=args.steps, seed=args.seed, overwrite=args.overwrite)
    except (ExportError, CheckpointError, ManifestError) as exc:
        print(f"mavrl export: {exc}", file=sys.stderr)
        return 1
    print(f"export_max_abs_action_error={report.max_abs_action_error:.3e}")
    print(f"export_fused_step_kept={str(report.fused_kept).lower()}")
    return 0
