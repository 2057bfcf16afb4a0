"""The live pipeline's model logic, apart from the bus: perception turns a Frame into a Latent
(with its reconstructed map), control turns a Latent into Steering. Both switch remapping as a
pair: a table is accepted only when both models are trained for it. A message of a size the
model does not take is refused with a DecodeError of kind `model_input`, which the stage counts
as it counts malformed samples."""

from __future__ import annotations

import numpy as np
import torch

from services.core.camera import command_branch
from services.core.messages import Frame, Latent, Steering
from services.core.wire import DecodeError
from services.models.checkpoint import Checkpoint, CheckpointError
from services.models.store import ModelStore


def check_pair(store: ModelStore, remapping: str) -> None:
    missing = [k for k in ("perception", "control") if not store.has(k, remapping)]
    if missing:
        raise CheckpointError(
            f"no {' and '.join(missing)} model is trained for remapping {remapping!r}; trained "
            f"pairs: {', '.join(trained_pairs(store)) or 'none'}"
        )


def trained_pairs(store: ModelStore) -> list[str]:
    return sorted(set(store.remappings("perception")) & set(store.remappings("control")))


class PairedRuntime:
    """A stage's model, loaded and switched only when its partner stage's model exists too."""

    kind = ""

    def __init__(self, store: ModelStore, remapping: str):
        self.store = store
        self.checkpoint: Checkpoint = self.switch(remapping)

    def switch(self, remapping: str) -> Checkpoint:
        check_pair(self.store, remapping)
        self.checkpoint = self.store.load(self.kind, remapping)
        return self.checkpoint


class PerceptionRuntime(PairedRuntime):
    kind = "perception"

    def __init__(self, store: ModelStore, remapping: str, reconstruct: bool = True):
        self.reconstruct = reconstruct
        super().__init__(store, remapping)

    def check(self, frame: Frame) -> None:
        """DecodeError (`model_input`) for a frame of a size the model does not take."""
        config = self.checkpoint.model.config
        if frame.rgb.shape[:2] != (config.height, config.width):
            raise DecodeError(
                "model_input",
                f"frame is {frame.rgb.shape[1]}x{frame.rgb.shape[0]}; {self.checkpoint.id} "
                f"takes {config.width}x{config.height}",
            )

    @torch.no_grad()
    def process(self, frame: Frame) -> Latent:
        self.check(frame)
        model = self.checkpoint.model
        # decoded frames are read-only views of the payload: copy before torch takes them
        rgb = torch.from_numpy(np.array(frame.rgb)).permute(2, 0, 1)[None].float()
        latent = model.encode(rgb / 255.0)
        semantic = None
        if self.reconstruct:
            semantic = model.decode(latent).argmax(1)[0].to(torch.uint8).numpy()
        return Latent(
            latent=latent[0].numpy().astype(np.float32),
            sim=frame.sim,
            seq=frame.seq,
            sim_time_s=frame.sim_time_s,
            model=self.checkpoint.id,
            remapping=self.checkpoint.remapping.name,
            num_classes=model.config.num_classes,
            semantic=semantic,
            steer_expert=frame.steer_expert,
            command=frame.command,
        )


class ControlRuntime(PairedRuntime):
    kind = "control"

    def __init__(self, store: ModelStore, remapping: str):
        self.mismatched = 0  # latents of another remapping (during a switch), skipped
        super().__init__(store, remapping)

    def check(self, latent: Latent) -> None:
        """DecodeError (`model_input`) for a latent of a width the model does not take."""
        width = self.checkpoint.config.latent_dim
        if latent.latent.shape != (width,):
            raise DecodeError(
                "model_input",
                f"latent has {latent.latent.shape[0]} values; {self.checkpoint.id} takes {width}",
            )

    @torch.no_grad()
    def process(self, latent: Latent) -> Steering | None:
        if latent.remapping != self.checkpoint.remapping.name:
            self.mismatched += 1
            return None
        self.check(latent)
        branch = torch.tensor([command_branch(latent.command)])
        steer = float(self.checkpoint.model(torch.tensor(latent.latent)[None], branch)[0])
        return Steering(
            sim=latent.sim,
            seq=latent.seq,
            steer=float(np.clip(steer, -1, 1)),
            sim_time_s=latent.sim_time_s,
            model=self.checkpoint.id,
        )
