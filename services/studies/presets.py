"""The sizes a study or comparison runs at: `smoke` for CI, `default` faithful on a laptop,
`paper` at GPU scale. One table, read by studies, comparisons, `slr reproduce` and REST."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PresetName = Literal["smoke", "default", "paper"]


@dataclass(frozen=True)
class Preset:
    frames: int  # Town01 frames simulated (a comparison adds a quarter of that on Town02)
    episode_frames: int
    study_epochs: int  # the steering CNN a study perturbs or attributes
    perception_epochs: int  # Table II's encoder-decoders
    control_epochs: int  # Table II's control on latents
    km: float  # Table II's closed-loop drive per model
    seeds: int  # training seeds a ranking or comparison averages over
    search_top_k: int  # merges a label-set search retrains per step
    collect_noise: float = 0.3  # fraction of episodes with steering noise


PRESETS: dict[str, Preset] = {
    "smoke": Preset(
        250,
        50,
        study_epochs=3,
        perception_epochs=2,
        control_epochs=5,
        km=0.03,
        seeds=1,
        search_top_k=1,
    ),
    "default": Preset(
        3000,
        150,
        study_epochs=10,
        perception_epochs=8,
        control_epochs=30,
        km=1.0,
        seeds=3,
        search_top_k=3,
    ),
    "paper": Preset(
        20000,
        200,
        study_epochs=30,
        perception_epochs=30,
        control_epochs=60,
        km=5.0,
        seeds=5,
        search_top_k=5,
    ),
}


def check_preset(name: object) -> object:
    """An unknown preset's name is refused naming the known ones; what is no name at all is
    left to the field's type to refuse."""
    if isinstance(name, str) and name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return name
