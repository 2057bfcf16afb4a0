"""A preset's data: Town01 (train and validation, training weathers) and Town02 (test, test
weathers) in the CoRL2017 split, simulated once per preset, seed and paint and then taken from
the dataset cache."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from services.core.camera import DEFAULT_PAINT
from services.simulator.collect import corl2017_specs, simulated_dataset
from services.studies.presets import PRESETS, PresetName

Progress = Callable[[float, str], None]


def within(progress: Progress, lo: float, hi: float, stage: str = "") -> Progress:
    """`progress` of a part of the work that spans lo..hi of the whole; its messages follow
    `stage: ` when a stage is named."""
    prefix = f"{stage}: " if stage else ""
    return lambda p, message: progress(lo + (hi - lo) * p, prefix + message)


def dataset_cache(data_dir: Path) -> Path:
    return data_dir / "cache" / "datasets"


def preset_data(
    preset: PresetName,
    seed: int,
    data_dir: Path,
    progress: Progress,
    paint: str = DEFAULT_PAINT,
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
        specs,
        dataset_cache(data_dir),
        source=f"slr preset {preset}",
        split_rule="corl2017",
        progress=lambda done, total: progress(done / total, "simulating"),
    )
