"""The model store: folders of checkpoints, one file per (kind, remapping). The user's store
(`SLR_DATA_DIR/models`) comes first; the small checkpoints shipped with slr are the fallback, so
a fresh clone drives at once."""

from __future__ import annotations

from pathlib import Path

from services.models.checkpoint import KINDS, Checkpoint, CheckpointError, load_checkpoint

SHIPPED = Path(__file__).resolve().parent / "shipped"


class ModelStore:
    def __init__(self, root: str | Path, fallbacks: tuple[Path, ...] = ()):
        self.root = Path(root)
        self.roots = (self.root, *fallbacks)

    @classmethod
    def default(cls, data_dir: Path, shipped: bool = True) -> ModelStore:
        return cls(data_dir / "models", (SHIPPED,) if shipped else ())

    def path(self, kind: str, remapping: str) -> Path:
        """Where `slr train` writes a model of this kind and remapping."""
        if kind not in KINDS:
            raise CheckpointError(f"unknown model kind {kind!r}; known: {', '.join(KINDS)}")
        return self.root / f"{kind}--{remapping}.safetensors"

    def find(self, kind: str, remapping: str) -> Path | None:
        name = self.path(kind, remapping).name
        return next((root / name for root in self.roots if (root / name).exists()), None)

    def has(self, kind: str, remapping: str) -> bool:
        return self.find(kind, remapping) is not None

    def load(self, kind: str, remapping: str, device: str = "cpu") -> Checkpoint:
        path = self.find(kind, remapping)
        if path is None:
            trained = sorted(self.remappings(kind))
            raise CheckpointError(
                f"no {kind} model is trained for remapping {remapping!r} (trained: "
                f"{', '.join(trained) or 'none'}); train one with `slr train {kind} "
                f"--remapping {remapping}`"
            )
        return load_checkpoint(path, device)

    def remappings(self, kind: str) -> list[str]:
        prefix = f"{kind}--"
        return sorted(
            {
                p.stem[len(prefix) :]
                for root in self.roots
                for p in root.glob(f"{prefix}*.safetensors")
            }
        )
