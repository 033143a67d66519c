"""The chained training run: stages 1-5 in order, each skipped once DONE, each resumable; plus config and publish.

A run directory (runs/NAME, ignored by git) holds train_config.json (the configuration it was started
with; a resume reads it back), train.log, and one folder per stage. `publish` copies the stage-5
fp32 weights (vae.pt, memory.pt, policy.pt, config.json) to models/default/torch/ for the export engineer,
with the training curves, the LSTM's Table II and the latest evaluation table.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path
from typing import Any

from mavrl_deploy.learning.runio import LOG, read_json, setup_logging, stage_done, write_json
from mavrl_deploy.learning.train_config import PRESETS, TrainConfig, from_dict, to_dict

STAGES = ("ppo_free", "collect", "vae", "memory", "imitation", "ppo")
STAGE_DIR_NAMES = {"ppo_free": "stage1_ppo_free", "collect": "stage2_collect", "vae": "stage3_vae",
                   "memory": "stage4_memory", "imitation": "stage5a_imitation", "ppo": "stage5_ppo"}
ENCODER_STAGES = ("ppo_free", "collect", "vae", "memory")  # what `seed_encoders` stands in for
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PUBLISH_DIR = REPO_ROOT / "models" / "default" / "torch"


def load_or_init_config(run_dir: Path, preset: str, resume: bool, overrides: dict[str, dict[str, Any]] | None = None
                        ) -> TrainConfig:
    """The run's config: train_config.json when it exists (requires --resume), else the preset; overrides
    ({"ppo": {"total_steps": N}, ...}) are applied and saved, so a resumed run can be extended."""
    path = run_dir / "train_config.json"
    if path.is_file():
        if not resume:
            raise FileExistsError(f"{path}: this run exists; pass --resume to continue it, or another --run-dir")
        cfg = from_dict(read_json(path))
    else:
        if preset not in PRESETS:
            raise ValueError(f"--preset {preset!r}: expected one of {sorted(PRESETS)}")
        cfg = PRESETS[preset]()
    for section, changes in (overrides or {}).items():
        if changes:
            cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **changes)})
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(path, to_dict(cfg))
    return cfg


def run_stage(stage: str, run_dir: Path, cfg: TrainConfig, resume: bool) -> dict[str, Any]:
    """One stage by name (see STAGES)."""
    if stage in ("ppo_free", "ppo"):
        from mavrl_deploy.learning.ppo_stage import run_ppo_stage

        return run_ppo_stage(run_dir, cfg, stage, resume=resume)
    if stage == "collect":
        from mavrl_deploy.learning.collect import run_collect

        return run_collect(run_dir, cfg, resume=resume)
    if stage == "vae":
        from mavrl_deploy.learning.train_vae import run_train_vae

        return run_train_vae(run_dir, cfg, resume=resume)
    if stage == "memory":
        from mavrl_deploy.learning.train_memory import run_train_memory

        return run_train_memory(run_dir, cfg, resume=resume)
    if stage == "imitation":
        from mavrl_deploy.learning.imitation import run_imitation

        return run_imitation(run_dir, cfg, resume=resume)
    raise ValueError(f"unknown stage {stage!r}; expected one of {STAGES}")


def stages_of(cfg: TrainConfig) -> tuple[str, ...]:
    """The stages a recipe runs, in order (the paper's recipe has no imitation stage)."""
    return tuple(s for s in STAGES if s != "imitation" or cfg.recipe == "imitation")


def seed_encoders(run_dir: Path, checkpoint: Path) -> list[Path]:
    """Start a run from another model's trained VAE and LSTM: stages 1-4 are written as done from the checkpoint's
    vae.pt / memory.pt, so `all` goes straight to the policy stages (a new policy recipe on a proven encoder)."""
    import torch

    from mavrl_deploy.learning.checkpoint import load_checkpoint

    for stage in ENCODER_STAGES:
        if (run_dir / STAGE_DIR_NAMES[stage]).exists():
            raise FileExistsError(f"{run_dir / STAGE_DIR_NAMES[stage]}: exists; seed the encoders into a new run directory")
    vae, memory, _, ck = load_checkpoint(checkpoint)
    note = {"seeded_from": checkpoint.name if checkpoint.is_absolute() else str(checkpoint),
            "network": ck.get("network", {})}
    vdir, mdir = run_dir / STAGE_DIR_NAMES["vae"], run_dir / STAGE_DIR_NAMES["memory"]
    vdir.mkdir(parents=True)
    mdir.mkdir(parents=True)
    torch.save(vae.state_dict(), vdir / "vae.pt")
    torch.save(memory.state_dict(), mdir / "memory.pt")
    write_json(mdir / "memory_config.json", {"state_dim": memory.state_dim, "recon_terms": list(memory.recon_terms),
                                             "horizon_steps": memory.horizon_steps, "vae": "seeded"})
    for stage in ENCODER_STAGES:
        sdir = run_dir / STAGE_DIR_NAMES[stage]
        sdir.mkdir(parents=True, exist_ok=True)
        write_json(sdir / "DONE", note)
    return [vdir / "vae.pt", mdir / "memory.pt", mdir / "memory_config.json"]


def run_all(run_dir: Path, cfg: TrainConfig, resume: bool, evaluate: bool = True) -> dict[str, Any]:
    """The recipe's stages in order (those already DONE are skipped), then an evaluation of the stage-5 checkpoint."""
    setup_logging(run_dir)
    out: dict[str, Any] = {}
    for stage in stages_of(cfg):
        sdir = run_dir / STAGE_DIR_NAMES[stage]
        if stage_done(sdir):
            LOG.info("all: %s already done, skipped", stage)
            continue
        t = time.monotonic()
        LOG.info("all: stage %s starts", stage)
        # Every stage resumes its own partial state inside a chained run (resume=True for the stage itself).
        out[stage] = run_stage(stage, run_dir, cfg, resume=True)
        LOG.info("all: stage %s finished in %.0f s: %s", stage, time.monotonic() - t, out[stage])
    if evaluate:
        from mavrl_deploy.learning.evaluate import evaluate_checkpoint

        out["evaluate"] = evaluate_checkpoint(run_dir / "stage5_ppo" / "ckpt", cfg.evaluate, run_dir / "eval",
                                              threads=cfg.torch_threads)
    return out


def published_from(run_dir: Path, src: Path) -> str:
    """Where a published checkpoint came from, as RUN_NAME/PATH_IN_RUN (e.g. default/stage5_ppo/ckpt): it goes into the
    manifest and the model card, so it names the run, never an absolute or temporary path of the machine that trained
    it. A checkpoint outside the run directory (a frozen copy) is named by its folder alone."""
    run, ckpt = run_dir.resolve(), src.resolve()
    if ckpt.is_relative_to(run):
        return f"{run.name}/{ckpt.relative_to(run).as_posix()}"
    return ckpt.name


def publish(run_dir: Path, dest: Path = DEFAULT_PUBLISH_DIR, src: Path | None = None, eval_dir: Path | None = None,
            force: bool = False) -> list[Path]:
    """Copy the stage-5 checkpoint (fp32 weights + config.json; `src` for another one, e.g. a frozen snapshot) and the
    run's figures to dest, with the evaluation table from eval_dir (default RUN_DIR/eval); returns the files written."""
    from mavrl_deploy.learning.checkpoint import CHECKPOINT_FILES, load_checkpoint, save_checkpoint

    src = src or run_dir / "stage5_ppo" / "ckpt"
    eval_dir = eval_dir or run_dir / "eval"
    if (dest.parent / "manifest.json").is_file() and not force:
        raise FileExistsError(f"{dest.parent}/manifest.json: {dest.parent} holds an exported model whose manifest lists the "
                              f"sha256 of {dest.name}/; publishing would break it. Pass --force and re-export "
                              f"(`mavrl export --checkpoint {dest} --out ...`), or publish to another --dest")
    # Load (refuses a missing or inconsistent checkpoint before anything is overwritten) and save again, so the
    # published config.json has this version's standard fields (the depth spec record among them).
    vae, memory, actor, cfg = load_checkpoint(src)
    for key in ("depth_preprocessing", "depth_preprocessing_note", "x_t", "act_max", "policy_period_s"):
        cfg.pop(key, None)
    cfg.setdefault("training", {})["published_from"] = published_from(run_dir, src)
    save_checkpoint(dest, vae, memory, actor, cfg)
    written = [dest / name for name in CHECKPOINT_FILES]
    # A stage's curves come along only when they describe the published actor: stage 5's for its checkpoint,
    # stage 5a's for the imitation one (and for a stage-5 actor warm-started from it).
    stage5 = src.resolve() == (run_dir / "stage5_ppo" / "ckpt").resolve()
    extras = {run_dir / "stage5a_imitation" / "curves.png": "curves_stage5a_imitation.png",
              run_dir / "stage1_ppo_free" / "curves.png": "curves_stage1_ppo_free.png",
              run_dir / "stage3_vae" / "curves.png": "curves_stage3_vae.png",
              run_dir / "stage4_memory" / "curves.png": "curves_stage4_memory.png",
              run_dir / "stage4_memory" / "table2.md": "lstm_table2.md",
              eval_dir / "eval.md": "eval.md", eval_dir / "eval.json": "eval.json"}
    if stage5:
        extras[run_dir / "stage5_ppo" / "curves.png"] = "curves_stage5_ppo.png"
    for s, name in extras.items():
        if s.is_file():
            shutil.copy2(s, dest.parent / name)
            written.append(dest.parent / name)
    return written
