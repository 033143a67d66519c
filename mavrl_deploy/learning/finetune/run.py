"""`run_finetune`: read, split, fine-tune both stages, evaluate, export, record."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mavrl_deploy.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from mavrl_deploy.learning.finetune.config import FORMAT, FinetuneConfig, FinetuneError
from mavrl_deploy.learning.finetune.logs import FlightSequence, camera_text, load_flight_logs, split_flights
from mavrl_deploy.learning.finetune.model_folder import check_out_dir, torch_weights_dir
from mavrl_deploy.learning.finetune.packing import Packed, pack
from mavrl_deploy.learning.finetune.report import FinetuneReport, error_lines, plot_reconstructions, table2_markdown
from mavrl_deploy.learning.finetune.stages import finetune_memory, finetune_vae
from mavrl_deploy.learning.finetune.table2 import eval_targets, table2
from mavrl_deploy.learning.folder_swap import swap_into_place
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.recon_errors import TERM_NAMES
from mavrl_deploy.learning.runio import read_json, write_json
from mavrl_deploy.learning.vae import VAE


def _log_record(seq: FlightSequence, split: str) -> dict[str, Any]:
    return {"file": seq.path.name, "path": str(seq.path), "sha256": seq.sha256, "policy_ticks": seq.n_steps,
            "sequences": int(seq.starts.sum()), "split": split, "camera": camera_text(seq.intrinsics),
            "warnings": list(seq.warnings)}


def _save_data(path: Path, train: list[FlightSequence], val: list[FlightSequence], records: list[dict]) -> None:
    arrays = {}
    for tag, seqs in (("train", train), ("val", val)):
        p = pack(seqs)
        arrays.update({f"{tag}_images": p.images, f"{tag}_x": p.x, f"{tag}_starts": p.starts, f"{tag}_offsets": p.offsets})
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    write_json(path.with_suffix(".json"), {"format": FORMAT, "logs": records})


def _load_data(path: Path) -> tuple[Packed, Packed, list[dict]]:
    with np.load(path) as d:
        packs = [Packed(d[f"{t}_images"], d[f"{t}_x"], d[f"{t}_starts"], d[f"{t}_offsets"]) for t in ("train", "val")]
    return packs[0], packs[1], read_json(path.with_suffix(".json"))["logs"]


def _finish_model_folder(folder: Path, record: dict[str, Any], card_section: str, figure: Path) -> None:
    """Add the fine-tuning record to manifest.extra and MODEL_CARD.md, the figure beside them, and re-hash."""
    from mavrl_deploy.manifest import hash_folder, read_manifest, write_manifest

    shutil.copy2(figure, folder / "finetune_reconstruction.png")
    card = folder / "MODEL_CARD.md"
    card.chmod(0o644)
    card.write_text(card.read_text(encoding="utf-8").rstrip("\n") + "\n\n" + card_section, encoding="utf-8")
    m = read_manifest(folder)
    write_manifest(folder, dataclasses.replace(m, files=hash_folder(folder), extra={**m.extra, "finetune": record}))
    for dirpath, _dirs, files in os.walk(folder):
        os.chmod(dirpath, 0o755)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o644)


def run_finetune(logs: list[str | Path], model_dir: str | Path, out_dir: str | Path, *, run_dir: str | Path | None = None,
                 cfg: FinetuneConfig = FinetuneConfig(), torch_dir: str | Path | None = None, resume: bool = False,
                 overwrite: bool = False, skip_bad: bool = False, expected_camera=None, gravity_align_camera=None,
                 name: str | None = None, export_steps: int = 200, fused: str = "auto", progress: bool = True,
                 print_fn: Callable[[str], None] = print) -> FinetuneReport:
    """The whole `mavrl finetune`: logs -> stage 1 (VAE) -> stage 2 (LSTM) -> Table II before/after -> export.

    run_dir holds the resumable state (default runs/finetune-<out name>); resume=True continues it (the logs
    must be the same files). gravity_align_camera: a config.CameraConfig whose mount re-projects each frame
    with the logged attitude, for flights flown with [policy] gravity_align = true. fused: export_model's choice
    of the fused step.onnx; export_steps: held-out ticks per parity sequence.
    """
    from mavrl_deploy.depth import DepthPreprocessSpec, camera_pose, relevel_depth
    from mavrl_deploy.learning.export import export_model
    from mavrl_deploy.learning.export_errors import ExportError
    from mavrl_deploy.manifest import ManifestError, sha256_file, verify_model_dir

    t_start = time.monotonic()
    # Relative paths are the working directory's (model_location.py); absolute from here on, so the export's
    # checks and the final rename see the same folders however deep they run.
    model_dir, out_dir = Path(model_dir).absolute(), Path(out_dir).absolute()
    run_dir = Path(run_dir).absolute() if run_dir is not None else Path("runs").absolute() / f"finetune-{out_dir.name}"
    try:
        parent = verify_model_dir(model_dir)
    except ManifestError as exc:
        raise FinetuneError(f"--model {model_dir}: {exc}") from exc
    inputs = [("--run-dir", run_dir), ("--torch", Path(torch_dir) if torch_dir else None), *(("--logs", Path(p)) for p in logs)]
    check_out_dir(out_dir, model_dir, overwrite, inputs)
    tdir = torch_weights_dir(model_dir, torch_dir)
    try:
        vae, memory, actor, parent_cfg = load_checkpoint(tdir)
    except CheckpointError as exc:
        raise FinetuneError(str(exc)) from exc
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    spec = DepthPreprocessSpec.from_dict(parent.depth_preprocessing, f"{model_dir}/manifest.json: depth_preprocessing")
    period = float(parent.policy_period_s)
    state_path = run_dir / "finetune_state.json"
    if state_path.is_file() and not resume:
        raise FinetuneError(f"{run_dir}: a fine-tuning run exists there; pass --resume to continue it or use another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    data_path = run_dir / "data.npz"
    log_paths = [Path(p) for p in logs]
    if resume and data_path.is_file():
        train_p, val_p, records = _load_data(data_path)
        wanted = {r["sha256"] for r in records}
        have = set()
        for p in log_paths:
            if not p.is_file():
                raise FinetuneError(f"{p}: no such flight log")
            have.add(sha256_file(p))
        if not wanted <= have:
            raise FinetuneError(f"{run_dir}: the run being resumed used other logs ({', '.join(r['file'] for r in records)}); "
                                "pass the same --logs or use another --run-dir")
        print_fn(f"finetune: resuming {run_dir} ({train_p.n_flights} training, {val_p.n_flights} held-out flights)")
    else:
        align = None
        if gravity_align_camera is not None:
            cam = gravity_align_camera

            def align(depth_mm, intrinsics, q_enu_flu):
                _, q_cam = camera_pose(np.zeros(3), q_enu_flu, cam.position_body_m, cam.rpy_body_deg)
                return relevel_depth(depth_mm, intrinsics, q_cam)[0]
        seqs = load_flight_logs(log_paths, spec, memory.state_dim, cfg, expected_camera=expected_camera, skip_bad=skip_bad,
                                policy_period_s=period, gravity_align=align, warn=print_fn, progress=progress)
        train_s, val_s = split_flights(seqs, cfg.held_out_fraction)
        records = [_log_record(s, "train") for s in train_s] + [_log_record(s, "held-out") for s in val_s]
        train_p, val_p = pack(train_s), pack(val_s)
        if len(train_p.images) < cfg.min_train_steps:
            raise FinetuneError(f"the {train_p.n_flights} training flight(s) hold {len(train_p.images)} usable policy ticks; at "
                                f"least {cfg.min_train_steps} are needed (about {cfg.min_train_steps * period:.0f} s of "
                                "flight); record more flights")
        _save_data(data_path, train_s, val_s, records)
    write_json(state_path, {"format": FORMAT, "model": str(model_dir), "out": str(out_dir), "config": dataclasses.asdict(cfg)})
    horizon, terms = memory.horizon_steps, memory.recon_terms
    print_fn(f"finetune: {train_p.n_flights} training flights ({len(train_p.images)} policy ticks, "
             f"{len(train_p.images) * period / 60:.1f} min), {val_p.n_flights} held out ({len(val_p.images)} ticks); "
             f"T = {horizon}, terms {dict(zip(TERM_NAMES, terms, strict=True))}")
    targets = eval_targets(val_p, terms, horizon, cfg.eval_max_targets)
    parent_vae = VAE(vae.latent_dim)
    parent_vae.load_state_dict(vae.state_dict())
    parent_mem = MemoryLSTM(memory.z_dim, memory.state_dim, memory.hidden_dim, terms, horizon)
    parent_mem.load_state_dict(memory.state_dict())
    before = table2(parent_vae.eval(), parent_mem.eval(), val_p, targets, keep_examples=4)
    vidx = np.linspace(0, len(val_p.images) - 1, min(len(val_p.images), cfg.vae_val_images)).round().astype(np.int64)
    vae_summary = finetune_vae(vae, train_p, val_p.images[vidx], cfg, run_dir / "stage1_vae", print_fn, progress)
    mem_summary = finetune_memory(memory, vae, train_p, val_p, cfg, run_dir / "stage2_memory", print_fn, progress)
    after = table2(vae.eval(), memory.eval(), val_p, targets, keep_examples=4)
    figure = run_dir / "reconstruction.png"
    plot_reconstructions(figure, val_p, targets, horizon, before, after)
    minutes = (time.monotonic() - t_start) / 60.0
    lines = error_lines(before["table"], after["table"])
    md = table2_markdown(before["table"], after["table"], horizon, len(targets), val_p.n_flights)
    (run_dir / "table2.md").write_text(md, encoding="utf-8")
    record = {
        "format": FORMAT,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "parent_model": {"name": parent.name, "path": str(model_dir),
                         "manifest_sha256": sha256_file(model_dir / "manifest.json")},
        "logs": records,
        "held_out": {"flights": val_p.n_flights, "policy_ticks": int(len(val_p.images)), "targets": int(len(targets))},
        "train": {"flights": train_p.n_flights, "policy_ticks": int(len(train_p.images))},
        "table2_before": {k: list(v) for k, v in before["table"].items()},
        "table2_after": {k: list(v) for k, v in after["table"].items()},
        "stage1_vae": vae_summary, "stage2_memory": mem_summary,
        "policy": "unchanged: policy.pt copied from the parent byte for byte",
        "config": dataclasses.asdict(cfg),
        "minutes": minutes,
    }
    write_json(run_dir / "report.json", record)
    # The checkpoint for export: the parent's config (same network, preprocessing, x_t) with the fine-tuning recorded.
    ckpt = run_dir / "checkpoint"
    training = {"kind": "finetune (mavrl finetune: VAE Eq. 1, then LSTM Eq. 2 with the encoder frozen; policy frozen)",
                "parent": parent.name, "logs": [f"{r['file']} sha256 {r['sha256'][:16]} ({r['split']})" for r in records],
                "table2_before": record["table2_before"], "table2_after": record["table2_after"],
                "parent_training": parent_cfg.get("training")}
    config = {k: v for k, v in parent_cfg.items() if k not in ("network", "format")}
    config.update(training=training, finetune={k: record[k] for k in ("logs", "table2_before", "table2_after", "held_out")})
    save_checkpoint(ckpt, vae, memory, actor, config)
    shutil.copy2(tdir / "policy.pt", ckpt / "policy.pt")      # the policy is the parent's, to the byte
    sequences = []
    for i in range(min(2, val_p.n_flights)):
        sl = val_p.flight(i)
        n = min(export_steps, sl.stop - sl.start)
        sequences.append((np.ascontiguousarray(val_p.images[sl][:n]), np.ascontiguousarray(val_p.x[sl][:n])))
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.finetune-"))
    stage_model = stage / out_dir.name
    try:
        try:
            export_model(ckpt, stage_model, name=name or out_dir.name, parent_model_dir=model_dir, fused=fused,
                         sequences=sequences if memory.state_dim == len(val_p.x[0]) else None,
                         log=lambda s: print_fn(f"finetune: {s}"))
        except (ExportError, CheckpointError, ManifestError) as exc:
            raise FinetuneError(f"export of the fine-tuned model failed: {exc}") from exc
        section = ("## Fine-tuning (mavrl finetune)\n\n"
                   f"Fine-tuned from `{parent.name}` on {train_p.n_flights} logged flight(s) "
                   f"({len(train_p.images)} policy ticks), evaluated on {val_p.n_flights} held-out flight(s); the VAE "
                   "(Eq. 1) and then the LSTM with its reconstruction head (Eq. 2, encoder frozen) were fine-tuned, the "
                   "policy was not touched.\n\n" + md + "\n| log | split | sha256 |\n|---|---|---|\n"
                   + "".join(f"| {r['file']} | {r['split']} | `{r['sha256']}` |\n" for r in records)
                   + "\nReconstructions: `finetune_reconstruction.png`.\n")
        _finish_model_folder(stage_model, record, section, figure)
        verify_model_dir(stage_model)
        check_out_dir(out_dir, model_dir, overwrite, inputs)   # again: the folder may have changed while training
        swap_into_place(stage_model, out_dir)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    print_fn(f"finetune: wrote {out_dir} (manifest parent {parent.name}, {len(records)} logs by sha256, before/after "
             f"errors); figure {figure}")
    lines.append(f"finetune_minutes={minutes:.2f}")
    return FinetuneReport(out_dir, run_dir, before["table"], after["table"], int(len(targets)),
                          tuple(r["file"] for r in records if r["split"] == "train"),
                          tuple(r["file"] for r in records if r["split"] == "held-out"),
                          int(len(train_p.images)), int(len(val_p.images)), minutes, figure, tuple(lines))
