"""What a study reuses from its data dir (`Caches`: the trained models and the simulated
datasets), and a preset's data: Town01 (train and validation, training weathers) and Town02
(test, test weathers) in the CoRL2017 split, simulated once per preset, seed and paint and
then taken from the dataset cache."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from services.core.camera import DEFAULT_PAINT
from services.core.progress import Progress
from services.models.cache import Cluster, ModelCache
from services.simulator.collect import corl2017_specs, simulated_dataset
from services.studies.presets import PRESETS, PresetName


@dataclass(frozen=True)
class Caches:
    """A data dir's caches: the models studies train (found again by what determines their
    weights) and the datasets presets simulate."""

    models: ModelCache
    datasets: Path

    @property
    def cluster(self) -> Cluster | None:
        """Where missing models train and closed-loop drives run (None: here)."""
        return self.models.cluster

    @classmethod
    def of(cls, data_dir: Path, cluster: Cluster | None = None) -> Caches:
        """The caches of `data_dir`; with `cluster` missing models train there."""
        return cls(ModelCache.default(data_dir, cluster), data_dir / "cache" / "datasets")


def preset_data(
    preset: PresetName,
    seed: int,
    caches: Caches,
    progress: Progress,
    paint: str = DEFAULT_PAINT,
) -> Path:
    """The preset's data for `seed` and `paint`, simulated into the dataset cache when it is
    not there yet."""
    p = PRESETS[preset]
    specs = corl2017_specs(
        p.frames,
        max(20, p.frames // 4),
        seed,
        episode_frames=p.episode_frames,
        noise=p.collect_noise,
        paint=paint,
    )
    return simulated_dataset(
        specs,
        caches.datasets,
        source=f"slr preset {preset}",
        split_rule="corl2017",
        progress=lambda done, total: progress(done / total, "simulating"),
    )
