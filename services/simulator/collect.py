"""Data-collection episodes, in-process and deterministic from the seed."""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from services.core.collect_spec import CollectSpec
from services.core.datasets import DatasetWriter, source_version
from services.core.files import made_once
from services.core.messages import Frame
from services.simulator.props import Props
from services.simulator.town import load_town
from services.simulator.vehicle import COMMAND_AHEAD_M, LOOKAHEAD_S
from services.simulator.weather import TEST_WEATHERS, TRAIN_WEATHERS, WEATHERS
from services.simulator.world import World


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
# an off-centre frame sees from the car's pose shifted by up to this much and turned by up to
# this much, labelled with the expert's steer from there (what CIL's side cameras approximate)
OFFSET_M, OFFSET_DEG = 1.0, 15.0
# how the labels were made, in every dataset's attributes
LABELLING = {
    "expert": f"pure pursuit, look-ahead {LOOKAHEAD_S:g} s of travel (3 to 20 m)",
    "command": f"a junction lane's turn from {COMMAND_AHEAD_M:g} m before it and inside it",
}


def corl2017_split(town: str, episode: int) -> str:
    """CoRL2017: train on Town01 (every fifth episode held out for validation), test on Town02."""
    if town == CORL2017_TEST_TOWN:
        return "test"
    return "val" if episode % 5 == 4 else "train"


def corl2017_specs(frames: int, test_frames: int, seed: int, **common) -> list[CollectSpec]:
    """Town01 under the training weathers, then Town02 under the test weathers."""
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
            offset = None
            if spec.offset_share and rng.random() < spec.offset_share:
                offset = (
                    float(rng.uniform(-OFFSET_M, OFFSET_M)),
                    float(np.radians(rng.uniform(-OFFSET_DEG, OFFSET_DEG))),
                )
            frame = world.observe(offset=offset)
            if snapshot_every and done % snapshot_every == 0:
                result.snapshots.append(
                    Snapshot(
                        world.pose.x, world.pose.y, world.pose.yaw, world.dynamic_props(), frame
                    )
                )
            on_frame(frame, episode)
            for _ in range(spec.frame_stride):
                world.advance()
            done += 1
            result.frames = done
            if progress is not None:
                progress(done)
    return result


SplitRule = Literal["", "corl2017"]


def write_dataset(
    specs: list[CollectSpec],
    out: Path,
    *,
    source: str,
    split_rule: SplitRule = "",
    progress: Callable[[int, int], None] | None = None,
    snapshot_every: int = 0,
) -> list[CollectResult]:
    """Drive each spec's episodes in turn into one dataset at `out` (episode numbers run on
    across specs); `split_rule` corl2017 labels every frame train, val or test.
    `progress(frames done, frames in all)` follows every frame."""
    total = sum(spec.frames for spec in specs)
    attrs: dict[str, Any] = {
        "specs": [spec.model_dump(mode="json") for spec in specs],
        "split_rule": split_rule,
        "labelling": LABELLING,
    }
    results = []
    with DatasetWriter(
        out,
        specs[0].render_camera,
        seed=specs[0].seed,
        source=source,
        paint=specs[0].paint,
        extra_attrs=attrs,
    ) as writer:
        frames_before, episodes_before = 0, 0
        for spec in specs:

            def write(frame: Frame, episode: int, first_episode: int = episodes_before) -> None:
                split = corl2017_split(frame.town, episode) if split_rule else ""
                writer.append_frame(frame, first_episode + episode, split)

            def advance(done: int, first_frame: int = frames_before) -> None:
                if progress is not None:
                    progress(first_frame + done, total)

            results.append(collect(spec, write, advance, snapshot_every))
            frames_before += spec.frames
            episodes_before += spec.episodes
    return results


def simulated_dataset(
    specs: list[CollectSpec],
    cache: Path,
    *,
    source: str,
    split_rule: SplitRule = "",
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """The dataset `specs` simulate, from `cache` when the same specs were simulated by the
    same code before (collection is deterministic from the spec), else written there now."""
    key = json.dumps(
        {
            "specs": [spec.model_dump(mode="json") for spec in specs],
            "split_rule": split_rule,
            "code": source_version(Path(__file__).parent, Path(__file__).parents[1] / "core"),
        },
        sort_keys=True,
    )
    out = cache / f"{hashlib.blake2b(key.encode(), digest_size=10).hexdigest()}.h5"
    if out.exists():
        return out
    with made_once(out) as missing:
        if missing:
            write_dataset(specs, out, source=source, split_rule=split_rule, progress=progress)
    return out
