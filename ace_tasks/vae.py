"""Mapping Module (MM): the VAE that maps observations to the latent space Z (paper Sec. IV,
trained "as in [bestlsr]"; reference section 2). How it is trained is in
``ace_tasks/vae_training.py``; this module holds the network, encoding and decoding, and files.

The network is a plain convolutional VAE sized for the image: stride-2 4x4 convolutions
halve the image until it is 4x4 (V2's TinyResNet is hard-wired for 256 px; this is a
documented deviation, see docs/mapping-module.md). Downstream steps use encoder means in
eval mode (:func:`encode_images`). In training mode the latent is sampled with noise from a
generator the caller passes; under bf16 autocast the latent heads stay float32.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ace_tasks.compute import SeededDropout, full_precision, save_bytes
from configs.schema import VAEConfig


def device() -> torch.device:
    """The GPU when one is present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class VAE(nn.Module):
    """Convolutional VAE for square RGB images of a power-of-two size >= 16."""

    def __init__(self, image_size: int, latent_dim: int, base_channels: int, fc_dim: int, dropout: float = 0.0):
        super().__init__()
        stages = int(math.log2(image_size)) - 2
        if image_size < 16 or 2 ** (stages + 2) != image_size:
            raise ValueError(f"the VAE needs a power-of-two image size >= 16, got {image_size}")
        self.image_size = image_size
        chans = [base_channels * 2 ** (i // 2) for i in range(stages)]
        enc, cin = [], 3
        for c in chans:
            enc += [nn.Conv2d(cin, c, 4, 2, 1), nn.BatchNorm2d(c), nn.ReLU()]
            cin = c
        self.encoder = nn.Sequential(*enc, nn.Flatten(), nn.Linear(cin * 16, fc_dim), nn.ReLU(), SeededDropout(dropout))
        self.mu = nn.Linear(fc_dim, latent_dim)
        self.logvar = nn.Linear(fc_dim, latent_dim)
        self.dec_fc = nn.Sequential(
            nn.Linear(latent_dim, fc_dim), nn.ReLU(), SeededDropout(dropout), nn.Linear(fc_dim, cin * 16), nn.ReLU()
        )
        dec = []
        for c_out in [*reversed(chans[:-1]), None]:
            if c_out is None:
                dec += [nn.ConvTranspose2d(cin, 3, 4, 2, 1), nn.Sigmoid()]
            else:
                dec += [nn.ConvTranspose2d(cin, c_out, 4, 2, 1), nn.BatchNorm2d(c_out), nn.ReLU()]
                cin = c_out
        self.decoder = nn.Sequential(*dec)
        self._top = chans[-1]

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(x)  # (B, 3, H, W) -> (B, fc_dim)
        with full_precision(x.device):  # the latent heads stay fp32 under bf16 autocast
            h = h.float()
            return self.mu(h), self.logvar(h)  # (B, latent_dim) each

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        h = self.dec_fc(z).view(-1, self._top, 4, 4)  # (B, latent_dim) -> (B, C, 4, 4)
        return self.decoder(h)  # -> (B, 3, H, W) in [0, 1]

    def forward(self, x: torch.Tensor, gen: torch.Generator | None = None):
        """Reconstruction, mean, log-variance and latent; in training mode the latent is sampled
        with noise drawn from ``gen`` (a CPU generator: the same draws on every device)."""
        mu, logvar = self.encode(x)
        if not self.training:
            return self.decode(mu), mu, logvar, mu
        if gen is None:
            raise ValueError("a VAE in training mode samples its latent: pass a generator")
        noise = torch.randn(mu.shape, generator=gen, dtype=mu.dtype).to(mu.device)
        z = mu + noise * torch.exp(0.5 * logvar)
        return self.decode(z), mu, logvar, z


def build_vae(image_size: int, cfg: VAEConfig) -> VAE:
    return VAE(image_size, cfg.latent_dim, cfg.base_channels, cfg.fc_dim, cfg.dropout)


# --- inference -----------------------------------------------------------------------


@torch.no_grad()
def encode_images(model: VAE, images: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """Encoder means of uint8 images (N, H, W, 3), in eval mode, in batches -> (N, latent) float32."""
    model.eval()
    dev = next(model.parameters()).device
    out = []
    for i in range(0, len(images), batch_size):
        x = torch.from_numpy(np.ascontiguousarray(images[i : i + batch_size])).to(dev)
        x = x.permute(0, 3, 1, 2).float().div_(255.0)  # (B, H, W, 3) uint8 -> (B, 3, H, W)
        out.append(model.encode(x)[0].cpu())
    return torch.cat(out).numpy().astype(np.float32) if out else np.zeros((0, model.mu.out_features), np.float32)


@torch.no_grad()
def decode_latents(model: VAE, z: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """Decoded images (N, H, W, 3) uint8 of latent points (N, latent)."""
    model.eval()
    dev = next(model.parameters()).device
    out = []
    for i in range(0, len(z), batch_size):
        x = model.decode(torch.from_numpy(np.asarray(z[i : i + batch_size], np.float32)).to(dev))
        out.append((x.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu())
    if not out:
        return np.zeros((0, model.image_size, model.image_size, 3), np.uint8)
    return torch.cat(out).numpy()


def save_vae(model: VAE, path: Path, image_size: int, cfg: VAEConfig) -> None:
    """Write the weights; equal weights give equal bytes (:func:`ace_tasks.compute.save_bytes`)."""
    Path(path).write_bytes(save_bytes({"image_size": image_size, "config": cfg.model_dump(mode="json"),
                                       "state_dict": {k: v.cpu().contiguous() for k, v in model.state_dict().items()}}))


def load_vae(path: Path) -> VAE:
    state = torch.load(path, map_location="cpu", weights_only=False)
    model = build_vae(state["image_size"], VAEConfig.model_validate(state["config"]))
    model.load_state_dict(state["state_dict"])
    model.to(device())
    return model.eval()
