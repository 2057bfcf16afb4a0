"""Closed-loop drives in one process: a policy steers the simulator's world tick by tick, frame N
steering tick N, as the lockstep loop over the bus does. `slr benchmark`, DAgger and the error
measurements drive this way; `slr drive` drives the same world over the router.

The policies are the expert (pure pursuit, nothing rendered), the semantic steering CNN of
Fig. 2 on the simulator's true semantic maps (perfect perception), and the learned pipeline
(perception then control, the same runtimes the services run)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from services.core.camera import command_branch
from services.core.messages import DriveState, Frame, Latent
from services.models.checkpoint import Checkpoint
from services.models.pipeline import ControlRuntime, PerceptionRuntime
from services.models.store import ModelStore
from services.simulator.town import Town, load_town
from services.simulator.weather import WEATHERS
from services.simulator.world import World


class Policy(Protocol):
    name: str
    renders: bool  # needs the camera frame (the expert does not)

    def steer(self, frame: Frame | None) -> float | None:
        """The steer for this frame; None lets the expert steer."""


class ExpertPolicy:
    name, renders = "expert", False

    def steer(self, frame: Frame | None) -> float | None:
        return None


class SemanticPolicy:
    """Fig. 2's steering CNN on the simulator's own semantic map, in its remapping's classes."""

    renders = True

    def __init__(self, checkpoint: Checkpoint):
        checkpoint.model.eval()
        self.checkpoint = checkpoint
        self.name = f"steering-semantic:{checkpoint.remapping.name}"

    @torch.no_grad()
    def steer(self, frame: Frame | None) -> float:
        remapping = self.checkpoint.remapping
        ids = torch.from_numpy(remapping.apply(frame.semantic))
        branch = torch.tensor([command_branch(frame.command)])
        return float(np.clip(self.checkpoint.model(ids[None], branch)[0], -1.0, 1.0))


class PipelinePolicy:
    """Perception (RGB -> latent) then control (latent -> steer), as the services run them.
    With `reconstruct`, the decoder's map of each frame is kept in `last_latent`."""

    renders = True

    def __init__(self, store: ModelStore, remapping: str, reconstruct: bool = False):
        self.perception = PerceptionRuntime(store, remapping, reconstruct=reconstruct)
        self.control = ControlRuntime(store, remapping)
        self.name = f"pipeline:{remapping}"
        self.last_latent: Latent | None = None

    def steer(self, frame: Frame | None) -> float:
        self.last_latent = self.perception.process(frame)
        return self.control.process(self.last_latent).steer


@dataclass(frozen=True)
class RouteSpec:
    """One drive: the town, the seed that places the car and picks every fork (and the
    traffic), the weather and the distance."""

    town: str
    seed: int
    weather: int
    distance_m: float
    speed_mps: float = 6.0


Tick = Callable[[Frame | None, float | None, DriveState], None]


def drive_route(
    policy: Policy,
    route: RouteSpec,
    on_tick: Tick | None = None,
    noisy: bool = False,
    town: Town | None = None,
) -> World:
    """Drive `route` with `policy` until the car has covered its distance; `on_tick(frame,
    steer, state)` sees every tick (the frame is None when the policy renders nothing). `town`
    is the route's town when the caller has it loaded already (loading takes seconds). Returns
    the world: its `metrics` measure the drive, its `route` is the path it followed."""
    if town is None:
        town = load_town(route.town)
    if town.name != route.town:
        raise ValueError(f"the route is on {route.town}, the town given is {town.name}")
    world = World(town, seed=route.seed, speed_mps=route.speed_mps)
    world.start_episode(WEATHERS[route.weather], noisy=noisy)
    while world.metrics.distance_m < route.distance_m:
        frame = world.observe(render=policy.renders)
        steer = policy.steer(frame)
        state = world.advance(steer)
        if on_tick is not None:
            on_tick(frame, steer, state)
    return world
