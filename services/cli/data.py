"""Commands that make datasets: simulate, record over the bus, import real CARLA data."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from services.cli.common import console, fail, load_settings, spec_errors, tool_bus
from services.cli.progress import progress_bar


def simulate(
    frames: Annotated[
        int, typer.Option(help="frames to write (Town01 frames with --split)")
    ] = 1000,
    seed: Annotated[int, typer.Option(help="seed: same seed, same dataset")] = 0,
    town: Annotated[str, typer.Option(help="Town01, Town02 or procedural:<seed>")] = "Town01",
    weather: Annotated[str, typer.Option(help="weather ids or names, e.g. 1,3,6,8")] = "1",
    out: Annotated[Path, typer.Option(help="HDF5 file to write")] = Path("dataset.h5"),
    preview: Annotated[Path | None, typer.Option(help="also write a Fig. 1 style PNG")] = None,
    noise: Annotated[float, typer.Option(help="fraction of episodes with steering noise")] = 0.2,
    offset_share: Annotated[
        float,
        typer.Option(
            help="fraction of frames seen from beside the car (up to 1 m and 15 degrees off), "
            "labelled with the expert's steer from there"
        ),
    ] = 0.5,
    episode_frames: Annotated[int, typer.Option(help="frames per episode")] = 200,
    frame_stride: Annotated[
        int, typer.Option(help="simulation ticks from one recorded frame to the next")
    ] = 3,
    size: Annotated[str, typer.Option(help="camera WIDTHxHEIGHT, 200x88 .. 800x600")] = "200x88",
    speed: Annotated[float, typer.Option(help="ego speed, m/s")] = 6.0,
    paint: Annotated[
        str, typer.Option(help="road paint: carla08 (double solid centre line) or carla09")
    ] = "carla08",
    camera: Annotated[
        str, typer.Option(help="corl2017 (CIL's crop), pinhole, or auto: corl2017 at 200x88")
    ] = "auto",
    split: Annotated[
        str | None,
        typer.Option(help="corl2017: Town01 train/val (training weathers) + Town02 test"),
    ] = None,
    test_frames: Annotated[
        int | None, typer.Option(help="with --split corl2017: Town02 frames (default frames/4)")
    ] = None,
) -> None:
    """Drive episodes in the embedded simulator and write them to an HDF5 dataset."""
    from services.core.collect_spec import CollectSpec
    from services.core.datasets import DatasetError
    from services.simulator.collect import corl2017_specs, write_dataset

    common = dict(
        noise=noise,
        offset_share=offset_share,
        episode_frames=episode_frames,
        frame_stride=frame_stride,
        size=size,
        speed_mps=speed,
        paint=paint,
        camera=camera,
    )
    with spec_errors():
        if split is None:
            specs = [CollectSpec(frames=frames, seed=seed, town=town, weather=weather, **common)]
        elif split == "corl2017":
            specs = corl2017_specs(frames, test_frames or max(1, frames // 4), seed, **common)
        else:
            raise ValueError(f"unknown --split {split!r}; known: corl2017")
    started = time.monotonic()
    try:
        with progress_bar("simulating", sum(s.frames for s in specs)) as (bar, task):
            results = write_dataset(
                specs,
                out,
                source="slr simulate",
                split_rule=split or "",
                progress=lambda done, _total: bar.update(task, completed=done),
                snapshot_every=max(1, specs[0].frames // 3) if preview else 0,
            )
    except (FileNotFoundError, DatasetError) as err:
        raise fail(str(err), 2) from None
    took = time.monotonic() - started
    frames_done = sum(r.frames for r in results)
    console.print(
        f"wrote {frames_done} frames ({sum(r.episodes for r in results)} episodes, "
        f"{sum(r.noisy_episodes for r in results)} with noise) to {out} in "
        f"{took:.1f} s ({frames_done / took:.0f} frames/s)"
    )
    if preview:
        from services.simulator.preview import write_preview

        first = results[0]
        write_preview(
            preview, first.world.renderer, first.snapshots, title=f"{specs[0].town}, seed {seed}"
        )
        console.print(f"preview: {preview}")


def record_command(
    frames: Annotated[int, typer.Option(help="frames to record")] = 1000,
    out: Annotated[Path, typer.Option(help="HDF5 file to write")] = Path("recording.h5"),
    sim: Annotated[str | None, typer.Option(help="simulator id (default SLR_SIM_ID)")] = None,
    collect: Annotated[
        bool, typer.Option(help="ask the simulator for collection episodes (else: live stream)")
    ] = False,
    seed: Annotated[int | None, typer.Option(help="with --collect: episode seed")] = None,
    town: Annotated[str | None, typer.Option(help="with --collect: town")] = None,
    weather: Annotated[str | None, typer.Option(help="with --collect: weathers")] = None,
    noise: Annotated[float | None, typer.Option(help="with --collect: noisy fraction")] = None,
    episode_frames: Annotated[int | None, typer.Option(help="with --collect")] = None,
    frame_stride: Annotated[
        int | None, typer.Option(help="with --collect: ticks from one recorded frame to the next")
    ] = None,
    size: Annotated[str | None, typer.Option(help="with --collect: WIDTHxHEIGHT")] = None,
    paint: Annotated[str | None, typer.Option(help="with --collect: carla08 | carla09")] = None,
    camera: Annotated[
        str | None, typer.Option(help="with --collect: corl2017 | pinhole | auto")
    ] = None,
    timeout: Annotated[float, typer.Option(help="seconds to wait for a frame")] = 30.0,
) -> None:
    """Record frames from a running simulator over the bus; a sequence gap is an error."""
    from services.runtime.process import shutdown_event
    from services.simulator.record import RecordError, record

    settings = load_settings()
    sim = sim or settings.sim_id
    options = dict(
        seed=seed,
        town=town,
        weathers=weather,
        noise=noise,
        episode_frames=episode_frames,
        frame_stride=frame_stride,
        size=size,
        paint=paint,
        camera=camera,
    )
    chosen = {k: v for k, v in options.items() if v is not None}
    if chosen and not collect:
        raise fail(
            "--seed/--town/--weather/--noise/--episode-frames/--size/--paint/--camera need "
            "--collect",
            2,
        )
    spec = None
    if collect:
        from services.core.collect_spec import CollectSpec

        with spec_errors():
            spec = CollectSpec(frames=frames, **chosen)
    stop = shutdown_event()
    try:
        with (
            tool_bus(settings, "recorder", stop) as bus,
            progress_bar(f"recording {sim}", frames) as (bar, task),
        ):
            result = record(
                bus,
                sim,
                frames,
                out,
                collect_spec=spec,
                timeout_s=timeout,
                stop=stop,
                progress=lambda n: bar.update(task, completed=n),
            )
    except RecordError as err:
        raise fail(str(err)) from None
    start = f" from seq {result.first_seq}" if result.first_seq is not None else ""
    console.print(f"recorded {result.frames} frames{start} to {out}")


def import_command(
    kind: Annotated[str, typer.Argument(help="cil | collector | lyft")],
    source: Annotated[Path, typer.Argument(help="file or folder to convert")],
    out: Annotated[Path, typer.Option(help="HDF5 file to write")] = Path("imported.h5"),
    size: Annotated[str | None, typer.Option(help="resize to WIDTHxHEIGHT, e.g. 200x88")] = None,
) -> None:
    """Convert real CARLA data (CoRL2017 HDF5, data-collector episodes, Lyft) to a dataset."""
    from services.core.collect_spec import parse_size
    from services.core.importers import FORMATS, ImportFailed, import_dataset

    if kind not in FORMATS:
        raise fail(f"unknown format {kind!r}; known: {', '.join(FORMATS)}", 2)
    try:
        target = parse_size(size) if size else None
        with progress_bar(f"importing {kind}", None) as (bar, task):
            count = import_dataset(
                kind, source, out, target, progress=lambda n: bar.update(task, completed=n)
            )
    except (ImportFailed, ValueError) as err:
        raise fail(str(err), 2) from None
    console.print(f"imported {count} frames from {source} to {out}")
