"""Table II: for a remapping, perception trained with all 13 labels and with the remapped set
on the same data and seeds, control trained on each one's latents; train/val/test MSE of control,
perception quality and the closed loop, mean and std over seeds, and the paired difference
remapped minus all labels with its 95% interval and a verdict per metric."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from services.core.datasets import dataset_labelling, require_split
from services.core.labels import IDENTITY, RemappingTable
from services.core.progress import Progress, within
from services.driving.closed_loop import PipelinePolicy
from services.driving.drive import DriveSpec, drive_in_process
from services.models.cache import Cluster, ModelCache, TrainJob
from services.models.checkpoint import Checkpoint, load_checkpoint
from services.models.store import ModelStore
from services.models.train import TrainConfig, load_split, squared_errors
from services.studies.data import Caches, preset_data
from services.studies.presets import PRESETS, PresetName
from services.studies.requests import ComparisonRequest
from services.studies.results import (
    ClosedLoopMeans,
    ClosedLoopSpread,
    ComparisonResult,
    ComparisonRow,
    DifferenceFromAllLabels,
    DifferenceFromUniform,
    ImportanceWeighting,
)
from services.studies.stats import paired_difference

ROW_METRICS = ("train_mse", "val_mse", "test_mse", "pixel_accuracy", "miou")
DRIVE_METRICS = ("time_in_lane", "rms_lateral_m", "lane_departures", "offroad_events")
MSE_SPLITS = {"train_mse": "train", "val_mse": "val", "test_mse": "test"}
# How much worse the remapped model may be and still count as not degraded, per metric:
# (direction in which a metric is better, tolerance, whether the tolerance is relative to the
# all-labels value). A verdict of "no measurable degradation" needs the 95% interval of the
# paired difference to include zero and its worse end to lie within the tolerance.
TOLERANCES: dict[str, tuple[int, float, bool]] = {
    "train_mse": (-1, 0.10, True),
    "val_mse": (-1, 0.10, True),
    "test_mse": (-1, 0.10, True),
    "time_in_lane": (+1, 0.05, False),
    "rms_lateral_m": (-1, 0.10, False),
    "lane_departures": (-1, 1.0, False),
    "offroad_events": (-1, 1.0, False),
}
MODELS = ("all_labels", "remapped")
IMPORTANCE = "remapped_importance"  # the remapped perception with importance-weighted loss


def importance_weights(increases: dict[str, float], table: RemappingTable) -> tuple[float, ...]:
    """A cross-entropy weight per class of `table` from label removal's measured importance
    (`increases`: each label's MSE increase, after Chen et al. 2017): a class's importance is
    the sum of its labels' increases (those above zero), and its weight is half uniform, half
    its share of that importance times the class count, so the weights average 1 and no class
    drops out of the loss."""
    increase = {label: max(value, 0.0) for label, value in increases.items()}
    targets = table.target_labels.names
    importance = np.array(
        [sum(increase[s] for s, t in table.mapping if t == target) for target in targets]
    )
    k = len(targets)
    share = importance / importance.sum() if importance.sum() > 0 else np.full(k, 1 / k)
    # to three figures: the weights enter the models' cache keys, which the last bits of a
    # measured MSE (another thread count or torch build) must not change
    return tuple(float(f"{w:.3g}") for w in 0.5 + 0.5 * k * share)


def pipeline_job(
    preset: PresetName,
    seed: int,
    labels: RemappingTable,
    data: Path,
    class_weights: tuple[float, ...] | None = None,
) -> TrainJob:
    """The control model of one pipeline, carrying the perception job whose latents it
    reads."""
    epochs = PRESETS[preset]
    perception = TrainJob(
        "perception",
        data,
        TrainConfig(epochs=epochs.perception_epochs, seed=seed, class_weights=class_weights),
        labels,
    )
    return TrainJob(
        "control",
        data,
        TrainConfig(epochs=epochs.control_epochs, seed=seed, patience=5, commands=True),
        labels,
        perception=perception,
    )


def comparison_jobs(request: ComparisonRequest, table: RemappingTable, data: Path):
    """(seed, model name, control job) for every seed and both label sets."""
    return [
        (seed, name, pipeline_job(request.preset, seed, labels, data))
        for seed in request.training_seeds()
        for name, labels in zip(MODELS, (IDENTITY, table), strict=True)
    ]


def drive_pipeline(
    perception: Checkpoint, control: Checkpoint, seed: int, km: float, drive_dir: Path
) -> dict[str, Any]:
    """The closed loop of one pipeline on Town02 in a test weather, in this process: its two
    checkpoints in a model store of their own, run by the services' own runtimes, frame N
    steering tick N as the lockstep loop over the bus does (the same metrics; tested)."""
    store = ModelStore(drive_dir / "models")
    for checkpoint in (perception, control):
        target = store.path(checkpoint.kind, checkpoint.remapping.name)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(checkpoint.path, target)
    spec = DriveSpec(km=km, seed=seed, remapping=control.remapping.name)
    return drive_in_process(spec, PipelinePolicy(store, spec.remapping))


@dataclass(frozen=True)
class PipelineDrive:
    """One closed-loop drive of a trained pipeline (what `drive_pipeline` takes)."""

    name: str  # what the pipeline is trained on, for progress
    perception: Checkpoint
    control: Checkpoint
    seed: int
    km: float
    folder: Path  # the drive's model store, here


def drive_pipelines(
    drives: Sequence[PipelineDrive], cluster: Cluster | None, progress: Progress
) -> list[dict[str, Any]]:
    """Each drive's closed-loop metrics, in order: one after another here, or all at once as
    Ray tasks on `cluster`, each pipeline's checkpoints through its object store once."""
    if cluster is None:
        out = []
        for k, drive in enumerate(drives):
            progress(k / len(drives), f"{drive.name}: seed {drive.seed} closed loop")
            out.append(
                drive_pipeline(drive.perception, drive.control, drive.seed, drive.km, drive.folder)
            )
        return out
    shipped: dict[Path, Any] = {}
    calls = []
    for drive in drives:
        for checkpoint in (drive.perception, drive.control):
            if checkpoint.path not in shipped:
                shipped[checkpoint.path] = cluster.put(checkpoint.path.read_bytes())
        pair = [shipped[drive.perception.path], shipped[drive.control.path]]
        calls.append((pair, drive.seed, drive.km))
    results: list[dict[str, Any]] = [{} for _ in drives]

    def said(done: int) -> None:
        progress(
            done / len(drives), f"drove {done} of {len(drives)} pipelines on {cluster.address}"
        )

    cluster.run(drive_pipeline_on_node, calls, results.__setitem__, said)
    return results


def drive_pipeline_on_node(pair: list[Any], seed: int, km: float) -> dict[str, Any]:
    """A Ray task: `drive_pipeline` of the perception and control checkpoints (object
    references to their bytes), written into a folder of the task's own; one torch thread, as
    each task has one CPU."""
    import ray
    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        checkpoints = []
        for name, ref in zip(("perception", "control"), pair, strict=True):
            (root / f"{name}.safetensors").write_bytes(ray.get(ref))
            checkpoints.append(load_checkpoint(root / f"{name}.safetensors"))
        return drive_pipeline(*checkpoints, seed, km, root / "drive")


def run_comparison(
    request: ComparisonRequest,
    table: RemappingTable,
    data: Path | None,
    workdir: Path,
    progress: Progress,
    caches: Caches,
) -> ComparisonResult:
    """Table II for `table` on `data` (default: the preset's simulated CoRL2017 split); models
    come from `caches` and train there when missing."""
    with caches.models.kept_workers():  # one pool for every round of training
        preset = PRESETS[request.preset]
        workdir.mkdir(parents=True, exist_ok=True)
        if data is None:
            data = preset_data(request.preset, request.seed, caches, within(progress, 0, 0.1))
        require_split(data, "test")
        cache = caches.models
        jobs = comparison_jobs(request, table, data)
        seeds = request.training_seeds()
        weighting = None
        if request.loss_weights == "importance":
            weighting = measured_importance(
                request, table, data, cache, within(progress, 0.1, 0.25)
            )
            weights = tuple(weighting.weights.values())
            jobs += [
                (seed, IMPORTANCE, pipeline_job(request.preset, seed, table, data, weights))
                for seed in seeds
            ]
        trained = cache.ensure([job for _, _, job in jobs], within(progress, 0.25, 0.7))
        names = list(dict.fromkeys(name for _, name, _ in jobs))
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
        errors: dict[str, dict[str, list[np.ndarray]]] = {
            name: {key: [] for key in MSE_SPLITS} for name in names
        }
        models, drives, mses = [], [], []
        for seed, name, job in jobs:
            perception, control = cache.fetch(job.perception), cache.fetch(job)
            models += [perception.path.stem, control.path.stem]
            for key, split in MSE_SPLITS.items():
                errors[name][key].append(squared_errors(control, data, split, perception))
            mses.append({key: float(errors[name][key][-1].mean()) for key in MSE_SPLITS})
            folder = workdir / f"seed{seed}-{name}"
            drives.append(PipelineDrive(name, perception, control, seed, preset.km, folder))
        driven = drive_pipelines(drives, caches.cluster, within(progress, 0.7, 1.0))
        for (_, name, _), drive, mse, closed_loop in zip(jobs, drives, mses, driven, strict=True):
            runs[name].append(
                {
                    **mse,
                    "pixel_accuracy": drive.perception.metrics["pixel_accuracy"],
                    "miou": drive.perception.metrics["miou"],
                    "iou": drive.perception.metrics["iou"],
                    "closed_loop": closed_loop,
                }
            )
        rows = [
            summarise(name, "identity" if name == "all_labels" else table.name, values)
            for name, values in runs.items()
        ]
        result = ComparisonResult(
            remapping=table.name,
            seeds=seeds,
            preset=request.preset,
            loss_weights=request.loss_weights,
            rows=rows,
            differences=[
                DifferenceFromAllLabels(metric=metric, all_labels=baseline, **found)
                for metric, baseline, found in differences(runs, errors, "remapped", "all_labels")
            ],
            models=models,
            trained=trained,
            labelling=dataset_labelling(data),
        )
        if weighting is not None:
            result.importance_weighting = weighting
            result.differences_importance = [
                DifferenceFromUniform(metric=metric, remapped=baseline, **found)
                for metric, baseline, found in differences(runs, errors, IMPORTANCE, "remapped")
            ]
        table_figure(result, workdir / "figure.png")
        progress(1.0, "done")
        return result


def verdict(metric: str, difference: float, ci: tuple[float, float] | None, baseline: float) -> str:
    """One line, by the rule of TOLERANCES."""
    better, tolerance, relative = TOLERANCES[metric]
    if relative:
        tolerance *= abs(baseline)
    if ci is None:
        return "one seed: no interval, no verdict"
    lo, hi = ci
    worse_end = hi if better < 0 else -lo  # how much worse, at the interval's worse end
    if lo <= 0 <= hi:
        if worse_end <= tolerance:
            return f"no measurable degradation (within {tolerance:.3g})"
        return f"inconclusive: the interval reaches {worse_end:.3g} worse, beyond {tolerance:.3g}"
    degraded = (lo > 0) == (better < 0)
    return "degraded" if degraded else "improved"


def measured_importance(
    request: ComparisonRequest,
    table: RemappingTable,
    data: Path,
    cache: ModelCache,
    progress: Progress,
) -> ImportanceWeighting:
    """Label removal on the validation split with the comparison's preset and seeds (the
    label removal study's models), and the loss weight it gives each class of `table`."""
    from services.studies.requests import StudyRequest
    from services.studies.studies import removal_study, study_jobs

    study = StudyRequest(
        kind="label_removal", preset=request.preset, seed=request.seed, seeds=request.seeds
    )
    jobs = study_jobs(study, data)
    cache.ensure(jobs, progress)
    val = load_split(data, "val", needs_semantic=True)
    removal = removal_study([cache.fetch(job) for job in jobs], val, None)
    increase = {row.label: row.increase for row in removal.labels}
    weights = importance_weights(increase, table)
    return ImportanceWeighting(
        weights=dict(zip(table.target_labels.names, weights, strict=True)),
        increase=increase,
        rule="label removal's MSE increase on the validation split, summed over each "
        "class's labels (those above zero); weight = 0.5 + 0.5 x classes x the class's share",
    )


def differences(
    runs: dict[str, list[dict[str, Any]]],
    errors: dict[str, dict[str, list[np.ndarray]]],
    treated_name: str,
    control_name: str,
) -> list[tuple[str, float, dict[str, Any]]]:
    """`treated_name` minus `control_name`, paired by seed (and, for the MSEs, by frame): per
    metric, its name, the control's mean and the difference's fields (`difference`, `ci`,
    `verdict`)."""
    out = []
    for metric in (*MSE_SPLITS, *DRIVE_METRICS):
        if metric in MSE_SPLITS:
            treated = np.stack(errors[treated_name][metric])
            control = np.stack(errors[control_name][metric])
            found = paired_difference(treated, control, by_frame=True)
            baseline = float(control.mean())
        else:
            treated = np.array([r["closed_loop"][metric] for r in runs[treated_name]])
            control = np.array([r["closed_loop"][metric] for r in runs[control_name]])
            found = paired_difference(treated, control, by_frame=False)
            baseline = float(control.mean())
        verdict_ = verdict(metric, found.difference, found.ci, baseline)
        out.append((metric, baseline, dict(found) | {"verdict": verdict_}))
    return out


def summarise(model: str, remapping: str, values: list[dict[str, Any]]) -> ComparisonRow:
    """One row of Table II from each seed's measurements (`values`: per seed, the MSEs, the
    perception metrics and the closed loop's summary)."""
    row: dict[str, Any] = {"model": model, "remapping": remapping}
    for key in ROW_METRICS:
        numbers = [v[key] for v in values if v[key] is not None]
        row[key] = float(np.mean(numbers)) if numbers else None
        row[f"{key}_std"] = float(np.std(numbers)) if len(numbers) > 1 else None
    row["iou"] = {
        label: float(np.mean(found))
        if (found := [v["iou"][label] for v in values if v["iou"][label] is not None])
        else None
        for label in values[0]["iou"]
    }
    means = {key: float(np.mean([v["closed_loop"][key] for v in values])) for key in DRIVE_METRICS}
    row["closed_loop"] = ClosedLoopMeans(
        **means, distance_km=float(np.sum([v["closed_loop"]["distance_km"] for v in values]))
    )
    row["closed_loop_std"] = ClosedLoopSpread(
        **{
            key: float(np.std([v["closed_loop"][key] for v in values])) if len(values) > 1 else None
            for key in DRIVE_METRICS
        }
    )
    return ComparisonRow(**row)


def table_figure(result: ComparisonResult, path: Path) -> None:
    """Table II as a picture: control MSE (1e-3) per split, perception mIoU, closed loop; with
    importance weighting also each class's IoU under uniform and weighted loss, its weight
    beneath it."""
    header = ["model", "train", "val", "test", "mIoU", "in lane", "RMS lat. m"]
    cells = []
    for row in result.rows:

        def mse(value: float | None) -> str:
            return "-" if value is None else f"{value * 1e3:.2f}"

        cells.append(
            [
                row.model,
                mse(row.train_mse),
                mse(row.val_mse),
                mse(row.test_mse),
                f"{row.miou:.2f}",
                f"{row.closed_loop.time_in_lane:.0%}",
                f"{row.closed_loop.rms_lateral_m:.2f}",
            ]
        )
    weighting = result.importance_weighting
    height = 0.8 + 0.3 * len(cells)
    fig = Figure(figsize=(8, height + (3.2 if weighting else 0)))
    axes = fig.subplots(
        2 if weighting else 1, 1, height_ratios=[height, 3.2] if weighting else None, squeeze=False
    )
    ax = axes[0, 0]
    ax.axis("off")
    table = ax.table(cellText=cells, colLabels=header, loc="center")
    table.auto_set_font_size(False)  # else it shrinks to fit the longest model name
    table.set_fontsize(9)
    table.auto_set_column_width(list(range(len(header))))
    table.scale(1, 1.4)
    ax.set_title(
        f"Table II: control MSE (1e-3) with all labels vs {result.remapping}, "
        f"{len(result.seeds)} seed(s), preset {result.preset}",
        fontsize=9,
    )
    if weighting:
        class_iou_bars(axes[1, 0], result.rows[1:], weighting.weights)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def class_iou_bars(ax: Any, rows: list[ComparisonRow], weights: dict[str, float]) -> None:
    """Each class's validation IoU, one bar per row (uniform and weighted loss)."""
    classes = list(weights)
    x = np.arange(len(classes))
    width = 0.8 / len(rows)
    for k, row in enumerate(rows):
        iou = [np.nan if row.iou[c] is None else row.iou[c] for c in classes]
        ax.bar(x + (k - (len(rows) - 1) / 2) * width, iou, width, label=row.model)
    ax.set_xticks(x, [f"{c}\nweighted x{weights[c]:.2f}" for c in classes], fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("IoU (validation)")
    ax.set_title("perception per class: uniform against importance-weighted loss", fontsize=9)
    ax.legend(fontsize=8)
