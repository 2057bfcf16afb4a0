"""How fast a kind of model trains here: what a training cost is estimated from. Kept out of
the training code, whose source is part of every cached model's id, so that the estimate can
change without retraining anything."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from services.core.camera import COMMANDS
from services.core.labels import IDENTITY, RemappingTable
from services.models.train import RECIPES, Context, TrainConfig, load_split, pick_device


def training_rate(
    kind: str, data: str | Path, config: TrainConfig, remapping: RemappingTable = IDENTITY
) -> float:
    """Training samples per second of a `kind` model here: a few steps on `data`'s first
    frames, timed after one warm-up step."""
    recipe = RECIPES[kind]
    if recipe.perception:
        raise ValueError(f"a {kind} model's rate needs its perception model trained first")
    device = pick_device(config.device)
    split = load_split(data, "train", recipe.semantic, config.batch_size)
    commands = len(COMMANDS) if config.commands else 0
    context = Context.of(device, remapping, split, commands=commands)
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

    step()
    timed_steps = 3
    started = time.perf_counter()
    for _ in range(timed_steps):
        step()
    return timed_steps * len(rows) / (time.perf_counter() - started)
