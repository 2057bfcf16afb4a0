"""The study commands, each run in this process: study, compare (Table II), search,
reproduce and fidelity."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.cli import render
from services.cli.common import (
    ClusterOption,
    connected_cluster,
    console,
    errors,
    fail,
    load_settings,
    print_all,
    spec_errors,
)
from services.cli.progress import progress_bar, with_percent_bar

if TYPE_CHECKING:
    from services.studies.data import Caches

PresetOption = Annotated[str, typer.Option(help="smoke, default or paper")]
SeedOption = Annotated[int, typer.Option(help="data seed and first training seed")]
SeedsOption = Annotated[int | None, typer.Option(help="training seeds (default: the preset's)")]
STUDY_KINDS = {
    "label-removal": ("label_removal", "zero"),
    "camouflage": ("label_removal", "camouflage"),
    "gradcam": ("gradcam", "zero"),
    "retrain": ("retrain", "zero"),
    "retrain-camouflage": ("retrain", "camouflage"),
}


def command_caches(cluster: str | None) -> Caches:
    """The caches of the settings' data directory; with a cluster (the option, else
    SLR_CLUSTER) missing models train there, and a cluster that is not there stops the command
    before any work."""
    from services.studies.data import Caches

    return Caches.of(load_settings().data_dir, connected_cluster(cluster))


def preset_dataset(preset: str, seed: int, caches: Caches) -> Path:
    """The preset's simulated data (from the dataset cache once simulated), under a bar."""
    from services.studies.data import preset_data

    return with_percent_bar("simulating", lambda p: preset_data(preset, seed, caches, p))


def study(
    kind: Annotated[
        str,
        typer.Argument(help="label-removal | camouflage | gradcam | retrain | retrain-camouflage"),
    ],
    preset: PresetOption = "smoke",
    data: Annotated[
        Path | None, typer.Option(help="dataset (default: simulate the preset)")
    ] = None,
    out: Annotated[Path, typer.Option(help="folder for result.json and figure.png")] = Path(
        "study"
    ),
    seed: SeedOption = 0,
    seeds: SeedsOption = None,
    split: Annotated[str, typer.Option(help="frames measured on: test or val")] = "test",
    cluster: ClusterOption = None,
) -> None:
    """Run one sensitivity study in this process (models from the cache, trained when
    missing); prints what it will train, then the labels ranked with their 95% intervals."""

    from services.core.datasets import require_split
    from services.studies.requests import StudyRequest
    from services.studies.studies import run_study, study_jobs

    if kind not in STUDY_KINDS:
        raise fail(f"unknown study {kind!r}; known: {', '.join(STUDY_KINDS)}", 2)
    if data is not None and not data.exists():
        raise fail(f"no dataset at {data}", 2)
    study_kind, perturbation = STUDY_KINDS[kind]
    with spec_errors():
        request = StudyRequest(
            kind=study_kind,
            perturbation=perturbation,
            preset=preset,
            seed=seed,
            seeds=seeds,
            split=split,
        )
        if data is not None:  # refused before anything trains
            require_split(data, request.split)
    caches = command_caches(cluster)
    data = data or preset_dataset(request.preset, request.seed, caches)
    cost = caches.models.cost(study_jobs(request, data))
    console.print(f"{kind}: {cost.describe()}")
    result = with_percent_bar(
        kind, lambda progress: run_study(request, data, out, progress, caches, cost)
    )
    (out / "result.json").write_text(result.model_dump_json(indent=2))
    print_all(render.study(kind, preset, result))
    console.print(f"figure: {out / 'figure.png'}")


