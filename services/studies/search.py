"""The smallest label set that still drives: a greedy search over remappings. From the 13
labels, each step tries merging one remaining class into another, keeps the merge whose
retrained semantic steering CNN has the lowest validation MSE, and goes on down to 2 classes.
Every merge is pre-ranked by what label removal predicts for it (the current models with the
class's pixels folded into the other class: camouflage), and only the `top_k` most promising
train. Each step's table is scored on the test split with intervals; the smallest table whose
validation MSE stays within `tolerance` of all labels is the one chosen, and it and the paper's
Table I are also driven closed loop, beside all labels. Each finished step is recorded in the
work folder, so a search run again into the same folder goes on where it stopped."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from pydantic import ValidationError

from services.core.datasets import require_split, source_version
from services.core.files import atomic_write
from services.core.labels import IDENTITY, PAPER, RemappingTable
from services.core.progress import Progress, within
from services.models.cache import ModelCache, TrainJob, trained_where
from services.models.train import TrainConfig, load_split, squared_errors
from services.studies import label_removal
from services.studies.comparisons import PipelineDrive, drive_pipelines, pipeline_job
from services.studies.data import Caches, preset_data
from services.studies.dead import dead_seeds, seeds_named
from services.studies.label_removal import merge_candidates
from services.studies.presets import PRESETS
from services.studies.requests import SearchRequest
from services.studies.results import (
    ScoredTable,
    SearchResult,
    SearchStep,
    SeedDrive,
    StepRecord,
    TableDrive,
    TriedMerge,
)
from services.studies.stats import bootstrap, interval, paired_difference

DRIVE_METRICS = ("time_in_lane", "lane_departures", "offroad_events")


def search_jobs(request: SearchRequest, data: Path, table: RemappingTable) -> list[TrainJob]:
    """The semantic steering CNNs that score `table`, one per training seed (the all-label
    table's are the label removal study's)."""
    epochs = PRESETS[request.preset].study_epochs
    return [
        TrainJob(
            "steering-semantic", data, TrainConfig(epochs=epochs, seed=seed, patience=epochs), table
        )
        for seed in request.training_seeds()
    ]


def errors_of(cache: ModelCache, jobs: list[TrainJob], split: str) -> np.ndarray:
    """(seeds, frames) squared steering errors of the jobs' models on `split`."""
    return np.stack([squared_errors(cache.fetch(job), job.data, split) for job in jobs])


def mse_with_interval(errors: np.ndarray) -> tuple[float, tuple[float, float]]:
    """Mean squared error over seeds and frames, with its bootstrap 95% interval."""
    seeds, frames = errors.shape
    draws = bootstrap(lambda s, f: np.array([errors[s][:, f].mean()]), seeds, frames)[:, 0]
    lo, hi = interval(draws)
    return float(errors.mean()), (float(lo), float(hi))


def score(
    cache: ModelCache, jobs: list[TrainJob], all_labels: np.ndarray | None
) -> tuple[ScoredTable, np.ndarray]:
    """A table's validation and test MSE (with intervals), its test-MSE difference from the
    all-label table's (`all_labels`: their test errors; None: the all-label table itself, no
    difference) paired by seed and frame, and its own test errors."""
    val = errors_of(cache, jobs, "val")
    test = errors_of(cache, jobs, "test")
    test_mse, test_ci = mse_with_interval(test)
    increase, increase_ci = 0.0, (0.0, 0.0)
    if all_labels is not None:
        found = paired_difference(test, all_labels, by_frame=True)
        assert found.ci is not None  # paired by frame: always an interval
        increase, increase_ci = found.difference, found.ci
    scored = ScoredTable(
        val_mse=float(val.mean()),
        test_mse=test_mse,
        test_mse_ci=test_ci,
        test_increase=increase,
        test_increase_ci=increase_ci,
    )
    return scored, test


def step_record(
    table: RemappingTable, merge: tuple[str, str] | None, scored: ScoredTable, **step: Any
) -> StepRecord:
    """A table on the path as scored; `step`: the merges tried and the step's wall times."""
    return StepRecord(
        classes=len(table.target_labels),
        name=table.name,
        mapping=table.as_dict(),
        targets=table.target_labels.names,
        merge=merge,
        **dict(scored),
        **step,
    )


