"""The depth-image VAE (paper §III-A, Eq. 1): 6 strided convs to a 64-d Gaussian latent, a mirrored sigmoid decoder."""

from __future__ import annotations

import torch
from torch import nn

IMAGE_SIZE_PX = 256
LATENT_DIM = 64
# Encoder channels as in the paper / the world-models VAE the reference builds on.
ENCODER_CHANNELS = (8, 16, 32, 64, 128, 256)


class VAE(nn.Module):
    """Convolutional VAE on (B, 1, 256, 256) depth images in [0, 1] (mavrl_deploy.depth uint8 / 255).

    Encoder: 6 conv k4 s2, no padding, ReLU: 256 -> 127 -> 62 -> 30 -> 14 -> 6 -> 2, so 2x2x256 = 1024
    features -> fc mu, fc logvar (latent_dim). Decoder mirrors it: fc -> 2x2x256 -> 6 transposed convs
    (k4 s2, ReLU; output_padding 1 on the fifth so the sizes retrace 2 -> 6 -> 14 -> 30 -> 62 -> 127 ->
    256) -> sigmoid.
    """

    def __init__(self, latent_dim: int = LATENT_DIM):
        super().__init__()
        self.latent_dim = int(latent_dim)
        layers: list[nn.Module] = []
        c_in = 1
        for c_out in ENCODER_CHANNELS:
            layers += [nn.Conv2d(c_in, c_out, kernel_size=4, stride=2), nn.ReLU(inplace=True)]
            c_in = c_out
        self.encoder = nn.Sequential(*layers)
        n_flat = ENCODER_CHANNELS[-1] * 2 * 2
        self.fc_mu = nn.Linear(n_flat, self.latent_dim)
        self.fc_logvar = nn.Linear(n_flat, self.latent_dim)
        self.fc_decode = nn.Linear(self.latent_dim, n_flat)
        dec: list[nn.Module] = []
        chans = list(reversed(ENCODER_CHANNELS)) + [1]  # 256,128,64,32,16,8,1
        for i in range(6):
            out_pad = 1 if i == 4 else 0  # 62 -> 127 needs one extra row/col (the encoder floored 127 -> 62)
            dec.append(nn.ConvTranspose2d(chans[i], chans[i + 1], kernel_size=4, stride=2, output_padding=out_pad))
            if i < 5:
                dec.append(nn.ReLU(inplace=True))
        self.decoder = nn.Sequential(*dec)

    def encode(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,1,256,256) in [0,1] -> (mu, logvar), each (B, latent_dim)."""
        if img.dim() != 4 or tuple(img.shape[1:]) != (1, IMAGE_SIZE_PX, IMAGE_SIZE_PX):
            raise ValueError(f"VAE.encode: expected (B, 1, 256, 256) float in [0, 1], got {tuple(img.shape)}")
        h = self.encoder(img).flatten(1)
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, latent_dim) -> (B,1,256,256) in [0,1]."""
        h = self.fc_decode(z).view(-1, ENCODER_CHANNELS[-1], 2, 2)
        return torch.sigmoid(self.decoder(h))

    @staticmethod
    def reparameterize(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
        """z = mu + sigma * eps (the sampling step of the paper's Eq. 1 VAE)."""
        return mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu, logvar = self.encode(img)
        z = self.reparameterize(mu, logvar) if self.training else mu
        return self.decode(z), mu, logvar


def vae_loss(recon: torch.Tensor, img: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             beta: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Paper Eq. 1 per image, averaged over the batch: (total, recon, kl).

    The reconstruction term is the squared error summed over the 65,536 pixels (a unit-variance
    Gaussian likelihood, as the world-models VAE the reference uses); with the pixel *mean* and beta = 1
    the KL term would dominate and collapse the latent. KL = -1/2 sum(1 + logvar - mu^2 - exp(logvar)).
    """
    rec = (recon - img).pow(2).flatten(1).sum(1).mean()
    kl = (-0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
    return rec + beta * kl, rec, kl
