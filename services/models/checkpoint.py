"""Checkpoints: safetensors weights plus, in the metadata, everything needed to rebuild and
trust the model: its kind and config, its label set (remapping), data provenance, metrics and
the code version. `load_checkpoint` rebuilds the model from the file alone."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import safetensors
import safetensors.torch
import torch
from torch import nn

from services.core.datasets import versions
from services.core.files import atomic_write
from services.core.labels import BUILTIN_TABLES, RemappingTable
from services.models.control import ControlConfig, ControlNet
from services.models.perception import PerceptionConfig, PerceptionNet
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig

FORMAT = "slr.checkpoint/1"
KINDS: dict[str, tuple[type[nn.Module], type]] = {
    "steering-rgb": (SteeringCNN, SteeringCNNConfig),
    "steering-semantic": (SteeringCNN, SteeringCNNConfig),
    "perception": (PerceptionNet, PerceptionConfig),
    "control": (ControlNet, ControlConfig),
}


class CheckpointError(ValueError):
    pass


@dataclass
class Checkpoint:
    kind: str
    model: nn.Module
    config: Any
    remapping: RemappingTable
    provenance: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    path: Path | None = None

    @property
    def id(self) -> str:
        """A short name for messages: kind, remapping and the file's stem."""
        return f"{self.kind}:{self.remapping.name}:{self.path.stem if self.path else '-'}"


def save_checkpoint(
    path: str | Path,
    kind: str,
    model: nn.Module,
    remapping: RemappingTable,
    provenance: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
) -> Path:
    if kind not in KINDS:
        raise CheckpointError(f"unknown model kind {kind!r}; known: {', '.join(KINDS)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {
        "format": FORMAT,
        "kind": kind,
        "config": json.dumps(asdict(model.config)),
        "remapping": json.dumps({"name": remapping.name, "mapping": remapping.as_dict()}),
        "provenance": json.dumps(provenance or {}, default=str),
        "metrics": json.dumps(metrics or {}, default=float),
        "versions": json.dumps(versions() | {"torch": torch.__version__}),
    }
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_write(path) as partial:
        safetensors.torch.save_file(state, str(partial), metadata=metadata)
    return path


def load_checkpoint(path: str | Path, device: str = "cpu") -> Checkpoint:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with safetensors.safe_open(str(path), "pt") as f:
            metadata = f.metadata() or {}
    except Exception as err:  # safetensors raises its own error types for bad files
        raise CheckpointError(f"{path} is not a safetensors file ({err})") from None
    if metadata.get("format") != FORMAT:
        raise CheckpointError(
            f"{path} is not an slr checkpoint (format "
            f"{metadata.get('format')!r}, expected {FORMAT!r})"
        )
    kind = metadata.get("kind", "")
    if kind not in KINDS:
        raise CheckpointError(f"{path}: unknown model kind {kind!r}")
    model_cls, config_cls = KINDS[kind]
    try:
        config = config_cls(**json.loads(metadata["config"]))
        table = json.loads(metadata["remapping"])
        remapping = BUILTIN_TABLES.get(table["name"]) or RemappingTable.from_mapping(
            table["name"], table["mapping"]
        )
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: unreadable metadata ({err})") from None
    model = model_cls(config)
    try:
        model.load_state_dict(safetensors.torch.load_file(str(path), device=device))
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the recorded config ({err})") from None
    model.to(device).eval()
    return Checkpoint(
        kind,
        model,
        config,
        remapping,
        json.loads(metadata.get("provenance", "{}")),
        json.loads(metadata.get("metrics", "{}")),
        json.loads(metadata.get("versions", "{}")),
        path,
    )
