"""`slr train`: one model, or the control module with DAgger rounds."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from services.cli import render
from services.cli.common import console, fail, load_settings
from services.cli.progress import progress_bar

if TYPE_CHECKING:
    from services.models.checkpoint import Checkpoint
    from services.models.train import TrainConfig


def train_command(
    kind: Annotated[
        str, typer.Argument(help="steering-rgb | steering-semantic | perception | control")
    ],
    data: Annotated[Path, typer.Option(help="dataset (HDF5) with train/val splits")] = Path(
        "dataset.h5"
    ),
    remapping: Annotated[str, typer.Option(help="label table: identity or paper")] = "identity",
    epochs: Annotated[int, typer.Option()] = 10,
    batch_size: Annotated[int, typer.Option()] = 32,
    lr: Annotated[float, typer.Option()] = 1e-3,
    patience: Annotated[int, typer.Option(help="epochs without improvement before stopping")] = 3,
    seed: Annotated[int, typer.Option()] = 0,
    max_train: Annotated[int | None, typer.Option(help="cap on training frames")] = None,
    device: Annotated[str, typer.Option(help="auto (cuda when present), cpu or cuda")] = "auto",
    out: Annotated[Path | None, typer.Option(help="checkpoint path (default: model store)")] = None,
    perception: Annotated[
        Path | None, typer.Option(help="control: perception checkpoint (default: model store)")
    ] = None,
    commands: Annotated[
        bool | None,
        typer.Option(
            "--commands/--no-commands",
            help="steer with the CoRL2017 command as an input (default: on for control only)",
        ),
    ] = None,
    dagger: Annotated[
        int,
        typer.Option(
            help="control: DAgger rounds after the first training (the pipeline drives Town01, "
            "the expert labels what it visits)",
            min=0,
        ),
    ] = 0,
    dagger_frames: Annotated[
        int, typer.Option(help="control: states recorded per DAgger round", min=1)
    ] = 1500,
) -> None:
    """Train a model; the best weights are saved as a checkpoint with config and provenance."""
    from services.core.datasets import DatasetError
    from services.core.labels import BUILTIN_TABLES
    from services.models.checkpoint import KINDS, CheckpointError, load_checkpoint
    from services.models.store import ModelStore
    from services.models.train import TrainConfig, train

    if kind not in KINDS:
        raise fail(f"unknown model kind {kind!r}; known: {', '.join(KINDS)}", 2)
    if dagger and kind != "control":
        raise fail("--dagger trains the control module: `slr train control --dagger N`", 2)
    table = BUILTIN_TABLES.get(remapping)
    if table is None:
        raise fail(f"unknown remapping {remapping!r}; known: {', '.join(BUILTIN_TABLES)}", 2)
    settings = load_settings()
    store = ModelStore.default(settings.data_dir, settings.shipped_models)
    target = out or store.path(kind, remapping)
    try:
        config = TrainConfig(
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            patience=patience,
            seed=seed,
            device=device,
            max_train=max_train,
            commands=kind == "control" if commands is None else commands,
        )
        encoder = None
        if kind == "control":
            encoder = (
                load_checkpoint(perception) if perception else store.load("perception", remapping)
            )
        with progress_bar(f"training {kind}", epochs) as (bar, task):

            def on_progress(epoch: int, step: int, info: dict) -> None:
                bar.update(
                    task,
                    completed=epoch + step / info["steps"],
                    description=f"training {kind} (epoch {epoch + 1}, loss {info['loss']:.4f})",
                )

            if dagger:
                checkpoint = train_with_dagger(
                    data, encoder, target, config, dagger, dagger_frames, seed, bar, task
                )
                console.print(render.dagger(checkpoint.provenance["dagger"]))
                console.print(
                    f"saved {target} (round {checkpoint.provenance['dagger']['kept_round']})"
                )
                return
            checkpoint, history = train(kind, data, target, config, table, encoder, on_progress)
    except (DatasetError, CheckpointError, ValueError) as err:
        raise fail(str(err), 2) from None
    metrics = {k: v for k, v in checkpoint.metrics.items() if k != "iou"}
    console.print(
        f"saved {target} (best epoch {history.best_epoch + 1} of "
        f"{len(history.val_loss)}, {history.samples_per_s:.0f} samples/s)"
    )
    for key, value in metrics.items():
        console.print(f"  {key}: {value:.5g}" if isinstance(value, float) else f"  {key}: {value}")


def train_with_dagger(
    data: Path,
    perception: Checkpoint,
    target: Path,
    config: TrainConfig,
    rounds: int,
    frames: int,
    seed: int,
    bar: Any,
    task: Any,
) -> Checkpoint:
    """`slr train control --dagger ROUNDS`: the bar counts rounds (training, driving)."""
    from services.driving.dagger import DaggerConfig, dagger

    bar.update(task, total=rounds + 1, completed=0, description="DAgger round 0: training")

    def on_event(kind: str, info: dict[str, Any]) -> None:
        if kind == "train":
            bar.update(task, description=f"DAgger round {info['round']}: training")
        elif kind == "drive":
            bar.update(
                task, completed=info["round"], description=f"DAgger round {info['round']}: driving"
            )

    checkpoint, _ = dagger(
        data,
        perception,
        target,
        DaggerConfig(rounds=rounds, frames_per_round=frames, seed=seed),
        config,
        on_event=on_event,
    )
    bar.update(task, completed=rounds + 1)
    return checkpoint
