"""Steering CNNs whose training failed: the units of a layer all (or nearly all) died, so the
model steers about the same whatever it sees. Fig. 2's layer 10 has five units, few enough
for a seed to lose them all. Such a model says nothing about its labels, yet it is counted in
every mean over seeds; studies and the search name it so that a reader can tell."""

from __future__ import annotations

import numpy as np
import torch

from services.models.checkpoint import Checkpoint
from services.models.train import EVAL_BATCH, RECIPES, Context, Split, batches

# a healthy model's steer varies about as much as the labels do, a dead one's hardly at all
DEAD_SPREAD = 0.01
DEAD_MODEL = (
    "a seed whose model's steer varies over the validation frames by less than "
    f"{DEAD_SPREAD:.0%} of the labels' standard deviation: it steers about the same whatever "
    "it sees, as a net whose units died in training does; it is counted in the means"
)


@torch.inference_mode()
def steers(checkpoint: Checkpoint, frames: Split) -> np.ndarray:
    """(N,) the steer a steering CNN (RGB or semantic) predicts on each frame."""
    recipe = RECIPES[checkpoint.kind]
    context = Context.of(
        torch.device("cpu"),
        checkpoint.remapping,
        frames,
        commands=getattr(checkpoint.config, "commands", 0),
    )
    examples = recipe.examples(context, frames)
    model = checkpoint.model.eval()
    return (
        torch.cat(
            [examples.predict(model, rows) for rows in batches(examples.size, EVAL_BATCH, None)]
        )
        .reshape(-1)
        .numpy()
    )


def is_dead(checkpoint: Checkpoint, frames: Split) -> bool:
    """Whether the model's steer varies over `frames` by less than DEAD_SPREAD of the labels'
    standard deviation (never, where the labels do not vary)."""
    return float(np.std(steers(checkpoint, frames))) < DEAD_SPREAD * float(np.std(frames.steer))


def dead_seeds(models: list[Checkpoint], seeds: list[int], frames: Split) -> list[int]:
    """The training seeds whose model (`models`, one per seed in `seeds`) is dead on `frames`."""
    return [seed for model, seed in zip(models, seeds, strict=True) if is_dead(model, frames)]


def seeds_named(seeds: list[int]) -> str:
    """`seed 1, seed 2` for a table's cell, `-` for none."""
    return ", ".join(f"seed {seed}" for seed in seeds) or "-"


def dead_line(seeds: list[int]) -> str | None:
    """A report's sentence naming the dead seeds, or None when there are none."""
    return f"Dead models: {seeds_named(seeds)} ({DEAD_MODEL})." if seeds else None
