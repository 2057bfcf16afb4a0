"""Commands that drive models closed loop: drive (the pipeline over Zenoh) and benchmark."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.cli import render
from services.cli.common import ClusterOption, connected_cluster, console, fail, load_settings
from services.cli.progress import progress_bar


def drive(
    km: Annotated[float, typer.Option(help="distance for each driver")] = 1.0,
    town: Annotated[str, typer.Option(help="town (CoRL2017 tests on Town02)")] = "Town02",
    weather: Annotated[str, typer.Option(help="weather id or name")] = "4",
    remapping: Annotated[str, typer.Option(help="label table of the models")] = "paper",
    seed: Annotated[int, typer.Option()] = 0,
    speed: Annotated[float, typer.Option(help="m/s")] = 6.0,
    policy: Annotated[
        str,
        typer.Option(
            help="pipeline (perception and control over Zenoh) or steering-semantic (Fig. 2's "
            "CNN on the simulator's true maps, in this process)"
        ),
    ] = "pipeline",
) -> None:
    """Closed loop: the learned pipeline over Zenoh (or the semantic CNN on true maps) drives,
    then the expert; both measured."""
    from services.driving.closed_loop import SemanticPolicy
    from services.driving.drive import DriveSpec, drive_expert, drive_in_process, drive_learned
    from services.models.checkpoint import CheckpointError
    from services.models.store import ModelStore
    from services.runtime.process import shutdown_event
    from services.simulator.weather import weather_by
    from services.stack.launcher import StartupError

    settings = load_settings()
    try:
        spec = DriveSpec(
            km=km,
            town=town,
            weather=weather_by(weather).id,
            seed=seed,
            speed_mps=speed,
            remapping=remapping,
        )
    except ValueError as err:
        raise fail(str(err), 2) from None
    if policy not in ("pipeline", "steering-semantic"):
        raise fail(f"unknown policy {policy!r}; known: pipeline, steering-semantic", 2)
    stop = shutdown_event()
    log_lines: list[str] = []
    try:
        if policy == "steering-semantic":
            store = ModelStore.default(settings.data_dir, settings.shipped_models)
            semantic = SemanticPolicy(store.load("steering-semantic", remapping))
            learned = drive_in_process(spec, semantic)
        else:
            with progress_bar("learned pipeline driving", round(km * 1000)) as (bar, task):
                learned = drive_learned(
                    spec,
                    settings,
                    log_lines.append,
                    progress=lambda d: bar.update(task, completed=min(d * 1000, km * 1000)),
                    stop=stop,
                )
    except StartupError as err:
        raise fail(str(err)) from None
    except CheckpointError as err:
        raise fail(str(err), 2) from None
    expert = drive_expert(spec)
    learned_column = "learned (over Zenoh)" if policy == "pipeline" else "semantic CNN (true maps)"
    console.print(render.drive(spec, learned_column, learned, expert))


DEFAULT_POLICIES = ["expert", "steering-semantic:identity", "pipeline:paper", "pipeline:identity"]


def benchmark(
    policy: Annotated[
        list[str] | None,
        typer.Option(
            help="expert, steering-semantic:<remapping> or pipeline:<remapping> (repeatable; "
            "default: expert, the semantic CNN on true maps, the pipeline of paper and identity)"
        ),
    ] = None,
    models: Annotated[
        list[Path] | None,
        typer.Option(
            help="a model folder, one per training seed (repeatable; default: the model store)"
        ),
    ] = None,
    suite: Annotated[
        str,
        typer.Option(
            help="routes (seeded drives of --distance m, a route failed by a lane departure) or "
            "corl2017 (CoRL2017's straight, one-turn and navigation tasks: start and goal pairs, "
            "time limits and CARLA's infraction rules)"
        ),
    ] = "routes",
    routes: Annotated[
        int,
        typer.Option(help="routes per weather (corl2017: start and goal pairs per task)", min=1),
    ] = 25,
    distance: Annotated[
        float | None, typer.Option(help="metres per route (routes suite; default 300)")
    ] = None,
    town: Annotated[str, typer.Option(help="town (CoRL2017 tests on Town02)")] = "Town02",
    weather: Annotated[str, typer.Option(help="weather ids or names")] = "4,14",
    seed: Annotated[int, typer.Option(help="route seed: same seed, same routes")] = 0,
    workers: Annotated[int, typer.Option(help="processes driving routes", min=1)] = 2,
    cluster: ClusterOption = None,
    out: Annotated[Path, typer.Option(help="folder for benchmark.json, .md and .png")] = Path(
        "benchmark"
    ),
) -> None:
    """CoRL2017-style benchmark: every policy drives the same seeded routes closed loop."""
    from services.driving import benchmark as routes_suite
    from services.driving import corl2017
    from services.models.checkpoint import CheckpointError
    from services.models.store import SHIPPED
    from services.simulator.town import check_town_name
    from services.simulator.weather import weather_by

    settings = load_settings()
    try:
        check_town_name(town)
        weathers = tuple(weather_by(w.strip()).id for w in weather.split(",") if w.strip())
        if suite == "routes":
            spec = routes_suite.BenchmarkSpec(routes, distance or 300.0, town, weathers, seed)
            run, write_report = routes_suite.run_benchmark, routes_suite.write_report
        elif suite == "corl2017":
            if distance is not None:
                raise ValueError(
                    "--distance is the routes suite's: corl2017's routes run from a start to a "
                    "goal the planner joins"
                )
            spec = corl2017.Corl2017Spec(routes=routes, town=town, weathers=weathers, seed=seed)
            run, write_report = corl2017.run_corl2017, corl2017.write_report
        else:
            raise ValueError(f"unknown suite {suite!r}; known: routes, corl2017")
    except ValueError as err:
        raise fail(str(err), 2) from None
    if models:
        missing = [str(m) for m in models if not m.is_dir()]
        if missing:
            raise fail(f"no such model folder: {', '.join(missing)}", 2)
        roots = [[m] for m in models]
    else:
        store = [settings.data_dir / "models", *([SHIPPED] if settings.shipped_models else [])]
        roots = [store]
    names = policy or DEFAULT_POLICIES
    remote = connected_cluster(cluster)
    with progress_bar("benchmark", None) as (bar, task):
        try:
            result = run(
                spec,
                names,
                roots,
                workers,
                lambda done, total: bar.update(task, completed=done, total=total),
                remote,
            )
        except (CheckpointError, ValueError) as err:
            raise fail(str(err), 2) from None
    paths = write_report(result, out)
    console.print(paths["markdown"].read_text())
    console.print(f"wrote {', '.join(str(p) for p in paths.values())}")
