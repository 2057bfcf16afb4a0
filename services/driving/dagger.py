"""DAgger (Ross, Gordon and Bagnell 2011) for the control module: the learned pipeline drives
the training town closed loop, every state it visits is recorded with the expert's steer for
that state as its label, the drives are aggregated with the collector's dataset, and control
is retrained on all of it; then again, with the new control driving.

While the pipeline drives, the expert takes the wheel past 1 m from the lane centre until the
car is back within 0.2 m (as in HG-DAgger): the states recorded are the recoveries a lane keeper
needs, not the verge and the fields beyond it, and every one of them is labelled by the expert.

Each round's drives are an HDF5 dataset of their own (train split only) beside the
checkpoint; validation stays the collector's. The drives of round r+1 measure round r's
control on the training town, so the checkpoint kept is the round that drove best there (fewest
departures per km, then most time in lane), with one last drive for the final round; every
round's drive has the expert take over alike, so the rounds compare.
Perception stays as trained: DAgger's labels are steering labels."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from services.core.camera import Camera
from services.core.datasets import Dataset, DatasetWriter
from services.core.messages import DriveState, Frame
from services.driving.closed_loop import PipelinePolicy, Policy, RouteSpec, drive_route
from services.models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from services.models.store import ModelStore
from services.models.train import History, TrainConfig, train
from services.simulator.collect import CORL2017_TRAIN_TOWN
from services.simulator.town import load_town
from services.simulator.weather import TRAIN_WEATHERS
from services.simulator.world import DriveMetrics

SEED_STRIDE = 10_000  # route seeds of one round lie apart from the next round's


@dataclass(frozen=True)
class DaggerConfig:
    rounds: int
    frames_per_round: int = 1500
    episode_frames: int = 300
    town: str = CORL2017_TRAIN_TOWN
    weathers: tuple[int, ...] = TRAIN_WEATHERS
    seed: int = 0
    speed_mps: float = 6.0
    # past this lateral deviation the expert steers until the car is back within `return_m`:
    # the states recorded stay the ones a lane keeper must recover from, not the verge
    takeover_m: float = 1.0
    return_m: float = 0.2

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.frames_per_round < 1 or self.episode_frames < 1:
            raise ValueError("rounds, frames per round and episode frames must be >= 1")
        if not 0 < self.return_m < self.takeover_m:
            raise ValueError("return_m must be above 0 and below takeover_m")

    def routes(self, round_: int) -> list[RouteSpec]:
        """The drives of one round: episodes of `episode_frames` ticks, weathers in turn."""
        count = -(-self.frames_per_round // self.episode_frames)
        distance = self.episode_frames * self.speed_mps * 0.1  # the world ticks at 10 Hz
        return [
            RouteSpec(
                self.town,
                self.seed * SEED_STRIDE * 100 + round_ * SEED_STRIDE + k,
                self.weathers[k % len(self.weathers)],
                distance,
                self.speed_mps,
            )
            for k in range(count)
        ]


@dataclass
class RoundRecord:
    round: int
    dataset: str
    frames: int  # states recorded this round
    train_frames: int  # the aggregate control trained on
    val_loss: float
    drive: dict[str, Any] = field(default_factory=dict)  # this round's control, driven next


class ExpertTakeover:
    """`policy` drives; past `takeover_m` from the lane centre the expert steers (None) until
    the car is back within `return_m`. Every tick is still recorded with the expert's label."""

    def __init__(self, policy: Policy, takeover_m: float, return_m: float):
        self.policy, self.takeover_m, self.return_m = policy, takeover_m, return_m
        self.name, self.renders = policy.name, policy.renders
        self.expert_steers = False
        self.takeovers = 0

    def steer(self, frame: Frame | None) -> float | None:
        steer = self.policy.steer(frame)
        return None if self.expert_steers else steer

    def saw(self, state: DriveState) -> None:
        deviation = abs(state.lateral_deviation_m)
        if not self.expert_steers and deviation > self.takeover_m:
            self.expert_steers = True
            self.takeovers += 1
        elif self.expert_steers and deviation < self.return_m:
            self.expert_steers = False