def run_search(
    request: SearchRequest,
    data: Path | None,
    workdir: Path,
    progress: Progress,
    caches: Caches,
    cost: str | None = None,
) -> SearchResult:
    """The greedy search of `request` on `data` (default: the preset's simulated data), its
    models from `caches`; `cost`: what the caller has already said it trains at most
    (measured here when not given)."""
    with caches.models.kept_workers():  # one pool for every round of training
        workdir.mkdir(parents=True, exist_ok=True)
        if data is None:
            data = preset_data(request.preset, request.seed, caches, within(progress, 0, 0.05))
        require_split(data, "test")
        cache = caches.models
        top_k = search_top_k(request)
        steps_total = len(IDENTITY.target_labels) - 2
        cost = cost or search_cost(request, data, cache)
        progress(0.05, cost)
        val = load_split(data, "val", needs_semantic=True)
        trained = 0

        jobs = search_jobs(request, data, IDENTITY)
        trained += cache.ensure(jobs, within(progress, 0.05, 0.1))
        scored, all_labels = score(cache, jobs, None)
        record = workdir / "path.json"
        key = path_key(cache, jobs, top_k)
        steps, not_gone_on_from = recorded_steps(record, key)
        if steps:
            progress(0.1, f"resuming after step {len(steps) - 1} of {steps_total} from {record}")
        else:
            if not_gone_on_from is not None:
                progress(0.1, f"{record}: {not_gone_on_from}: starting over")
            steps = [step_record(IDENTITY, None, scored)]
        table = RemappingTable.from_mapping(steps[-1].name, steps[-1].mapping)
        for k in range(len(steps) - 1, steps_total):
            lo, hi = 0.1 + 0.7 * k / steps_total, 0.1 + 0.7 * (k + 1) / steps_total
            classes = len(table.target_labels)
            ranking = f"step {k + 1} of {steps_total}: ranking merges of {classes} classes"
            progress(lo, ranking)
            started = time.monotonic()
            models = [cache.fetch(job) for job in search_jobs(request, data, table)]
            ranked = lo + 0.2 * (hi - lo)  # the part of the step's bar that ranking moves
            candidates = merge_candidates(
                models, table, val, cache, within(progress, lo, ranked, ranking)
            )
            ranked_s = time.monotonic() - started
            tried = candidates[:top_k]
            tables = [table.merged(*c.merge) for c in tried]
            step_jobs = [search_jobs(request, data, t) for t in tables]
            trained += cache.ensure(
                [j for js in step_jobs for j in js],
                within(progress, ranked, hi, f"step {k + 1} of {steps_total}"),
            )
            trained_merges = [
                TriedMerge(**dict(c), val_mse=float(errors_of(cache, js, "val").mean()))
                for c, js in zip(tried, step_jobs, strict=True)
            ]
            best = min(range(len(tried)), key=lambda i: trained_merges[i].val_mse)
            table = tables[best]
            scored, _ = score(cache, step_jobs[best], all_labels)
            steps.append(
                step_record(
                    table,
                    trained_merges[best].merge,
                    scored,
                    candidates=trained_merges,
                    candidates_ranked=len(candidates),
                    ranking_s=ranked_s,  # wall times of the run that took the step
                    training_s=time.monotonic() - started - ranked_s,
                )
            )
            # the record as before typing: a step without merges tried has no such fields
            recorded = [step.model_dump(mode="json", exclude_defaults=True) for step in steps]
            with atomic_write(record) as partial:
                partial.write_text(json.dumps({"key": key, "steps": recorded}, indent=1))

        paper_jobs = search_jobs(request, data, PAPER)
        trained += cache.ensure(paper_jobs, within(progress, 0.8, 0.85))
        paper_scored, _ = score(cache, paper_jobs, all_labels)
        seeds = request.training_seeds()

        def dead_checked(step: StepRecord) -> SearchStep:
            """A dead model is counted in the means: the reader is told."""
            table = RemappingTable.from_mapping(step.name, step.mapping)
            models = [cache.fetch(job) for job in search_jobs(request, data, table)]
            return SearchStep(**dict(step), dead_seeds=dead_seeds(models, seeds, val))

        path = [dead_checked(step) for step in steps]
        paper = dead_checked(step_record(PAPER, None, paper_scored))
        limit = path[0].val_mse * (1 + request.tolerance)
        chosen = min((s for s in path if s.val_mse <= limit), key=lambda s: s.classes)
        drives = None
        if request.drive:
            chosen_table = RemappingTable.from_mapping(chosen.name, chosen.mapping)
            # all labels first: the reference the other two drive against
            tables = {t.name: t for t in (IDENTITY, chosen_table, PAPER)}
            drives, pipelines = closed_loop(
                request, data, cache, list(tables.values()), workdir, within(progress, 0.85, 1.0)
            )
            trained += pipelines
        result = SearchResult(
            preset=request.preset,
            seeds=seeds,
            tolerance=request.tolerance,
            top_k=top_k,
            steps=path,
            chosen=chosen.classes,
            paper=paper,
            rule=f"chosen: the fewest classes whose validation MSE is within "
            f"{request.tolerance:.0%} of all labels' ({limit:.3e})",
            cost=cost,
            closed_loop=drives,
            trained=trained,
        )
        search_figure(result, workdir / "figure.png")
        progress(1.0, "done")
        return result


