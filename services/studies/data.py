"""What a study reuses from its data dir (`Caches`: the trained models and the simulated
datasets), and a preset's data: Town01 (train and validation, training weathers) and Town02
(test, test weathers) in the CoRL2017 split, simulated once per preset, seed and paint and
then taken from the dataset cache."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from services.core.camera import DEFAULT_PAINT
from services.core.progress import Progress
from services.models.cache import Cluster, ModelCache
from services.runtime.process import (
    SPAWN,
    end_processes,
    raise_if_interrupted,
    stop_at_steps_on,
)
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
    return simulate_preset(
        preset,
        seed,
        caches.datasets,
        paint,
        lambda done, total: progress(done / total, "simulating"),
    )


def simulate_preset(
    preset: PresetName,
    seed: int,
    datasets: Path,
    paint: str,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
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
        specs, datasets, source=f"slr preset {preset}", split_rule="corl2017", progress=progress
    )


@contextlib.contextmanager
def simulating_beside(preset: PresetName, seed: int, caches: Caches, paint: str) -> Iterator[None]:
    """The preset's data under `paint` simulated into the dataset cache in a process of its
    own while the block runs (the block's `preset_data` for it then waits on its lock and finds
    it made); the process is stopped when the block ends, Ctrl-C included, and what it left
    half-written is removed by the next writer."""
    process = SPAWN.Process(
        target=simulate_quietly, args=(preset, seed, caches.datasets, paint), daemon=True
    )
    process.start()
    try:
        yield
    finally:
        end_processes([process])


def simulate_quietly(preset: PresetName, seed: int, datasets: Path, paint: str) -> None:
    """`simulating_beside`'s process: Ctrl-C is its parent's alone, whose SIGTERM then ends it
    at the next frame, its writer removing the half-written file; a failure here shows again
    where the parent simulates the same data itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop_at_steps_on(signal.SIGTERM)
    with contextlib.suppress(Exception, KeyboardInterrupt):
        simulate_preset(preset, seed, datasets, paint, lambda done, total: raise_if_interrupted())
