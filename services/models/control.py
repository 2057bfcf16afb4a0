"""The control module: a latent vector -> steer (a small MLP, with a head per command when the
model is conditioned on the CoRL2017 command, as CIL's branches are)."""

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
    commands: int = 0  # a head (the last hidden layer and the output) per command (0: one head)


class ControlNet(nn.Module):
    def __init__(self, config: ControlConfig):
        super().__init__()
        if config.layers < 1:
            raise ValueError(f"a control net needs at least one hidden layer, not {config.layers}")
        self.config = config
        trunk: list[nn.Module] = []
        width = config.latent_dim
        for _ in range(config.layers - 1):
            trunk += [nn.Linear(width, config.hidden), nn.ReLU(), nn.Dropout(config.dropout)]
            width = config.hidden
        self.trunk = nn.Sequential(*trunk)
        self.heads = nn.ModuleList(
            nn.Sequential(
                nn.Linear(width, config.hidden),
                nn.ReLU(),
                nn.Dropout(config.dropout),
                nn.Linear(config.hidden, 1),
            )
            for _ in range(max(1, config.commands))
        )

    def forward(self, latent: torch.Tensor, branch: torch.Tensor | None = None) -> torch.Tensor:
        """(N, D) -> (N,) steer; `branch` (N,) int64 is each row's command (0..commands-1)."""
        x = self.trunk(latent)
        if not self.config.commands:
            return self.heads[0](x).squeeze(1)
        if branch is None:
            raise ValueError("this model is conditioned on the command: give each row's command")
        steer = torch.empty(len(x), dtype=x.dtype, device=x.device)
        for command, head in enumerate(self.heads):
            rows = branch == command
            if rows.any():
                steer[rows] = head(x[rows]).squeeze(1)
        return steer
