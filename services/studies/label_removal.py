"""Label removal (the paper's Fig. 4) and camouflage (its Discussion) on the semantic steering
CNN: per label, how much the steering MSE rises when that label's channel is zeroed, or when its
pixels are folded into another label's channel. Batched over labels: one forward pass per batch
of frames covers every perturbation, and on the Fig. 2 network the first convolution runs once
for all of them (`perturbed_outputs`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from services.core.labels import CARLA_LABELS, LabelSet
from services.models.one_hot_conv import one_hot, perturbed_one_hot_conv2d
from services.models.steering_cnn import SteeringCNN
from services.studies.results import MergeCandidate

if TYPE_CHECKING:
    from services.core.labels import RemappingTable
    from services.core.progress import Progress
    from services.models.cache import ModelCache
    from services.models.checkpoint import Checkpoint
    from services.models.train import Split

# Camouflage defaults: a label becomes the one it is most easily mistaken for on the road.
DEFAULT_CAMOUFLAGE = {
    "RoadLines": "Roads",
    "Poles": "Fences",
    "TrafficSigns": "Poles",
    "Sidewalks": "Roads",
    "Walls": "Buildings",
    "Fences": "Walls",
    "Vegetation": "None",
    "Buildings": "None",
    "Vehicles": "Roads",
    "Pedestrians": "Sidewalks",
    "Other": "None",
    "Roads": "Sidewalks",
    "None": "Buildings",
}


@dataclass(frozen=True)
class LabelResult:
    label: str
    mse: float
    increase: float


@dataclass(frozen=True)
class RemovalResult:
    baseline_mse: float
    labels: list[LabelResult]  # sorted by increase, descending

    def to_dict(self) -> dict:
        return {"baseline_mse": self.baseline_mse, "labels": [r.__dict__ for r in self.labels]}


# A batch's perturbed activations stay this small: they then fit the processor's cache and
# malloc's heap instead of being mapped, faulted in and unmapped again for every batch
# (docs/benchmarks.md, the label-set search).
PERTURBED_BATCH_BYTES = 16 * 2**20


def perturb(x: torch.Tensor, channel: int, into: int | None) -> torch.Tensor:
    """Zero `channel`; with `into`, move its pixels into that channel (camouflage)."""
    out = x.clone()
    if into is not None:
        out[:, into] = torch.clamp(out[:, into] + out[:, channel], max=1.0)
    out[:, channel] = 0.0
    return out


def perturbation_changes(conv: nn.Conv2d, into: list[int | None]) -> torch.Tensor:
    """(out, k, kh, kw): for each label c, how the weights its pixels meet change once
    `perturb(x, c, into[c])` has moved them (to nothing, when zeroed)."""
    weight = conv.weight  # (out, k, kh, kw)
    return torch.stack(
        [
            weight[:, into[c]] - weight[:, c] if into[c] is not None else -weight[:, c]
            for c in range(weight.shape[1])
        ],
        dim=1,
    )


def perturbed_outputs(model: SteeringCNN, ids: torch.Tensor, changes: torch.Tensor) -> torch.Tensor:
    """What `model` gives for the label ids `ids` (n, h, w) and for each `perturb(x, c,
    into[c])` of their one-hot map x, stacked: ((k + 1) * n,), with `changes` from
    `perturbation_changes`.

    The first convolution is linear and one-hot channels are disjoint (so camouflage's clamp
    never binds): a perturbation of label c changes only the weights its pixels meet, and all
    k + 1 first-layer outputs come from one pass over the label ids
    (`perturbed_one_hot_conv2d`), instead of k more passes through the costliest layer."""
    conv = model.layer(1)
    stacked = perturbed_one_hot_conv2d(ids, conv.weight, conv.bias, changes)
    return model.run(stacked.flatten(0, 1), first=2).squeeze(1)


def batches(n: int, size: int) -> Iterator[slice]:
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def camouflage_targets(labels: LabelSet, camouflage: dict[str, str] | None) -> list[int | None]:
    """For each label id, the id its pixels fold into (None: zeroed)."""
    into: list[int | None] = [None] * len(labels)
    for name, target in (camouflage or {}).items():
        if name in labels and target in labels and target != name:
            into[labels.by_name(name).id] = labels.by_name(target).id
    return into


@torch.inference_mode()
def removal_errors(
    model: nn.Module,
    semantic: np.ndarray,  # (N, H, W) label ids in `labels`
    steer: np.ndarray,  # (N,)
    labels: LabelSet = CARLA_LABELS,
    camouflage: dict[str, str] | None = None,
    batch_size: int | None = None,
) -> np.ndarray:
    """(K + 1, N) squared steering errors frame by frame: row 0 unperturbed, row 1 + c with
    label c zeroed (or folded into `camouflage[label]`). `batch_size`: frames per forward
    pass (default: as many as `PERTURBED_BATCH_BYTES` allows)."""
    model.eval()
    k = len(labels)
    into = camouflage_targets(labels, camouflage)
    target = torch.from_numpy(np.asarray(steer, dtype=np.float32))
    ids = torch.from_numpy(np.asarray(semantic, dtype=np.int64))
    fig2 = isinstance(model, SteeringCNN)
    changes = perturbation_changes(model.layer(1), into) if fig2 else None
    if batch_size is None:
        h, w = ids.shape[1:]
        # the (k + 1) stacked inputs of a frame, or on Fig. 2's net its first layer's outputs
        frame = (k + 1) * (model.layer(1).out_channels * (h - 4) * (w - 4) if fig2 else k * h * w)
        batch_size = max(1, PERTURBED_BATCH_BYTES // (4 * frame))
    errors = []
    for part in batches(len(ids), batch_size):
        t = target[part]
        n = len(t)
        # every perturbation of this batch in one forward pass: (k + 1) * n inputs
        if fig2:
            out = perturbed_outputs(model, ids[part], changes).view(k + 1, n)
        else:
            x = one_hot(ids[part], k)
            out = model(torch.cat([x] + [perturb(x, c, into[c]) for c in range(k)])).view(k + 1, n)
        errors.append((out - t[None]) ** 2)
    return torch.cat(errors, dim=1).numpy()


def label_removal(
    model: nn.Module,
    semantic: np.ndarray,
    steer: np.ndarray,
    labels: LabelSet = CARLA_LABELS,
    camouflage: dict[str, str] | None = None,
    batch_size: int | None = None,
) -> RemovalResult:
    """One model's MSE increase per label over the data, largest first."""
    errors = removal_errors(model, semantic, steer, labels, camouflage, batch_size)
    mse = errors.mean(axis=1, dtype=np.float64)
    baseline = float(mse[0])
    results = [
        LabelResult(labels[c].name, float(mse[1 + c]), float(mse[1 + c]) - baseline)
        for c in range(len(labels))
    ]
    results.sort(key=lambda r: r.increase, reverse=True)
    return RemovalResult(baseline, results)