def compare(
    remapping: Annotated[
        str, typer.Option(help="label table to compare with all labels")
    ] = "paper",
    preset: PresetOption = "smoke",
    seeds: Annotated[
        int | None, typer.Option(help="training seeds to average (default: the preset's)")
    ] = None,
    data: Annotated[Path | None, typer.Option(help="CoRL2017-split dataset")] = None,
    out: Annotated[Path, typer.Option(help="folder for result.json and figure.png")] = Path(
        "comparison"
    ),
    loss_weights: Annotated[
        str,
        typer.Option(
            help="importance: add the remapped perception trained with label removal's "
            "importance as its per-class loss weights"
        ),
    ] = "uniform",
    cluster: ClusterOption = None,
) -> None:
    """Table II in this process: all labels vs a remapping, control MSE and the closed loop."""

    from services.core.datasets import require_split
    from services.core.labels import BUILTIN_TABLES
    from services.studies.comparisons import comparison_jobs, run_comparison
    from services.studies.requests import ComparisonRequest

    table_ = BUILTIN_TABLES.get(remapping)
    if table_ is None:
        raise fail(f"unknown remapping {remapping!r}; known: {', '.join(BUILTIN_TABLES)}", 2)
    if data is not None and not data.exists():
        raise fail(f"no dataset at {data}", 2)
    with spec_errors():
        request = ComparisonRequest(
            remapping=remapping, preset=preset, seeds=seeds, loss_weights=loss_weights
        )
        if data is not None:  # Table II measures on the test split: refused before training
            require_split(data, "test")
    caches = command_caches(cluster)
    if data is None:
        data = preset_dataset(preset, request.seed, caches)
    jobs = [job for _, _, job in comparison_jobs(request, table_, data)]
    console.print(f"Table II: {caches.models.cost(jobs).describe()}")
    result = with_percent_bar(
        "Table II",
        lambda progress: run_comparison(request, table_, data, out, progress, caches),
    )
    (out / "result.json").write_text(result.model_dump_json(indent=2))
    print_all(render.comparison(remapping, preset, result))
    console.print(f"figure: {out / 'figure.png'}")


def search(
    preset: PresetOption = "smoke",
    data: Annotated[
        Path | None, typer.Option(help="CoRL2017-split dataset (default: simulate the preset)")
    ] = None,
    out: Annotated[Path, typer.Option(help="folder for result.json, figure.png, tables/")] = Path(
        "search"
    ),
    seed: SeedOption = 0,
    seeds: SeedsOption = None,
    tolerance: Annotated[
        float, typer.Option(help="how much higher than all labels' the chosen val MSE may be")
    ] = 0.05,
    top_k: Annotated[
        int | None, typer.Option(help="merges trained per step (default: the preset's)")
    ] = None,
    drive: Annotated[
        bool, typer.Option(help="drive all labels, the chosen table and the paper's on Town02")
    ] = True,
    save: Annotated[
        str | None,
        typer.Option(help="save the chosen table as a remapping of this name (analysis store)"),
    ] = None,
    cluster: ClusterOption = None,
) -> None:
    """The smallest label set that still drives: greedy merges from 13 labels down to 2, each
    scored by the retrained semantic steering CNN. Prints what it will train first; writes
    every step's table to tables/ (ready for PUT /remappings/{name})."""
    import json

    from services.analysis.store import Store
    from services.core.datasets import require_split
    from services.core.labels import BUILTIN_TABLES, TABLE_NAME_PATTERN, RemappingTable
    from services.studies.requests import SearchRequest
    from services.studies.search import run_search, search_cost

    if data is not None and not data.exists():
        raise fail(f"no dataset at {data}", 2)
    if save is not None and not TABLE_NAME_PATTERN.match(save):
        raise fail(f"--save {save!r}: a table name is 1-64 letters, digits, '_', '-' or '.'", 2)
    if save in BUILTIN_TABLES:  # refused now, not after hours of search
        raise fail(f"--save {save!r}: {', '.join(BUILTIN_TABLES)} are built in and fixed", 2)
    with spec_errors():
        request = SearchRequest(
            preset=preset, seed=seed, seeds=seeds, tolerance=tolerance, top_k=top_k, drive=drive
        )
        if data is not None:  # refused before anything trains
            require_split(data, "test")
    settings = load_settings()
    caches = command_caches(cluster)
    data = data or preset_dataset(request.preset, request.seed, caches)
    cost = search_cost(request, data, caches.models)
    console.print(f"search: {cost}")
    result = with_percent_bar(
        "search",
        lambda progress: run_search(request, data, out, progress, caches, cost),
    )
    (out / "result.json").write_text(result.model_dump_json(indent=2))
    (out / "tables").mkdir(exist_ok=True)
    for step in result.steps:
        path = out / "tables" / f"{step.classes}_classes.json"
        path.write_text(json.dumps({"mapping": step.mapping}, indent=1))
    print_all(render.search(preset, result))
    chosen = result.chosen_step()
    if save is not None:
        store = Store(settings.data_dir / "analysis.sqlite")
        store.put_table(RemappingTable.from_mapping(save, chosen.mapping))
        store.close()
        console.print(f"saved the chosen table as remapping {save!r}")
    console.print(f"figure: {out / 'figure.png'}; every step's table: {out / 'tables'}")


