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
from services.models.steering_cnn import SteeringCNN

Target = Literal["signed", "magnitude"]


def head_gradients(model: nn.Module, layer: nn.Module, inputs: torch.Tensor):
    """(output (N,), activation at `layer`, d output / d activation), from one forward and one
    backward pass. For the Fig. 2 network the layers up to `layer` run without autograd; any
    other model goes through a forward hook."""
    model.eval()
    split = None
    if isinstance(model, SteeringCNN):
        split = next((n for n in range(1, 13) if model.layer(n) is layer), None)
    if split is not None:
        with torch.inference_mode():
            x = model.run(inputs, last=split)
        activation = x.clone().requires_grad_(True)
        out = model.run(activation, first=split + 1).squeeze(1)
    else:
        store: dict[str, torch.Tensor] = {}

        def keep(module: nn.Module, args: object, output: torch.Tensor) -> None:
            store["a"] = output

        handle = layer.register_forward_hook(keep)
        try:
            out = model(inputs)
        finally:
            handle.remove()
        activation = store["a"]
    grads = torch.autograd.grad(out.sum(), activation)[0]
    return out.detach(), activation.detach(), grads


def finish(signed_map: torch.Tensor, size, relu: bool) -> torch.Tensor:
    cam = F.relu(signed_map) if relu else signed_map
    return F.interpolate(cam, size=size, mode="bilinear", align_corners=False)[:, 0]


@torch.no_grad()
def _cams(out, activation, grads, size, relu: bool) -> dict[str, torch.Tensor]:
    weights = grads.mean(dim=(2, 3), keepdim=True)
    signed = (weights * activation).sum(1, keepdim=True)  # before the ReLU
    # d|y|/dA = sign(y) dy/dA: the magnitude's map is the signed map times sign(y)
    magnitude = signed * torch.sign(out).view(-1, 1, 1, 1)
    return {"signed": finish(signed, size, relu), "magnitude": finish(magnitude, size, relu)}


def gradcam_targets(
    model: nn.Module, layer: nn.Module, inputs: torch.Tensor, relu: bool = True
) -> dict[str, torch.Tensor]:
    """Both targets' (N, H, W) heat maps from one forward and one backward pass."""
    out, activation, grads = head_gradients(model, layer, inputs)
    return _cams(out, activation, grads, inputs.shape[2:], relu)


def gradcam(
    model: nn.Module,
    layer: nn.Module,
    inputs: torch.Tensor,
    target: Target = "signed",
    relu: bool = True,
) -> torch.Tensor:
    """(N, C, H, W) -> (N, H, W): relu(sum_k mean(dY/dA_k) A_k), bilinear upsampled to the input;
    Y is the steering output ("signed") or its absolute value ("magnitude")."""
    return gradcam_targets(model, layer, inputs, relu)[target]


@dataclass(frozen=True)
class LabelHeat:
    label: str
    mean_heat: float
    share: float
    pixels: int


def heat_per_label(
    heat: np.ndarray, semantic: np.ndarray, labels: LabelSet = CARLA_LABELS
) -> list[LabelHeat]:
    """Each label's share of all heat and the mean heat on its pixels, ranked by share: ranked
    by mean heat, a label on a few hot pixels (Fences, 1% of the heat) would come first."""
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
    out.sort(key=lambda r: r.share, reverse=True)
    return out
