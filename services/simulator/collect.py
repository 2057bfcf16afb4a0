"""Data-collection episodes, in-process and deterministic from the seed."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.core.schemas import DEFAULT_PAINT, Camera, Frame
from services.simulator.paint import check_paint
from services.simulator.props import Props
from services.simulator.town import check_town_name, load_town
from services.simulator.weather import WEATHERS, weather_by
from services.simulator.world import World

MIN_SIZE, MAX_SIZE = (200, 88), (800, 600)


@dataclass(frozen=True)
class CollectSpec:
    frames: int
    seed: int = 0
    town: str = "Town01"
    weathers: tuple[int, ...] = (1,)
    noise: float = 0.2  # fraction of episodes with steering noise (CARLA's collector: ~20%)
    episode_frames: int = 200
    width: int = 200
    height: int = 88
    speed_mps: float = 6.0
    vehicles: int = 25
    pedestrians: int = 40
    paint: str = DEFAULT_PAINT  # road paint profile: carla08 | carla09
    camera: str = "auto"  # corl2017 | pinhole | auto (corl2017 at 200x88, else pinhole)

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError(f"frames must be at least 1, not {self.frames}")
        check_town_name(self.town)
        if self.episode_frames < 1:
            raise ValueError(f"episode_frames must be at least 1, not {self.episode_frames}")
        if not self.weathers:
            raise ValueError("at least one weather is needed")
        for w in self.weathers:
            weather_by(w)
        if not 0.0 <= self.noise <= 1.0:
            raise ValueError(f"noise is a fraction of episodes in [0, 1], not {self.noise}")
        if not (
            MIN_SIZE[0] <= self.width <= MAX_SIZE[0] and MIN_SIZE[1] <= self.height <= MAX_SIZE[1]
        ):
            raise ValueError(f"camera {self.width}x{self.height} is outside 200x88..800x600")
        if not 0.5 <= self.speed_mps <= 30:
            raise ValueError(f"speed {self.speed_mps} m/s is outside 0.5..30")
        check_paint(self.paint)
        self.render_camera  # noqa: B018 (an unknown camera kind raises, naming the known ones)

    @property
    def render_camera(self) -> Camera:
        return Camera.of_kind(self.camera, self.width, self.height)

    @property
    def episodes(self) -> int:
        return math.ceil(self.frames / self.episode_frames)


@dataclass
class Snapshot:
    """A pose and the traffic around it, kept to re-render under other weathers."""

    x: float
    y: float
    yaw: float
    dynamic: Props
    frame: Frame


@dataclass
class CollectResult:
    frames: int = 0
    episodes: int = 0
    noisy_episodes: int = 0
    snapshots: list[Snapshot] = field(default_factory=list)
    world: World | None = None


CORL2017_TRAIN_TOWN, CORL2017_TEST_TOWN = "Town01", "Town02"


def corl2017_split(town: str, episode: int) -> str:
    """CoRL2017: train on Town01 (every fifth episode held out for validation), test on Town02."""
    if town == CORL2017_TEST_TOWN:
        return "test"
    return "val" if episode % 5 == 4 else "train"


def corl2017_specs(frames: int, test_frames: int, seed: int, **common) -> list[CollectSpec]:
    """Town01 under the training weathers, then Town02 under the test weathers."""
    from services.simulator.weather import TEST_WEATHERS, TRAIN_WEATHERS

    return [
        CollectSpec(
            frames=frames, seed=seed, town=CORL2017_TRAIN_TOWN, weathers=TRAIN_WEATHERS, **common
        ),
        CollectSpec(
            frames=test_frames,
            seed=seed + 1,
            town=CORL2017_TEST_TOWN,
            weathers=TEST_WEATHERS,
            **common,
        ),
    ]


def parse_size(text: str) -> tuple[int, int]:
    """'200x88' -> (200, 88)."""
    width, sep, height = str(text).lower().partition("x")
    if not sep or not width.strip().isdigit() or not height.strip().isdigit():
        raise ValueError(f"size {text!r} is not WIDTHxHEIGHT, e.g. 200x88")
    return int(width), int(height)


def parse_weathers(text: str) -> tuple[int, ...]:
    """'1,3,WetNoon' -> (1, 3, 3)."""
    return tuple(weather_by(part.strip()).id for part in text.split(",") if part.strip())


def collect(
    spec: CollectSpec,
    on_frame: Callable[[Frame, int], None],
    progress: Callable[[int], None] | None = None,
    snapshot_every: int = 0,
    stop: threading.Event | None = None,
    world: World | None = None,
) -> CollectResult:
    """Run episodes; `on_frame(frame, episode)` receives every frame in order."""
    rng = np.random.default_rng(spec.seed)
    if world is None:
        world = World(
            load_town(spec.town, spec.seed, spec.paint),
            spec.render_camera,
            seed=spec.seed,
            speed_mps=spec.speed_mps,
            vehicles=spec.vehicles,
            pedestrians=spec.pedestrians,
        )
    result = CollectResult(world=world)
    done = 0
    for episode in range(spec.episodes):
        noisy = bool(rng.random() < spec.noise)
        world.start_episode(
            WEATHERS[spec.weathers[episode % len(spec.weathers)]], noisy, episode=episode
        )
        result.episodes += 1
        result.noisy_episodes += noisy
        for _ in range(min(spec.episode_frames, spec.frames - done)):
            if stop is not None and stop.is_set():
                return result
            frame = world.observe()
            if snapshot_every and done % snapshot_every == 0:
                result.snapshots.append(
                    Snapshot(
                        world.pose.x, world.pose.y, world.pose.yaw, world.dynamic_props(), frame
                    )
                )
            on_frame(frame, episode)
            world.advance()
            done += 1
            result.frames = done
            if progress is not None:
                progress(done)
    return result
