"""Stage 3: train the VAE on the collected depth images (paper Eq. 1, beta 1, Adam, horizontal flips, early stopping).

The last `val_fraction` of the collected files is held out. Every `eval_every_batches` the held-out loss is
measured, the resumable state (model + Adam + counters + RNG) written to train_state.pt, and the best
weights so far to vae.pt (fp32 state_dict); training stops after `patience` validations without improvement,
at max_batches, or at max_minutes (wall clock summed over resumes).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mavrl_deploy.learning.collect import load_sequences, sequence_files
from mavrl_deploy.learning.resumable import budget_stop, load_train_state, save_train_state, save_weights, state_path
from mavrl_deploy.learning.runio import LOG, append_csv, mark_done, plot_curves
from mavrl_deploy.learning.stages import VAE_DIR
from mavrl_deploy.learning.train_config import TrainConfig
from mavrl_deploy.learning.vae import VAE, vae_loss


def split_files(files: list[Path], val_fraction: float) -> tuple[list[Path], list[Path]]:
    """(train, held-out): the last ceil(val_fraction x n) files, at least one, are held out."""
    if len(files) < 2:
        raise ValueError(f"need at least 2 collected files for a held-out split, found {len(files)}")
    n_val = min(len(files) - 1, max(1, int(np.ceil(val_fraction * len(files)))))
    return files[:-n_val], files[-n_val:]


def _batch(images: np.ndarray, idx: np.ndarray, flip: np.ndarray | None) -> torch.Tensor:
    x = torch.from_numpy(images[idx]).unsqueeze(1).float().div_(255.0)
    if flip is not None and flip.any():
        f = torch.from_numpy(flip)
        x[f] = torch.flip(x[f], dims=[3])  # horizontal flip: a mirrored forest is as plausible as the original
    return x


def evaluate_vae(vae: VAE, images: np.ndarray, batch: int = 64) -> dict[str, float]:
    """Mean Eq. 1 loss (recon, KL) over images, using mu (no sampling), and the mean absolute error in grey levels."""
    vae.eval()
    tot = rec = kl = mae = 0.0
    n = 0
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            x = _batch(images, np.arange(s, min(s + batch, len(images))), None)
            mu, logvar = vae.encode(x)
            recon = vae.decode(mu)
            t, r, k = vae_loss(recon, x, mu, logvar)
            b = len(x)
            tot += float(t) * b
            rec += float(r) * b
            kl += float(k) * b
            mae += float((recon - x).abs().mean()) * 255.0 * b
            n += b
    return {"loss": tot / n, "recon": rec / n, "kl": kl / n, "mae_grey": mae / n}


def run_train_vae(run_dir: Path, cfg: TrainConfig, resume: bool = False) -> dict[str, Any]:
    vc = cfg.vae
    out = run_dir / VAE_DIR
    if state_path(out).exists() and not resume:
        raise FileExistsError(f"{state_path(out)}: a VAE run exists; pass --resume to continue or use another --run-dir")
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.torch_threads)
    train_files, val_files = split_files(sequence_files(run_dir), vc.val_fraction)
    train = load_sequences(train_files)["images"].reshape(-1, 256, 256)
    val_all = load_sequences(val_files)["images"].reshape(-1, 256, 256)
    # A fixed, evenly spaced held-out subset bounds the validation cost (consecutive frames are near-duplicates).
    val = val_all[np.linspace(0, len(val_all) - 1, min(len(val_all), 1000)).astype(np.int64)]
    LOG.info("vae: %d training images (%d files), %d held-out (%d files)", len(train), len(train_files), len(val), len(val_files))
    torch.manual_seed(cfg.seed + 3)
    vae = VAE()
    if vc.autocast_bf16:
        vae = vae.to(memory_format=torch.channels_last)  # with bf16: 1.6x less CPU per image than fp32 NCHW here
    opt = torch.optim.Adam(vae.parameters(), lr=vc.learning_rate)
    st: dict[str, Any] = {"batches": 0, "best_val": float("inf"), "bad": 0, "elapsed_s": 0.0}
    rng = np.random.default_rng([cfg.seed, 3])
    if (saved_st := load_train_state(out, vae, opt, rng)) is not None:
        st = saved_st
        LOG.info("vae: resumed at batch %d (best held-out loss %.1f)", st["batches"], st["best_val"])
    t_start = time.monotonic()
    elapsed0 = st["elapsed_s"]
    run_loss: list[float] = []
    while not (stop_reason := budget_stop(st, vc.max_batches, vc.max_minutes, vc.patience,
                                         elapsed0 + time.monotonic() - t_start)):
        vae.train()
        idx = rng.integers(0, len(train), vc.batch_size)
        x = _batch(train, idx, rng.uniform(size=vc.batch_size) < vc.flip_prob)
        if vc.autocast_bf16:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=vc.autocast_bf16):
            recon, mu, logvar = vae(x)
        loss, _, _ = vae_loss(recon.float(), x, mu.float(), logvar.float(), vc.beta)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        run_loss.append(float(loss.detach()))
        st["batches"] += 1
        if st["batches"] % vc.eval_every_batches == 0:
            ev = evaluate_vae(vae, val)
            improved = ev["loss"] < st["best_val"]
            if improved:
                st["best_val"] = ev["loss"]
                st["bad"] = 0
                save_weights(vae, out / "vae.pt")
            else:
                st["bad"] += 1
            st["elapsed_s"] = elapsed0 + time.monotonic() - t_start
            save_train_state(out, vae, opt, st, rng)
            row = {"batches": st["batches"], "images_seen": st["batches"] * vc.batch_size, "train_loss": float(np.mean(run_loss)),
                   "val_loss": ev["loss"], "val_recon": ev["recon"], "val_kl": ev["kl"], "val_mae_grey": ev["mae_grey"],
                   "elapsed_s": st["elapsed_s"]}
            append_csv(out / "progress.csv", row)
            plot_curves(out / "progress.csv", out / "curves.png", "batches",
                        ["train_loss", "val_loss", "val_recon", "val_kl", "val_mae_grey"], "stage 3: VAE (paper Eq. 1)")
            LOG.info("vae: batch %d train %.1f held-out %.1f (recon %.1f, KL %.1f, |err| %.1f grey)%s, %.0f images/s",
                     st["batches"], row["train_loss"], ev["loss"], ev["recon"], ev["kl"], ev["mae_grey"],
                     " *" if improved else "", st["batches"] * vc.batch_size / max(st["elapsed_s"], 1e-9))
            run_loss = []
    if not (out / "vae.pt").is_file():
        # Stopped before the first validation (a tiny budget): evaluate and keep what there is.
        ev = evaluate_vae(vae, val)
        st["best_val"] = ev["loss"]
        save_weights(vae, out / "vae.pt")
    LOG.info("vae: done (%s) after %d batches, best held-out loss %.1f", stop_reason, st["batches"], st["best_val"])
    summary = {"batches": st["batches"], "best_val_loss": st["best_val"], "stop": stop_reason}
    mark_done(out, summary)
    return summary