def path_key(cache: ModelCache, all_label_jobs: list[TrainJob], top_k: int) -> dict[str, Any]:
    """What the greedy path depends on: the all-label models (their ids hold the dataset, the
    seeds, the training recipe and code), the merges trained per step, and the ranking code."""
    return {
        "models": [cache.model_id(job) for job in all_label_jobs],
        "top_k": top_k,
        "ranking_code": source_version(Path(label_removal.__file__)),
    }


PATH_KEY_NAMES = {  # what each field of `path_key` stands for, as a reader is told
    "models": "other all-label models (another dataset, seeds, training code or device)",
    "top_k": "another number of merges trained a step",
    "ranking_code": "other ranking code",
}


def recorded_steps(record: Path, key: dict[str, Any]) -> tuple[list[StepRecord], str | None]:
    """The steps an earlier run of the same search recorded in `record`, and why a record that
    is there is not gone on from (None: there is none, or it is used): an interrupted search
    goes on from its last finished step instead of ranking and scoring again."""
    try:
        recorded = json.loads(record.read_text())
    except FileNotFoundError:
        return [], None
    except (OSError, ValueError):
        return [], "it is unreadable"
    if not isinstance(recorded, dict):
        return [], "it is unreadable"
    theirs = recorded.get("key")
    if theirs != key:
        differs = [
            PATH_KEY_NAMES[name]
            for name in key
            if not isinstance(theirs, dict) or theirs.get(name) != key[name]
        ]
        return [], f"it was recorded for {' and '.join(differs) or 'another search'}"
    try:
        return [StepRecord.model_validate(step) for step in recorded.get("steps") or []], None
    except ValidationError:
        return [], "its steps are in a shape this version does not read"


def search_top_k(request: SearchRequest) -> int:
    return request.top_k or PRESETS[request.preset].search_top_k


def search_cost(request: SearchRequest, data: Path, cache: ModelCache) -> str:
    """What the search trains at most, said before it starts: the models per step are known
    ahead; which of them the cache has is found as the path is."""
    seeds = len(request.training_seeds())
    steps = len(IDENTITY.target_labels) - 2
    each = cache.training_seconds(search_jobs(request, data, IDENTITY)[0])
    top_k = search_top_k(request)
    models = seeds * (2 + steps * top_k)
    pipelines = (
        f", then up to {3 * seeds} perception and control pairs driven" if request.drive else ""
    )
    return (
        f"up to {models} steering CNNs ({steps} steps x {top_k} merges x {seeds} seeds, "
        f"all labels and the paper's table), at most {models * each / 60:.0f} min of training "
        f"{trained_where(cache.cluster_address)}{pipelines}"
    )


