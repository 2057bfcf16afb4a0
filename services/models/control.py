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
    # one output branch per CoRL2017 command, the command choosing (0: one output, no command)
    commands: int = 0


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
        if self.config.commands:
            if branch is None:
                raise ValueError("this model is conditioned on the command: give each row's")
            latent = torch.cat([latent, F.one_hot(branch, self.config.commands).float()], 1)
        return self.net(latent).squeeze(1)


def select_branch(outputs: torch.Tensor, branch: torch.Tensor | None) -> torch.Tensor:
    """(N, B) outputs -> (N,): the branch of each row (B = 1 needs no branch)."""
    if outputs.shape[1] == 1:
        return outputs.squeeze(1)
    if branch is None:
        raise ValueError("this model is conditioned on the command: give each row's branch")
    return outputs.gather(1, branch[:, None]).squeeze(1)
