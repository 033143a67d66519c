"""Paper Table II's numbers, shared by training (stage 4) and fine-tuning: for each reconstruction term the LSTM
was trained on (past, current, future), the decoder's image from the reconstructed latent against the real image
T steps away, as the Eq. 2 loss and the per-image mean absolute error in grey levels (0-255)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from mavrl_deploy.learning.vae import VAE

TERM_NAMES = ("past", "current", "future")
BATCH = 64


def reconstruction_errors(vae: VAE, rec_lat: torch.Tensor, recon_terms: tuple[bool, bool, bool], horizon_steps: int,
                          target_images: Callable[[int, int, int], torch.Tensor],
                          keep_examples: int = 0) -> tuple[float, dict[str, list[float]], dict[str, np.ndarray]]:
    """(Eq. 2 loss averaged over targets, per-term list of per-image mean |error| in grey levels, per-term first
    `keep_examples` decoded images as uint8). `rec_lat` (N, 3, latent) are the memory's reconstructed latents of N
    targets; `target_images(shift, start, stop)` the real images `shift` steps from targets start..stop-1."""
    n = len(rec_lat)
    errs: dict[str, list[float]] = {}
    examples: dict[str, np.ndarray] = {}
    loss = 0.0
    with torch.inference_mode():
        for i, (name, on) in enumerate(zip(TERM_NAMES, recon_terms, strict=True)):
            if not on:
                continue
            shift = (i - 1) * horizon_steps
            errs[name] = []
            for s in range(0, n, BATCH):
                tgt = target_images(shift, s, min(s + BATCH, n))
                pred = vae.decode(rec_lat[s:s + BATCH, i])
                loss += float(F.mse_loss(pred, tgt, reduction="sum")) / (tgt[0].numel() * n)
                errs[name] += ((pred - tgt).abs().flatten(1).mean(1) * 255.0).tolist()
                if s == 0 and keep_examples:
                    examples[name] = (pred[:keep_examples, 0].numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
    return loss, errs, examples