def closed_loop(
    request: SearchRequest,
    data: Path,
    cache: ModelCache,
    tables: list[RemappingTable],
    workdir: Path,
    progress: Progress,
) -> tuple[list[TableDrive], int]:
    """Each table's pipeline (perception and control trained on it, every seed) driven on
    Town02 in a test weather, here or on the cache's cluster: time in lane, lane departures and
    off-road events per km; and how many models it trained."""
    seeds = request.training_seeds()
    jobs = {t.name: [pipeline_job(request.preset, s, t, data) for s in seeds] for t in tables}
    trained = cache.ensure([j for js in jobs.values() for j in js], within(progress, 0, 0.6))
    km = PRESETS[request.preset].km
    pipelines = [
        PipelineDrive(
            table.name,
            cache.fetch(job.perception),
            cache.fetch(job),
            seed,
            km,
            workdir / f"{table.name}-{seed}",
        )
        for table in tables
        for seed, job in zip(seeds, jobs[table.name], strict=True)
    ]
    driven = iter(drive_pipelines(pipelines, cache.cluster, within(progress, 0.6, 1.0)))
    out = []
    for table in tables:
        drives = []
        for _ in seeds:
            drive = next(driven)
            distance = max(drive["distance_km"], 1e-9)
            drives.append(
                SeedDrive(
                    time_in_lane=drive["time_in_lane"],
                    departures_per_km=drive["lane_departures"] / distance,
                    offroad_per_km=drive["offroad_events"] / distance,
                    distance_km=drive["distance_km"],
                )
            )
        out.append(
            TableDrive(
                table=table.name,
                classes=len(table.target_labels),
                time_in_lane=float(np.mean([d.time_in_lane for d in drives])),
                departures_per_km=float(np.mean([d.departures_per_km for d in drives])),
                offroad_per_km=float(np.mean([d.offroad_per_km for d in drives])),
                distance_km=float(np.sum([d.distance_km for d in drives])),
                per_seed=drives,
            )
        )
    return out, trained


def search_figure(result: SearchResult, path: Path) -> None:
    """Class count against test MSE (95% intervals) along the greedy path, the paper's
    Table I as a star, the chosen table circled."""
    steps = result.steps
    classes = np.array([s.classes for s in steps])
    mse = np.array([s.test_mse for s in steps])
    ci = np.array([s.test_mse_ci for s in steps]).T
    fig = Figure(figsize=(7, 3.8))
    ax = fig.subplots()
    ax.errorbar(
        classes, mse, yerr=np.abs(ci - mse), marker="o", capsize=3, label="greedy path (test)"
    )
    ax.plot(
        classes,
        [s.val_mse for s in steps],
        linestyle=":",
        color="grey",
        label="greedy path (validation, what it chose by)",
    )
    paper = result.paper
    ax.errorbar(
        paper.classes,
        paper.test_mse,
        yerr=np.abs(np.array(paper.test_mse_ci)[:, None] - paper.test_mse),
        marker="*",
        markersize=14,
        color="tab:red",
        capsize=3,
        linestyle="none",
        label="paper's Table I (test)",
    )
    chosen = result.chosen_step()
    ax.scatter(
        chosen.classes,
        chosen.test_mse,
        s=260,
        facecolor="none",
        edgecolor="tab:green",
        linewidth=2,
        label=f"chosen: {chosen.classes} classes (within {result.tolerance:.0%})",
        zorder=4,
    )
    for step in [*steps, paper]:
        if step.dead_seeds:
            ax.annotate(
                f"dead: {seeds_named(step.dead_seeds)}",
                (step.classes, step.test_mse),
                xytext=(8, -12) if step is paper else (8, 6),
                textcoords="offset points",
                fontsize=7,
                color="tab:red" if step is paper else "tab:blue",
            )
    ax.set_xlim(classes.max() + 0.5, classes.min() - 0.5)
    ax.set_xticks(classes)
    ax.set_xlabel("classes")
    ax.set_ylabel("steering MSE")
    ax.set_title(
        f"smallest label set: greedy merges, {len(result.seeds)} seed(s), "
        f"top {result.top_k} merges trained per step",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
