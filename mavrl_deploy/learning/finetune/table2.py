"""Table II on held-out flights: the past/current/future reconstruction errors, and the VAE's held-out loss."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from mavrl_deploy.learning.finetune.config import FinetuneError
from mavrl_deploy.learning.finetune.packing import Packed, encode_images, image_batch, padded_batch, target_mask
from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.recon_errors import reconstruction_errors
from mavrl_deploy.learning.train_memory import run_lstm
from mavrl_deploy.learning.vae import VAE, vae_loss


def eval_targets(p: Packed, terms: tuple[bool, bool, bool], horizon: int, max_targets: int) -> np.ndarray:
    """Evenly spaced global indices of valid targets over all flights of p (deterministic)."""
    valid = np.flatnonzero(target_mask(p, terms, horizon))
    if len(valid) == 0:
        raise FinetuneError(f"the held-out flights have no tick with its t-{horizon} image in the same sequence; "
                            "they are too short for the model's horizon T")
    if len(valid) > max_targets:
        valid = valid[np.linspace(0, len(valid) - 1, max_targets).round().astype(np.int64)]
    return valid


def memory_latents(memory: MemoryLSTM, p: Packed, lat: np.ndarray) -> np.ndarray:
    """z_t (N, hidden) for every tick, each flight from a zero state with its resets (run_lstm of stage 4)."""
    memory.eval()
    out = np.empty((len(lat), memory.hidden_dim), np.float32)
    with torch.inference_mode():
        for i in range(p.n_flights):
            sl = p.flight(i)
            z, x, st = padded_batch(p, lat, np.array([i]))
            out[sl] = run_lstm(memory, z, x, st)[0].numpy()
    return out


def table2(vae: VAE, memory: MemoryLSTM, p: Packed, targets: np.ndarray, lat: np.ndarray | None = None,
           keep_examples: int = 0) -> dict[str, Any]:
    """Held-out Eq. 2 loss and, per trained term, per-image mean |error| in grey levels (mean, std): paper Table II."""
    vae.eval()
    if lat is None:
        lat = encode_images(vae, p.images)
    z = memory_latents(memory, p, lat)
    with torch.inference_mode():
        rec_lat = memory.reconstruct_latents(torch.from_numpy(z[targets]))
    loss, errs, examples = reconstruction_errors(
        vae, rec_lat, memory.recon_terms, memory.horizon_steps,
        lambda shift, s, e: image_batch(p.images, targets[s:e] + shift), keep_examples)
    table = {n: (float(np.mean(v)), float(np.std(v))) for n, v in errs.items()}
    return {"loss": loss, "table": table, "n_targets": int(len(targets)), "examples": examples}


def vae_heldout_loss(vae: VAE, images: np.ndarray, batch: int = 64) -> dict[str, float]:
    """Mean Eq. 1 loss (with mu, no sampling) and mean |error| in grey levels of the VAE's own reconstruction."""
    vae.eval()
    tot = mae = 0.0
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            x = image_batch(images, np.arange(s, min(s + batch, len(images))))
            mu, logvar = vae.encode(x)
            recon = vae.decode(mu)
            tot += float(vae_loss(recon, x, mu, logvar)[0]) * len(x)
            mae += float((recon - x).abs().mean()) * 255.0 * len(x)
    return {"loss": tot / len(images), "mae_grey": mae / len(images)}
