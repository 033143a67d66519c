"""Flight sequences packed into arrays for batching, and the encoder run over them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mavrl_deploy.learning.finetune.logs import FlightSequence
from mavrl_deploy.learning.train_memory import valid_targets
from mavrl_deploy.learning.vae import VAE


@dataclass
class Packed:
    """Flights concatenated: images (N,256,256) u8, x (N,state) f32, starts (N,) bool, offsets (n+1,)."""

    images: np.ndarray
    x: np.ndarray
    starts: np.ndarray
    offsets: np.ndarray

    @property
    def n_flights(self) -> int:
        return len(self.offsets) - 1

    def flight(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))


def pack(seqs: list[FlightSequence]) -> Packed:
    offsets = np.concatenate([[0], np.cumsum([s.n_steps for s in seqs])]).astype(np.int64)
    starts = np.concatenate([s.starts for s in seqs])
    starts[offsets[:-1]] = True
    return Packed(np.concatenate([s.images for s in seqs]), np.concatenate([s.x_t for s in seqs]).astype(np.float32),
                  starts, offsets)


def target_mask(p: Packed, terms: tuple[bool, bool, bool], horizon: int) -> np.ndarray:
    """(N,) bool: tick t can be an Eq. 2 target (t-T and/or t+T, where enabled, in t's sequence of t's flight)."""
    out = np.zeros(len(p.starts), dtype=bool)
    for i in range(p.n_flights):
        sl = p.flight(i)
        out[sl] = valid_targets(p.starts[sl][None], terms, horizon)[0]
    return out


def image_batch(images: np.ndarray, idx: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images[idx]).unsqueeze(1).float().div_(255.0)


def encode_images(vae: VAE, images: np.ndarray, batch: int = 64) -> np.ndarray:
    """mu (N, z) float32 of uint8 images (N, 256, 256), fp32."""
    vae.eval()
    out = np.empty((len(images), vae.latent_dim), dtype=np.float32)
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            out[s:s + batch] = vae.encode(image_batch(images, np.arange(s, min(s + batch, len(images)))))[0].numpy()
    return out


def padded_batch(p: Packed, lat: np.ndarray, flights: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, Lmax, z), (B, Lmax, state), (B, Lmax) starts for whole flights; padding steps are their own sequences."""
    lengths = [int(p.offsets[i + 1] - p.offsets[i]) for i in flights]
    lmax = max(lengths)
    b = len(flights)
    z = np.zeros((b, lmax, lat.shape[1]), np.float32)
    x = np.zeros((b, lmax, p.x.shape[1]), np.float32)
    st = np.ones((b, lmax), bool)
    for r, (i, n) in enumerate(zip(flights, lengths, strict=True)):
        sl = p.flight(int(i))
        z[r, :n], x[r, :n], st[r, :n] = lat[sl], p.x[sl], p.starts[sl]
    return torch.from_numpy(z), torch.from_numpy(x), torch.from_numpy(st)