def merge_errors(
    nets: list[nn.Module], labels: LabelSet, semantic: np.ndarray, steer: np.ndarray, into: str
) -> np.ndarray:
    """(1 + classes,) steering MSE over `nets` and frames: row 0 unperturbed, row 1 + c with
    class c's pixels folded into `into`'s channel."""
    camouflage = {source: into for source in labels.names if source != into}
    return np.mean(
        [removal_errors(net, semantic, steer, labels, camouflage) for net in nets], axis=0
    ).mean(axis=1, dtype=np.float64)


def merge_candidates(
    models: list[Checkpoint],
    table: RemappingTable,
    val: Split,
    cache: ModelCache,
    progress: Progress = lambda p, m: None,
) -> list[MergeCandidate]:
    """Every merge of one class of `table` into another, with the validation-MSE increase
    label removal predicts for it: the class's pixels folded into the other class's channel
    of the current models, mean over seeds. Least increase first. The classes to fold into are
    taken side by side in `cache`'s training workers, one thread each."""
    labels = table.target_labels
    semantic = table.apply(val.semantic)
    nets = [m.model for m in models]
    calls = [(nets, labels, semantic, val.steer, into) for into in labels.names]
    errors = cache.in_workers(
        merge_errors,
        calls,
        lambda done: progress(done / len(calls), f"{done} of {len(calls)} classes done"),
    )
    candidates = [
        MergeCandidate(merge=(source, into), predicted_increase=float(row[1 + c] - row[0]))
        for into, row in zip(labels.names, errors, strict=True)
        for c, source in enumerate(labels.names)
        if source != into
    ]
    return sorted(candidates, key=lambda c: c.predicted_increase)
