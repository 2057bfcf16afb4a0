"""Grad-CAM on the RGB steering CNN at layer 7 (the third convolution), upsampled to the input,
for two targets: the signed steering output and its magnitude, and the signed map split into the
heat pushing the steer right and left. Per label: its share of all heat (the ranking) and the
mean heat on its pixels of the ground-truth map. Plus the helpers of Fig. 3's sanity check
(Adebayo et al. 2018): a copy of the network with randomised weights, and the Spearman rank
correlation between two stacks of maps."""

from __future__ import annotations

import copy
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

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


def _signed_map(activation: torch.Tensor, grads: torch.Tensor) -> torch.Tensor:
    """(N, 1, h, w) at the layer's resolution: sum_k mean(dY/dA_k) A_k, before the ReLU."""
    weights = grads.mean(dim=(2, 3), keepdim=True)
    return (weights * activation).sum(1, keepdim=True)


@torch.no_grad()
def _cams(out, activation, grads, size, relu: bool) -> dict[str, torch.Tensor]:
    signed = _signed_map(activation, grads)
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


@torch.no_grad()
def _parts(activation: torch.Tensor, grads: torch.Tensor, size) -> dict[str, torch.Tensor]:
    signed = _signed_map(activation, grads)
    # Grad-CAM of -y has weights -w, so its map is -signed; the ReLU comes before the upsampling,
    # as in Grad-CAM, so neither part is relu(upsampled signed map)
    return {"right": finish(signed, size, relu=True), "left": finish(-signed, size, relu=True)}


def signed_parts(
    model: nn.Module, layer: nn.Module, inputs: torch.Tensor
) -> dict[str, torch.Tensor]:
    """(N, H, W) heat pushing the steer right (Grad-CAM of y: steer > 0 is right, as in CARLA)
    and left (Grad-CAM of -y), from one forward and one backward pass."""
    _, activation, grads = head_gradients(model, layer, inputs)
    return _parts(activation, grads, inputs.shape[2:])


def empty_maps(heat: np.ndarray, tolerance: float = 1e-12) -> int:
    """How many of the (N, H, W) maps have nothing left: every pixel <= tolerance."""
    heat = np.asarray(heat)
    if len(heat) == 0:
        return 0
    return int((heat.reshape(len(heat), -1).max(axis=1) <= tolerance).sum())


def randomised_copy(model: nn.Module, seed: int) -> nn.Module:
    """A deep copy with every parameterised layer re-initialised from `seed`; `model` and the
    global random state are left as they were."""
    randomised = copy.deepcopy(model)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for name, module in randomised.named_modules():
            if not any(True for _ in module.parameters(recurse=False)):
                continue
            if not hasattr(module, "reset_parameters"):
                # a layer kept as trained would leave the check half done and look like a pass
                raise ValueError(f"layer {name!r} ({type(module).__name__}) cannot be reset")
            module.reset_parameters()
    return randomised


def _average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 0..P-1 of a flat array, ties sharing their mean rank: ReLU'd maps are mostly zeros,
    and ranking those by position would correlate any two maps with the same empty region."""
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    end = np.cumsum(counts)
    return ((end - counts + end - 1) / 2.0)[inverse.reshape(-1)]


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over frames of the Spearman rank correlation between two (N, H, W) heat stacks; a
    frame where either map is constant counts as 0 (nothing to rank)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or len(a) == 0:
        raise ValueError(f"need two (N, H, W) stacks with N > 0, got {a.shape} and {b.shape}")
    correlations = []
    for x, y in zip(a.reshape(len(a), -1), b.reshape(len(b), -1), strict=True):
        rx, ry = _average_ranks(x), _average_ranks(y)
        rx, ry = rx - rx.mean(), ry - ry.mean()
        denominator = np.sqrt((rx * rx).sum() * (ry * ry).sum())
        correlations.append(float((rx * ry).sum() / denominator) if denominator > 0 else 0.0)
    return float(np.mean(correlations))


def label_heat_mass(heat: np.ndarray, semantic: np.ndarray, num_labels: int) -> np.ndarray:
    """(N, num_labels): per frame, the heat summed over each label's pixels; what a caller
    bootstraps over frames, a label's share of a set of frames being
    mass[:, label].sum() / mass.sum()."""
    heat, semantic = np.asarray(heat, dtype=np.float64), np.asarray(semantic)
    if heat.shape != semantic.shape or heat.ndim != 3:
        raise ValueError(f"heat {heat.shape} and semantic {semantic.shape}: need equal (N, H, W)")
    if semantic.size and (semantic.min() < 0 or semantic.max() >= num_labels):
        raise ValueError(f"label ids must lie in 0..{num_labels - 1}")
    frames = len(heat)
    # one bincount for all frames: frame n's label l goes to bin n * num_labels + l
    bins = semantic.astype(np.int64) + num_labels * np.arange(frames).reshape(-1, 1, 1)
    mass = np.bincount(bins.ravel(), weights=heat.ravel(), minlength=frames * num_labels)
    return mass.reshape(frames, num_labels)