def drive_and_record(
    policy: Policy,
    routes: list[RouteSpec],
    out: Path | None,
    camera: Camera,
    progress: Callable[[int], None] | None = None,
) -> tuple[int, DriveMetrics]:
    """Drive `routes` with `policy`; with `out`, every visited state goes there with the
    expert's steer as its label. Returns the frames recorded and the summed metrics (an
    ExpertTakeover policy's takeovers counted as expert takeovers)."""
    town = load_town(routes[0].town)
    total = DriveMetrics()
    frames = 0
    writer = (
        DatasetWriter(out, camera, source="slr train --dagger", paint=town.paint.profile)
        if out is not None
        else None
    )
    try:
        for episode, route in enumerate(routes):

            def record(frame, steer, state, episode: int = episode) -> None:
                nonlocal frames
                if isinstance(policy, ExpertTakeover):
                    policy.saw(state)
                if writer is not None:
                    frame.steer_applied = state.steer_applied  # what drove: the policy
                    writer.append_frame(frame, episode, "train")
                frames += 1
                if progress is not None:
                    progress(frames)

            total.merge(drive_route(policy, route, record, town=town).metrics)
    finally:
        if writer is not None:
            writer.close()
    if isinstance(policy, ExpertTakeover):
        total.expert_takeovers += policy.takeovers
    return frames, total


def dagger(
    data: Path,
    perception: Checkpoint,
    out: Path,
    config: DaggerConfig,
    train_config: TrainConfig,
    initial: Checkpoint | None = None,
    on_event: Callable[[str, dict[str, Any]], None] | None = None,
) -> tuple[Checkpoint, list[RoundRecord]]:
    """`config.rounds` DAgger rounds for the control module on `perception`'s latents; the
    aggregated drives lie in `<out>.dagger/`. `initial` is round 0's control (default: trained
    here on `data`). Returns the kept checkpoint, saved at `out`, and every round's record."""
    remapping = perception.remapping
    work = out.with_name(out.stem + ".dagger")
    if work.exists():
        shutil.rmtree(work)
    models = work / "models"
    models.mkdir(parents=True)
    shutil.copy(perception.path, models / f"perception--{remapping.name}.safetensors")
    store = ModelStore(models)
    emit = on_event or (lambda _kind, _info: None)
    with Dataset(data) as ds:
        camera = ds.camera

    def fit(round_: int, aggregate: list[Path]) -> tuple[Checkpoint, History]:
        emit("train", {"round": round_, "datasets": len(aggregate) + 1})
        return train(
            "control",
            data,
            work / f"control-round{round_}.safetensors",
            train_config,
            remapping,
            perception,
            more_train=aggregate,
        )

    if initial is None:
        current, history = fit(0, [])
        val_loss = history.val_loss[history.best_epoch]
    else:
        current, val_loss = initial, float(initial.metrics.get("val_loss", float("nan")))
    records = [RoundRecord(0, str(data), 0, current.provenance["split_frames"]["train"], val_loss)]
    aggregate: list[Path] = []
    for round_ in range(1, config.rounds + 2):  # the last drive only measures
        shutil.copy(current.path, models / f"control--{remapping.name}.safetensors")
        recording = round_ <= config.rounds
        # every round's control drives alike (the expert taking over), so their drives compare
        policy = ExpertTakeover(
            PipelinePolicy(store, remapping.name), config.takeover_m, config.return_m
        )
        dataset = work / f"round{round_}.h5" if recording else None
        emit("drive", {"round": round_, "recording": recording})
        frames, metrics = drive_and_record(policy, config.routes(round_), dataset, camera)
        records[-1].drive = metrics.summary()
        emit("driven", {"round": round_ - 1, "drive": records[-1].drive})
        if not recording:
            break
        aggregate.append(dataset)
        current, history = fit(round_, aggregate)
        records.append(
            RoundRecord(
                round_,
                str(dataset),
                frames,
                current.provenance["split_frames"]["train"],
                history.val_loss[history.best_epoch],
            )
        )
    best = min(records, key=lambda r: (departures_per_km(r.drive), -r.drive["time_in_lane"]))
    kept = initial if best.round == 0 and initial is not None else None
    if kept is None:
        kept = load_checkpoint(work / f"control-round{best.round}.safetensors")
    dagger_record = {
        "config": asdict(config),
        "kept_round": best.round,
        "rounds": [asdict(r) for r in records],
    }
    path = save_checkpoint(
        out,
        "control",
        kept.model,
        remapping,
        kept.provenance | {"dagger": dagger_record},
        kept.metrics,
    )
    return load_checkpoint(path), records


def departures_per_km(drive: dict[str, Any]) -> float:
    return drive["lane_departures"] / max(drive["distance_km"], 1e-9)
