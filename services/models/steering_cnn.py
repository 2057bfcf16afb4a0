"""The end-to-end steering CNN of the paper's Fig. 2.

Layers are numbered as in the figure, so layer 7 (the third convolution, Grad-CAM's target) is
`model.layer(7)`: conv F1 (1), relu (2), pool (3), conv F2 (4), relu (5), pool (6), conv F3 (7),
relu (8), pool (9), fully connected F4 (10), relu (11), fully connected 1 (12). Convolutions have
kernel 5, stride 1 and no padding; pools kernel 2, stride 2. Conditioned on the CoRL2017 command
(`commands=4`), layers 10 to 12 are a head per command, CIL's branches: layer 10 holds F4 units
for each command and layer 12 one output for each, and a frame runs through its command's head.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from services.models.one_hot_conv import one_hot_conv2d
from services.models.relu_max_pool import relu_max_pool2d

RELU_BEFORE_POOL = (2, 5, 8)  # each ReLU followed by a 2x2 max-pooling


@dataclass(frozen=True)
class SteeringCNNConfig:
    in_channels: int
    f1: int
    f2: int
    f3: int
    f4: int
    height: int = 88
    width: int = 200
    commands: int = 0  # a head (layers 10 to 12) per CoRL2017 command (0: Fig. 2's one head)

    @classmethod
    def rgb(cls, height: int = 88, width: int = 200, commands: int = 0) -> SteeringCNNConfig:
        return cls(3, 3, 3, 13, 4, height, width, commands)

    @classmethod
    def semantic(
        cls, num_classes: int = 13, height: int = 88, width: int = 200, commands: int = 0
    ) -> SteeringCNNConfig:
        return cls(num_classes, 5, 4, 14, 5, height, width, commands)

    def feature_shape(self) -> tuple[int, int, int]:
        """(channels, H, W) after layer 9."""
        h, w = self.height, self.width
        for _ in range(3):
            h, w = (h - 4) // 2, (w - 4) // 2
        if h < 1 or w < 1:
            raise ValueError(f"input {self.width}x{self.height} is too small for Fig. 2's net")
        return self.f3, h, w


class SteeringCNN(nn.Module):
    def __init__(self, config: SteeringCNNConfig):
        super().__init__()
        self.config = config
        self.heads = max(1, config.commands)
        c, h, w = config.feature_shape()
        self.layers = nn.ModuleDict({
            "1": nn.Conv2d(config.in_channels, config.f1, 5), "2": nn.ReLU(), "3": nn.MaxPool2d(2),
            "4": nn.Conv2d(config.f1, config.f2, 5), "5": nn.ReLU(), "6": nn.MaxPool2d(2),
            "7": nn.Conv2d(config.f2, config.f3, 5), "8": nn.ReLU(), "9": nn.MaxPool2d(2),
            "10": nn.Linear(c * h * w, config.f4 * self.heads), "11": nn.ReLU(),
            "12": nn.Linear(config.f4, self.heads),
        })  # fmt: skip

    def layer(self, number: int) -> nn.Module:
        return self.layers[str(number)]

    def _head_output(self, x: torch.Tensor, branch: torch.Tensor | None) -> torch.Tensor:
        """Layer 12 of each row's own head: (N, F4 x heads) layer-11 outputs -> (N, 1)."""
        if branch is None:
            raise ValueError("this model is conditioned on the command: give each row's command")
        rows = torch.arange(len(x), device=x.device)
        units = x.view(len(x), self.heads, self.config.f4)[rows, branch]
        fc = self.layers["12"]
        return ((units * fc.weight[branch]).sum(1) + fc.bias[branch])[:, None]

    def forward(self, x: torch.Tensor, branch: torch.Tensor | None = None) -> torch.Tensor:
        """(N, C, H, W) float, or for a semantic model (N, H, W) integer label ids -> (N,)
        steer; `branch` (N,) int64 is each row's command."""
        return self.run(x, branch=branch).squeeze(1)

    def run(
        self,
        x: torch.Tensor,
        first: int = 1,
        last: int = 12,
        branch: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Layers `first` to `last` on `x` (the output of layer `first - 1`)."""
        number = first
        while number <= last:
            if number == 10:
                x = x.flatten(1)
            if number == 12 and self.config.commands:
                x = self._head_output(x, branch)
            elif number == 1 and not x.is_floating_point():
                conv = self.layers["1"]
                x = one_hot_conv2d(x, conv.weight, conv.bias)  # label ids: no one-hot map
            elif number in RELU_BEFORE_POOL and number < last and x.dtype == torch.float32:
                x = relu_max_pool2d(x)  # this ReLU and the pooling after it, in one pass
                number += 1
            else:
                x = self.layers[str(number)](x)
            number += 1
        return x
