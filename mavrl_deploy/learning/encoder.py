"""The frozen VAE encoder (mu) + memory LSTM run batched over B envs, owning each env's LSTM state (training and eval)."""

from __future__ import annotations

import numpy as np
import torch

from mavrl_deploy.learning.memory import MemoryLSTM
from mavrl_deploy.learning.vae import IMAGE_SIZE_PX, VAE


class FrozenEncoder:
    """depth uint8 (B,256,256) + x_t (B,7) -> z_t (B,256) float32, with per-env (h, c) kept between calls.

    Runs under torch.inference_mode with channels_last convolutions; precision="bf16" runs the convolutions
    under bf16 autocast (oneDNN uses AMX / AVX512-BF16 where the CPU has them); the LSTM always runs in fp32.
    bench/train_throughput.py on this machine: 0.77-0.83 CPU ms per frame with the LSTM (bf16 after an fp32 first
    conv, channels_last) against 1.35-1.47 (fp32, NCHW). bf16 moves mu by ~5e-3 relative, far below PPO's
    exploration noise; evaluation and export use fp32. The encoder uses mu, not a sample, as at deployment.
    """

    def __init__(self, vae: VAE, memory: MemoryLSTM, n_envs: int, channels_last: bool = True, precision: str = "fp32"):
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"FrozenEncoder: precision {precision!r}; expected 'fp32' or 'bf16'")
        self.precision = precision
        self.vae = vae.float().eval()
        self.memory = memory.float().eval()
        for p in list(self.vae.parameters()) + list(self.memory.parameters()):
            p.requires_grad_(False)
        self.channels_last = bool(channels_last)
        if self.channels_last:
            self.vae.to(memory_format=torch.channels_last)
        self.n = int(n_envs)
        self.h, self.c = self.memory.initial_state(self.n)

    def reset(self, idx: np.ndarray | list[int] | None = None) -> None:
        """Zero the LSTM state of envs idx (all when None): the state at an episode start."""
        with torch.inference_mode():  # h, c are inference tensors once a step has run
            if idx is None:
                self.h, self.c = self.memory.initial_state(self.n)
                return
            ids = torch.as_tensor(np.asarray(idx, dtype=np.int64))
            self.h[:, ids] = 0.0
            self.c[:, ids] = 0.0

    def encode_images(self, images_u8: np.ndarray) -> torch.Tensor:
        """(B,256,256) uint8 -> mu (B, 64)."""
        with torch.inference_mode():
            img = torch.from_numpy(np.ascontiguousarray(images_u8)).unsqueeze(1).float().div_(255.0)
            if self.channels_last:
                img = img.contiguous(memory_format=torch.channels_last)
            if self.precision == "bf16":
                if img.dim() != 4 or tuple(img.shape[1:]) != (1, IMAGE_SIZE_PX, IMAGE_SIZE_PX):
                    raise ValueError(f"FrozenEncoder: images {tuple(images_u8.shape)}; expected (B, 256, 256) uint8")
                # The first conv (one input channel) stays fp32: oneDNN's bf16 kernel is slower there (whole encoder
                # 0.66 against 0.73-0.76 ms per frame on this machine, interleaved; the same ~5e-3 relative error).
                h = self.vae.encoder[:2](img)
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    mu = self.vae.fc_mu(self.vae.encoder[2:](h).flatten(1))
                return mu.float()
            mu, _ = self.vae.encode(img)
            return mu

    def __call__(self, images_u8: np.ndarray, x_t: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """z_t for envs idx (all when None), advancing their LSTM state by one step."""
        with torch.inference_mode():
            mu = self.encode_images(images_u8)
            x = torch.from_numpy(np.ascontiguousarray(x_t, dtype=np.float32))
            if idx is None:
                z, self.h, self.c = self.memory.step(mu, x, self.h, self.c)
            else:
                ids = torch.as_tensor(np.asarray(idx, dtype=np.int64))
                z, h, c = self.memory.step(mu, x, self.h[:, ids], self.c[:, ids])
                self.h[:, ids] = h
                self.c[:, ids] = c
            return z.numpy().astype(np.float32, copy=True)
