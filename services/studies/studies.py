"""Running a study end to end: data (simulated from the preset, or a stored dataset), the
models (one per training seed, from the model cache), the perturbation or attribution on the
held-out frames, the ranking with its bootstrap intervals, and the figures."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from services.core.datasets import dataset_labelling, require_split
from services.core.labels import CARLA_LABELS
from services.core.progress import Progress, within
from services.models.cache import TrainingCost, TrainJob
from services.models.checkpoint import Checkpoint
from services.models.train import Split, TrainConfig, load_split, rgb_tensor
from services.studies.data import Caches, preset_data
from services.studies.dead import dead_seeds
from services.studies.fig3 import fig3, pick_frames, sanity_check
from services.studies.gradcam import (
    empty_maps,
    gradcam_targets,
    label_heat_mass,
    signed_parts,
)
from services.studies.label_removal import DEFAULT_CAMOUFLAGE, removal_errors
from services.studies.presets import PRESETS
from services.studies.requests import StudyRequest
from services.studies.results import (
    EmptyMaps,
    FrameCounts,
    GradcamResult,
    GradcamRow,
    IncreaseSummary,
    LabelRemovalResult,
    Panel,
    RankedLabel,
    RemovalRow,
    RetrainResult,
    StudyCost,
    StudyModels,
    StudyResult,
    StudyRun,
)
from services.studies.retrain import (
    fold_targets,
    rank_figure,
    retrain_jobs,
    retrain_study,
)
from services.studies.stats import (
    bootstrap,
    increase_summary,
    interval,
    mean_kendall_tau,
    ranked_rows,
)

GRADCAM_BATCH = 32
SANITY_FRAMES = 64


def study_jobs(request: StudyRequest, data: Path) -> list[TrainJob]:
    """The models a study needs: one steering CNN per training seed; remove and retrain adds
    one per seed for each label it folds."""
    epochs = PRESETS[request.preset].study_epochs
    kind = "steering-rgb" if request.kind == "gradcam" else "steering-semantic"
    baseline = [
        TrainJob(kind, data, TrainConfig(epochs=epochs, seed=seed, patience=epochs))
        for seed in request.training_seeds()
    ]
    if request.kind == "retrain":
        return retrain_jobs(baseline, fold_targets(request.perturbation, request.camouflage))
    return baseline


def camouflage_of(request: StudyRequest) -> dict[str, str] | None:
    """The labels a camouflage study folds into others (None: zeroed)."""
    if request.perturbation != "camouflage":
        return None
    return {**DEFAULT_CAMOUFLAGE, **(request.camouflage or {})}


def run_study(
    request: StudyRequest,
    data: Path | None,
    workdir: Path,
    progress: Progress,
    caches: Caches,
    cost: TrainingCost | None = None,
) -> StudyResult:
    """The study of `request` on `data` (default: the preset's simulated data); models come
    from `caches` and train there when missing. `cost`: what the caller has already said it
    trains (measured here when not given)."""
    workdir.mkdir(parents=True, exist_ok=True)
    if data is None:
        data = preset_data(request.preset, request.seed, caches, within(progress, 0, 0.1))
    require_split(data, request.split)
    cache = caches.models
    jobs = study_jobs(request, data)
    seeds = request.training_seeds()
    cost = cost or cache.cost(jobs)
    progress(0.1, cost.describe())
    trained = cache.ensure(jobs, within(progress, 0.1, 0.8))
    models = [cache.fetch(job) for job in jobs]
    evaluation = load_split(data, request.split, needs_semantic=True)
    # where a dead model is told
    val = evaluation if request.split == "val" else load_split(data, "val", needs_semantic=True)
    progress(0.85, f"evaluating on {len(evaluation)} {request.split} frames")
    run = StudyRun(
        seeds=seeds,
        dead_seeds=dead_seeds(models[: len(seeds)], seeds, val),
        cost=StudyCost(models=cost.models, cached=cost.cached, estimated_s=cost.seconds),
        split=request.split,
        models=[m.path.stem for m in models],
        trained=trained,
        model=StudyModels(
            kind=jobs[0].kind,
            val_loss=[m.metrics["val_loss"] for m in models],
            frames=FrameCounts(
                train=models[0].provenance["split_frames"]["train"], eval=len(evaluation)
            ),
        ),
        labelling=dataset_labelling(data),
    )
    result: StudyResult
    if request.kind == "gradcam":
        result = gradcam_study(models, evaluation, workdir, run)
    else:
        removal = removal_study(models[: len(seeds)], evaluation, camouflage_of(request))
        if request.kind == "retrain":
            folds = fold_targets(request.perturbation, request.camouflage)
            n = len(seeds)  # models: all labels', then each folded label's, as retrain_jobs
            dead = {
                label: dead_seeds(models[n * (k + 1) : n * (k + 2)], seeds, val)
                for k, label in enumerate(folds)
            }
            result = retrain_study(
                models, n, folds, data, request.split, removal, dead, run, request.perturbation
            )
            rank_figure(result, workdir / "figure.png")
            retrain_bars(result, workdir / "bars.png")
        else:
            result = LabelRemovalResult(
                **dict(removal), **dict(run), perturbation=request.perturbation
            )
            removal_figure(result, workdir / "figure.png")
    progress(1.0, "done")
    return result


def removal_study(
    models: list[Checkpoint], evaluation: Split, camouflage: dict[str, str] | None
) -> IncreaseSummary:
    """Each label's MSE increase when removed (or camouflaged), over seeds and frames, with
    bootstrap intervals; important where the interval lies above zero."""
    errors = np.stack(
        [
            removal_errors(m.model, evaluation.semantic, evaluation.steer, camouflage=camouflage)
            for m in models
        ]
    )
    return increase_summary(errors, CARLA_LABELS.names)


def ranking_bars(
    rows: Sequence[RankedLabel],
    values: list[float],
    intervals: list[tuple[float, float]],
    ylabel: str,
    title: str,
    path: Path,
) -> None:
    """Bars per label in rank order (`values` and their 95% `intervals`, row by row, drawn as
    error bars); important labels drawn solid, the others hatched."""
    fig = Figure(figsize=(8, 3.6))
    ax = fig.subplots()
    heights = np.array(values)
    ci = np.array(intervals).T
    bars = ax.bar(
        [r.label for r in rows],
        heights,
        yerr=np.abs(ci - heights),
        capsize=3,
        color=[np.array(CARLA_LABELS.by_name(r.label).color) / 255 for r in rows],
        edgecolor="black",
        linewidth=0.5,
    )
    for bar, row in zip(bars, rows, strict=True):
        if not row.important:
            bar.set_hatch("//")
            bar.set_alpha(0.6)
    ax.axhline(0, color="black", linewidth=0.5)
    ax.set_ylabel(ylabel)
    ax.set_title(textwrap.fill(title, 110), fontsize=9)  # the figure's width, not beyond
    ax.tick_params(axis="x", rotation=45, labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def increase_bars(rows: Sequence[RemovalRow], ylabel: str, title: str, path: Path) -> None:
    ranking_bars(
        rows, [r.increase for r in rows], [r.increase_ci for r in rows], ylabel, title, path
    )


def removal_figure(result: LabelRemovalResult, path: Path) -> None:
    """Fig. 4: the MSE increase per removed label in rank order, with 95% intervals."""
    verb = "folded into another label" if result.perturbation == "camouflage" else "removed"
    increase_bars(
        result.labels,
        "MSE increase",
        f"steering MSE increase when a label is {verb} (baseline {result.baseline_mse:.2e}, "
        f"{len(result.per_seed)} seed(s), 95% intervals; hatched: not important)",
        path,
    )


def retrain_bars(result: RetrainResult, path: Path) -> None:
    """The MSE increase of each label's retrained model, in rank order."""
    increase_bars(
        result.labels,
        "MSE increase, retrained",
        f"remove and retrain: steering MSE increase of the model trained without each label "
        f"(baseline {result.baseline_mse:.2e}, {len(result.per_seed)} seed(s), 95% "
        "intervals; hatched: not important)",
        path,
    )


def gradcam_study(
    models: list[Checkpoint], evaluation: Split, workdir: Path, run: StudyRun
) -> GradcamResult:
    """Grad-CAM at layer 7 for the |steer| target: each label's share of the heat over seeds
    and frames with bootstrap intervals, ranked by share; important where the label's share of
    heat exceeds its share of pixels (interval above zero). Fig. 3 from the first seed's model:
    the heat that pushes the steer right and left on frames across the steering range."""
    rgb = rgb_tensor(evaluation.rgb, "cpu")
    k = len(CARLA_LABELS)
    pixels = label_heat_mass(np.ones(evaluation.semantic.shape, np.float32), evaluation.semantic, k)
    masses, empty = [], {"magnitude": 0, "right": 0, "left": 0}
    for checkpoint in models:
        model, layer = checkpoint.model, checkpoint.model.layer(7)
        magnitude, right_left = [], {"right": 0, "left": 0}
        for start in range(0, len(rgb), GRADCAM_BATCH):
            batch = rgb[start : start + GRADCAM_BATCH]
            magnitude.append(gradcam_targets(model, layer, batch)["magnitude"].numpy())
            for side, heat in signed_parts(model, layer, batch).items():
                right_left[side] += empty_maps(heat.numpy())
        heat = np.concatenate(magnitude)
        empty["magnitude"] += empty_maps(heat)
        for side, count in right_left.items():
            empty[side] += count
        masses.append(label_heat_mass(heat, evaluation.semantic, k))
    mass = np.stack(masses).astype(np.float64)  # (seeds, frames, labels)
    seeds, frames, _ = mass.shape

    def shares(s: np.ndarray, f: np.ndarray) -> np.ndarray:
        heat = mass[s][:, f].sum(axis=(0, 1))
        area = pixels[f].sum(axis=0)
        share = heat / max(heat.sum(), 1e-30)
        return np.concatenate([share, share - area / area.sum()])

    everything = shares(np.arange(seeds), np.arange(frames))
    draws = bootstrap(shares, seeds, frames)
    present = pixels.sum(axis=0) > 0  # a label with no pixels has no heat to share
    names = [n for n, keep in zip(CARLA_LABELS.names, present, strict=True) if keep]
    excess_ci = interval(draws[:, k:][:, present])
    rows = ranked_rows(
        GradcamRow,
        names,
        everything[:k][present],
        draws[:, :k][:, present],
        "share",
        important=excess_ci[0] > 0,
        extra={
            "pixel_share": [float(v) for v in (pixels.sum(axis=0) / pixels.sum())[present]],
            "excess": [float(v) for v in everything[k:][present]],
            "excess_ci": [(lo, hi) for lo, hi in excess_ci.T.tolist()],
        },
    )
    per_seed = mass.sum(axis=1)[:, present]
    first, layer = models[0].model, models[0].model.layer(7)
    picks = pick_frames(evaluation.steer, evaluation.semantic)
    chosen = [i for i, _ in picks]
    parts = {side: h.numpy() for side, h in signed_parts(first, layer, rgb[chosen]).items()}
    counted = EmptyMaps(**empty, frames=seeds * frames)
    fig3(
        evaluation.rgb[chosen],
        evaluation.semantic[chosen],
        evaluation.steer[chosen],
        parts,
        [(j, why) for j, (_, why) in enumerate(picks)],
        workdir / "figure.png",
        counted,
    )
    result = GradcamResult(
        target="|steer|",
        labels=rows,
        kendall_tau=mean_kendall_tau(per_seed),
        empty_maps=counted,
        sanity_check=sanity_check(first, layer, rgb[:SANITY_FRAMES]),
        panels=[Panel(frame=int(i), why=why, steer=float(evaluation.steer[i])) for i, why in picks],
        rule="ranked by share of heat; important: the 95% interval of (share of heat - share "
        "of pixels) lies above zero",
        **dict(run),
    )
    ranking_bars(
        rows,
        [r.share for r in rows],
        [r.share_ci for r in rows],
        "share of |steer| heat",
        f"Grad-CAM (layer 7): share of heat per label, {seeds} seed(s), 95% intervals; "
        "hatched: no more heat than pixels",
        workdir / "bars.png",
    )
    return result
