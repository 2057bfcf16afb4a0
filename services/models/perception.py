"""The perception encoder-decoder, with no skip connections: RGB -> latent vector -> K-class
semantic logits. Wenzel et al. do not publish their layers, so this is our documented choice
(recorded in every checkpoint):

encoder: 4 x [conv 3x3 stride 2, batch norm, relu], channels c, 2c, 4c, 4c, then a linear layer
to the latent (default 64); decoder: a linear layer back to 4c x (H/16) x (W/16), 4 x [transposed
conv 4x4 stride 2, batch norm, relu] mirroring the encoder, a 1x1 conv to K logits, and a resize
to the exact input size. Everything the decoder knows comes through the latent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class PerceptionConfig:
    num_classes: int = 13
    latent_dim: int = 64
    base_channels: int = 16
    height: int = 88
    width: int = 200

    @property
    def grid(self) -> tuple[int, int]:
        return math.ceil(self.height / 16), math.ceil(self.width / 16)


def down(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.BatchNorm2d(cout), nn.ReLU()
    )


def up(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), nn.BatchNorm2d(cout), nn.ReLU()
    )


class PerceptionNet(nn.Module):
    def __init__(self, config: PerceptionConfig):
        super().__init__()
        self.config = config
        c = config.base_channels
        gh, gw = config.grid
        self.encoder = nn.Sequential(
            down(3, c), down(c, 2 * c), down(2 * c, 4 * c), down(4 * c, 4 * c)
        )
        self.to_latent = nn.Linear(4 * c * gh * gw, config.latent_dim)
        self.from_latent = nn.Linear(config.latent_dim, 4 * c * gh * gw)
        self.decoder = nn.Sequential(
            up(4 * c, 4 * c),
            up(4 * c, 2 * c),
            up(2 * c, c),
            up(c, c),
            nn.Conv2d(c, config.num_classes, 1),
        )

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) float in [0, 1] -> (N, D) latent."""
        x = self.encoder(rgb)
        x = F.adaptive_avg_pool2d(x, self.config.grid)
        return self.to_latent(x.flatten(1))

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N, K, H, W) logits."""
        gh, gw = self.config.grid
        x = self.from_latent(latent).view(len(latent), -1, gh, gw)
        x = self.decoder(x)
        return F.interpolate(
            x, size=(self.config.height, self.config.width), mode="bilinear", align_corners=False
        )

    def forward(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        latent = self.encode(rgb)
        return latent, self.decode(latent)
