"""The model store: a folder of checkpoints, one active file per (kind, remapping)."""

from __future__ import annotations

from pathlib import Path

from services.models.checkpoint import KINDS, Checkpoint, CheckpointError, load_checkpoint


class ModelStore:
    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, kind: str, remapping: str) -> Path:
        if kind not in KINDS:
            raise CheckpointError(f"unknown model kind {kind!r}; known: {', '.join(KINDS)}")
        return self.root / f"{kind}--{remapping}.safetensors"

    def has(self, kind: str, remapping: str) -> bool:
        return self.path(kind, remapping).exists()

    def load(self, kind: str, remapping: str, device: str = "cpu") -> Checkpoint:
        path = self.path(kind, remapping)
        if not path.exists():
            trained = sorted(self.remappings(kind))
            raise CheckpointError(
                f"no {kind} model is trained for remapping {remapping!r} (trained: "
                f"{', '.join(trained) or 'none'}); train one with `slr train {kind} "
                f"--remapping {remapping}`"
            )
        return load_checkpoint(path, device)

    def remappings(self, kind: str) -> list[str]:
        prefix = f"{kind}--"
        return [p.stem[len(prefix) :] for p in self.root.glob(f"{prefix}*.safetensors")]

    def listing(self) -> list[dict[str, str]]:
        out = []
        for path in sorted(self.root.glob("*--*.safetensors")):
            kind, _, remapping = path.stem.partition("--")
            out.append({"kind": kind, "remapping": remapping, "path": str(path)})
        return out
