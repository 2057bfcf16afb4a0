"""Grad-CAM on the RGB steering CNN at layer 7 (the third convolution), upsampled to the input,
for two targets: the signed steering output and its magnitude. Per label: the mean heat on that
label's pixels of the ground-truth map, and its share of all heat."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.core.labels import CARLA_LABELS, LabelSet

Target = Literal["signed", "magnitude"]


def gradcam(
    model: nn.Module,
    layer: nn.Module,
    inputs: torch.Tensor,
    target: Target = "signed",
    relu: bool = True,
) -> torch.Tensor:
    """(N, C, H, W) -> (N, H, W) heat maps: relu(sum_k mean(dY/dA_k) A_k), bilinear upsampled."""
    model.eval()
    store: dict[str, torch.Tensor] = {}

    def keep(module, args, output):
        output.retain_grad()
        store["activation"] = output

    handle = layer.register_forward_hook(keep)
    try:
        inputs = inputs.detach().requires_grad_(False)
        out = model(inputs)
        score = out.abs() if target == "magnitude" else out
        activation = store["activation"]
        grads = torch.autograd.grad(score.sum(), activation)[0]
    finally:
        handle.remove()
    weights = grads.mean(dim=(2, 3), keepdim=True)
    cam = (weights * activation).sum(1, keepdim=True)
    if relu:
        cam = F.relu(cam)
    cam = F.interpolate(cam, size=inputs.shape[2:], mode="bilinear", align_corners=False)
    return cam[:, 0].detach()


@dataclass(frozen=True)
class LabelHeat:
    label: str
    mean_heat: float
    share: float
    pixels: int


def heat_per_label(
    heat: np.ndarray, semantic: np.ndarray, labels: LabelSet = CARLA_LABELS
) -> list[LabelHeat]:
    """Mean heat on each label's pixels and its share of all heat, ranked by mean heat."""
    heat = np.asarray(heat, dtype=np.float64)
    total = heat.sum()
    out = []
    for label in labels:
        mask = semantic == label.id
        count = int(mask.sum())
        if count == 0:
            continue
        mass = float(heat[mask].sum())
        out.append(LabelHeat(label.name, mass / count, mass / total if total > 0 else 0.0, count))
    out.sort(key=lambda r: r.mean_heat, reverse=True)
    return out
