"""The simulator's tick logic, apart from the bus: live ticks (open or closed loop, lockstep)
and collection runs. The service shell hands in callables to publish and to wait."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from services.core.collect_spec import CollectSpec
from services.core.messages import DriveState, Frame
from services.simulator.collect import collect
from services.simulator.town import load_town
from services.simulator.weather import WEATHERS
from services.simulator.world import World


@dataclass
class LiveLoop:
    world: World
    weathers: tuple[int, ...]
    episode_frames: int
    closed_loop: bool
    steer_timeout_s: float
    publish_frame: Callable[[Frame], None]
    publish_state: Callable[[DriveState], None]
    wait_steering: Callable[[int, float], float | None]  # (seq, timeout) -> steer or None
    frames_in_episode: int = 0
    noise: bool = False

    def tick(self) -> DriveState:
        world = self.world
        if world.route is None or self.frames_in_episode >= self.episode_frames:
            episode = world.episode + 1
            world.start_episode(
                WEATHERS[self.weathers[episode % len(self.weathers)]], self.noise, episode=episode
            )
            self.frames_in_episode = 0
        frame = world.observe()
        self.publish_frame(frame)
        steer = None
        if self.closed_loop:  # lockstep: frame N waits for steering N
            steer = self.wait_steering(frame.seq, self.steer_timeout_s)
            if steer is None:  # past the timeout the expert steers this tick (counted)
                world.metrics.expert_takeovers += 1
        state = world.advance(steer)
        self.frames_in_episode += 1
        self.publish_state(state)
        return state


def run_collection(
    live: World, spec: CollectSpec, publish: Callable[[Frame], None], stop=None
) -> int:
    """Run a collection on its own world (the spec's town and camera); its frames continue
    the live stream's sequence numbers. Returns the number of frames published."""
    live_town = (live.town.name, live.town.seed, live.town.paint.profile)
    same_town = (spec.town, spec.seed, spec.paint) == live_town
    town = live.town if same_town else load_town(spec.town, spec.seed, spec.paint)
    world = World(
        town,
        spec.render_camera,
        sim_id=live.sim_id,
        seed=spec.seed,
        speed_mps=spec.speed_mps,
        vehicles=spec.vehicles,
        pedestrians=spec.pedestrians,
    )
    world.seq = live.seq
    result = collect(spec, lambda frame, episode: publish(frame), stop=stop, world=world)
    live.seq = world.seq  # the live stream resumes after the collected frames
    return result.frames


class Pacer:
    """Keeps a loop at `rate_hz` on the wall clock (0: no pacing)."""

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.next = time.monotonic()

    def wait(self) -> None:
        if not self.period:
            return
        self.next += self.period
        delay = self.next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self.next = time.monotonic()
