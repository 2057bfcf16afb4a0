"""The control module: a latent vector -> steer (a small MLP)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class ControlConfig:
    latent_dim: int = 64
    hidden: int = 64
    layers: int = 2
    dropout: float = 0.1
    commands: int = 0  # the CoRL2017 command one-hot beside the latent (0: no command)


class ControlNet(nn.Module):
    def __init__(self, config: ControlConfig):
        super().__init__()
        self.config = config
        blocks: list[nn.Module] = []
        width = config.latent_dim + config.commands
        for _ in range(config.layers):
            blocks += [nn.Linear(width, config.hidden), nn.ReLU(), nn.Dropout(config.dropout)]
            width = config.hidden
        blocks.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*blocks)

    def forward(self, latent: torch.Tensor, branch: torch.Tensor | None = None) -> torch.Tensor:
        """(N, D) -> (N,) steer; `branch` (N,) int64 is each row's command (0..commands-1)."""
        return self.net(with_command(latent, branch, self.config.commands)).squeeze(1)


def with_command(x: torch.Tensor, branch: torch.Tensor | None, commands: int) -> torch.Tensor:
    """(N, F) features and each row's command one-hot beside them (commands = 0: as they are)."""
    if not commands:
        return x
    if branch is None:
        raise ValueError("this model is conditioned on the command: give each row's command")
    return torch.cat([x, F.one_hot(branch, commands).to(x.dtype)], 1)