def reproduce_command(
    preset: Annotated[str, typer.Option(help="smoke (a few minutes), default, paper")] = "smoke",
    part: Annotated[
        str,
        typer.Option(
            help="paper: Fig. 3 and 4, camouflage, the paint check, Table II; beyond: remove "
            "and retrain, the label-set search, importance-weighted perception; all: both"
        ),
    ] = "paper",
    out: Annotated[Path, typer.Option(help="folder for report.md, results.json, figures")] = Path(
        "reproduction"
    ),
    seed: SeedOption = 0,
    seeds: Annotated[
        int | None, typer.Option(help="training seeds (default: the preset's)", min=1, max=10)
    ] = None,
    cluster: ClusterOption = None,
) -> None:
    """The paper's studies, Table II and the closed loop (or what goes beyond them), over
    several training seeds with 95% intervals; says what it trains before it starts."""
    from services.studies.reproduce import reproduce
    from services.studies.requests import ReproductionRequest

    with spec_errors():
        request = ReproductionRequest(preset=preset, part=part, seed=seed, seeds=seeds)
    caches = command_caches(cluster)
    title = f"reproducing ({preset}, {part})"
    results = with_percent_bar(
        title,
        lambda progress: reproduce(
            request,
            out,
            caches,
            progress,
            lambda cost: errors.print(f"{title}: {cost.describe()}", markup=False),
        ),
    )
    console.print(
        f"wrote {out / 'report.md'} and {out / 'results.json'} in "
        f"{results.timings_s['total']:.0f} s"
    )


def fidelity(
    a: Annotated[Path, typer.Argument(help="a dataset (HDF5): simulated, recorded or imported")],
    b: Annotated[Path, typer.Argument(help="the dataset to compare it with")],
    out: Annotated[
        Path, typer.Option(help="folder for fidelity.json, fidelity.md, fidelity.png")
    ] = Path("fidelity"),
    size: Annotated[
        str | None, typer.Option(help="common frame WIDTHxHEIGHT (default: the smaller)")
    ] = None,
    mask_rows_below: Annotated[
        int | None, typer.Option(help="leave out rows N.. of the common frame (an ego hood)")
    ] = None,
    mask_hood: Annotated[
        bool, typer.Option(help="leave out None/Vehicles pixels joined to the bottom edge")
    ] = False,
) -> None:
    """Compare the label statistics of two datasets of any size and source."""
    from services.core.collect_spec import parse_size
    from services.core.datasets import DatasetError
    from services.studies.fidelity import FidelityError
    from services.studies.fidelity import fidelity as compare_fidelity

    for path in (a, b):
        if not path.is_file():
            raise fail(f"no dataset at {path}", 2)
    try:
        common = parse_size(size) if size else None
        with progress_bar("reading labels", None) as (bar, task):
            result = compare_fidelity(
                a,
                b,
                out,
                size=common,
                mask_rows_below=mask_rows_below,
                mask_hood=mask_hood,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
            )
    except (DatasetError, FidelityError, ValueError) as err:
        raise fail(str(err), 2) from None
    print_all(render.fidelity(result))
    console.print(f"wrote {out / 'fidelity.md'}, fidelity.json and fidelity.png")
