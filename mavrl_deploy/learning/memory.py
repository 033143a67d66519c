"""The memory LSTM (paper §III-B, Eq. 2): z_vae (+ x_t) -> z_t (256), with a head that reconstructs past, current, future."""

from __future__ import annotations

import torch
from torch import nn

HIDDEN_DIM = 256


class MemoryLSTM(nn.Module):
    """Single-layer LSTM over [z_vae (64), x_t (state_dim)] with hidden N_l = 256.

    recon_terms = (past t-T, current t, future t+T): which images Eq. 2 reconstructs (lambda_i in {0,1});
    recon_head maps z_t to 3 x z_dim, decoded by the frozen VAE decoder (same decoder for all three).
    state_dim = 0 means the LSTM sees z_vae only (x_t is ignored).
    """

    def __init__(self, z_dim: int = 64, state_dim: int = 7, hidden_dim: int = HIDDEN_DIM,
                 recon_terms: tuple[bool, bool, bool] = (True, True, False), horizon_steps: int = 10):
        super().__init__()
        if len(recon_terms) != 3 or not any(recon_terms):
            raise ValueError(f"MemoryLSTM: recon_terms must be 3 booleans (past, current, future), one true; got {recon_terms}")
        if horizon_steps < 1:
            raise ValueError(f"MemoryLSTM: horizon_steps must be >= 1, got {horizon_steps}")
        self.z_dim = int(z_dim)
        self.state_dim = int(state_dim)
        self.hidden_dim = int(hidden_dim)
        self.recon_terms = tuple(bool(t) for t in recon_terms)
        self.horizon_steps = int(horizon_steps)
        self.lstm = nn.LSTM(self.z_dim + self.state_dim, self.hidden_dim, num_layers=1, batch_first=True)
        self.recon_head = nn.Linear(self.hidden_dim, 3 * self.z_dim)

    def _inputs(self, z: torch.Tensor, x: torch.Tensor | None) -> torch.Tensor:
        if self.state_dim == 0:
            return z
        if x is None or x.shape[-1] != self.state_dim:
            raise ValueError(f"MemoryLSTM: expected x_t with {self.state_dim} features, got "
                             f"{None if x is None else tuple(x.shape)}")
        return torch.cat([z, x], dim=-1)

    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
        """Zero (h, c), each (1, B, hidden): the state at every episode start."""
        zeros = torch.zeros(1, batch, self.hidden_dim, device=device)
        return zeros, zeros.clone()

    def step(self, z_vae: torch.Tensor, x_t: torch.Tensor | None, h: torch.Tensor, c: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One policy tick: (B,64), (B,state_dim), (1,B,256) x2 -> (z_t (B,256), h, c)."""
        out, (h2, c2) = self.lstm(self._inputs(z_vae, x_t).unsqueeze(1), (h, c))
        return out[:, 0], h2, c2

    def forward(self, z_seq: torch.Tensor, x_seq: torch.Tensor | None = None, h0: torch.Tensor | None = None,
                c0: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """(B,L,64), (B,L,state_dim) -> ((B,L,256), (h, c)); zero initial state when h0/c0 are None."""
        inp = self._inputs(z_seq, x_seq)
        if h0 is None or c0 is None:
            h0, c0 = self.initial_state(inp.shape[0], inp.device)
        out, (h, c) = self.lstm(inp, (h0, c0))
        return out, (h, c)

    def reconstruct_latents(self, z_t: torch.Tensor) -> torch.Tensor:
        """z_t (..., 256) -> (..., 3, z_dim): the VAE latents of (I_t-T, I_t, I_t+T) for the frozen decoder."""
        return self.recon_head(z_t).view(*z_t.shape[:-1], 3, self.z_dim)
