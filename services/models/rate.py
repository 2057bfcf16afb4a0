"""How fast a kind of model trains here: what a training cost is estimated from, and what the
training benchmark measures. Kept out of the training code, whose source is part of every
cached model's id, so that the estimate can change without retraining anything."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from services.core.camera import COMMANDS
from services.core.labels import IDENTITY, RemappingTable
from services.models.checkpoint import Checkpoint
from services.models.train import RECIPES, Context, TrainConfig, load_split, pick_device


def training_step(
    kind: str,
    data: str | Path,
    config: TrainConfig,
    remapping: RemappingTable = IDENTITY,
    perception: Checkpoint | None = None,
) -> tuple[Callable[[], None], int]:
    """One optimisation step of a fresh `kind` model on `data`'s first batch, built as
    `train` builds it (a control model reads `perception`'s latents), and the batch's size."""
    recipe = RECIPES[kind]
    if recipe.perception and perception is None:
        raise ValueError(f"a {kind} model's rate needs its perception model trained first")
    device = pick_device(config.device)
    split = load_split(data, "train", recipe.semantic, config.batch_size)
    commands = len(COMMANDS) if config.commands else 0
    encoder = perception if recipe.perception else None
    context = Context.of(device, remapping, split, perception=encoder, commands=commands)
    model = recipe.model(context).to(device, memory_format=torch.channels_last).train()
    examples = recipe.examples(context, split)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    rows = np.arange(len(split))

    def step() -> None:
        optimiser.zero_grad()
        examples.loss(model, rows).backward()
        optimiser.step()
        if device.type == "cuda":  # kernels run asynchronously: the clock waits for them
            torch.cuda.synchronize(device)

    return step, len(rows)


def training_rate(
    kind: str,
    data: str | Path,
    config: TrainConfig,
    remapping: RemappingTable = IDENTITY,
    perception: Checkpoint | None = None,
    steps: int = 3,
) -> float:
    """Training samples per second of a `kind` model here: `steps` steps on `data`'s first
    frames, timed after one warm-up step."""
    step, batch = training_step(kind, data, config, remapping, perception)
    step()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch / (time.perf_counter() - started)
