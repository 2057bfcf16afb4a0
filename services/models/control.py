"""The control module: a latent vector -> steer (a small MLP)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class ControlConfig:
    latent_dim: int = 64
    hidden: int = 64
    layers: int = 2
    dropout: float = 0.1


class ControlNet(nn.Module):
    def __init__(self, config: ControlConfig):
        super().__init__()
        self.config = config
        blocks: list[nn.Module] = []
        width = config.latent_dim
        for _ in range(config.layers):
            blocks += [nn.Linear(width, config.hidden), nn.ReLU(), nn.Dropout(config.dropout)]
            width = config.hidden
        blocks.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*blocks)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N,) steer."""
        return self.net(latent).squeeze(1)
