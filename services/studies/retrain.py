"""Remove and retrain (Hooker et al., NeurIPS 2019): for each label, the semantic steering CNN
trained again, with the same seeds, on maps where that label is folded into None (or into its
camouflage target). Its test-MSE increase over the all-label model says how much the policy
needs the label; label removal on the all-label model (a channel zeroed at test time, an input
the model never saw) says how sensitive that model is to it. The figure sets the two rankings
side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from matplotlib.figure import Figure

from services.core.labels import CARLA_LABELS, IDENTITY, RemappingTable
from services.models.cache import TrainJob
from services.models.checkpoint import Checkpoint
from services.models.train import squared_errors
from services.studies.label_removal import DEFAULT_CAMOUFLAGE
from services.studies.results import (
    IncreaseSummary,
    RankAgreement,
    RemovalRanking,
    RetrainResult,
    RetrainRow,
    StudyRun,
)
from services.studies.stats import increase_summary, kendall_tau


def fold_targets(perturbation: str, camouflage: dict[str, str] | None) -> dict[str, str]:
    """Each label the study retrains without -> the label it is folded into. Under `zero`
    every label folds into None, so None itself (nothing to fold it into) is left out."""
    if perturbation == "camouflage":
        targets = {**DEFAULT_CAMOUFLAGE, **(camouflage or {})}
    else:
        targets = dict.fromkeys(CARLA_LABELS.names, "None")
    return {label: targets[label] for label in CARLA_LABELS.names if targets[label] != label}


def folded_tables(folds: dict[str, str]) -> dict[str, RemappingTable]:
    """The all-label table with one label folded, per label."""
    return {label: IDENTITY.merged(label, into) for label, into in folds.items()}


def retrain_jobs(baseline: list[TrainJob], folds: dict[str, str]) -> list[TrainJob]:
    """The all-label models first, then each folded label's, seed by seed alike."""
    tables = folded_tables(folds)
    return baseline + [
        TrainJob(job.kind, job.data, job.config, tables[label])
        for label in folds
        for job in baseline
    ]


def retrain_study(
    models: list[Checkpoint],
    seeds: int,
    folds: dict[str, str],
    data: Path,
    split: str,
    removal: IncreaseSummary,
    dead: dict[str, list[int]],
    run: StudyRun,
    perturbation: Literal["zero", "camouflage"],
) -> RetrainResult:
    """`models`: the all-label models (`seeds` of them), then each folded label's, as
    `retrain_jobs` lists them. Each label's MSE increase on `split` over the all-label model,
    paired by seed and frame, ranked with intervals; beside it, the label's rank under label
    removal (`removal`, a removal study of the all-label models) and its retrained models'
    dead seeds (`dead`)."""
    errors = np.stack([squared_errors(m, data, split) for m in models])  # (models, frames)
    errors = errors.reshape(1 + len(folds), seeds, -1).transpose(1, 0, 2)
    summary = increase_summary(errors, list(folds))
    removal_rank = {row.label: row.rank for row in removal.labels if row.label in folds}
    # label removal ranks all 13; among the folded labels only, so that both ranks run 1..n
    order = sorted(removal_rank, key=removal_rank.__getitem__)
    removal_rank = {label: k for k, label in enumerate(order, 1)}
    rows = [
        RetrainRow(
            **dict(row),
            folded_into=folds[row.label],
            removal_rank=removal_rank[row.label],
            dead_seeds=dead[row.label],
        )
        for row in summary.labels
    ]
    retrained = [row.rank for row in rows]
    removed = [row.removal_rank for row in rows]
    rule = (
        f"important: the 95% interval of the {split}-MSE increase of the model retrained "
        "without the label lies above zero"
    )
    return RetrainResult(
        **(dict(summary) | {"labels": rows, "rule": rule}),
        removal=RemovalRanking(
            baseline_mse=removal.baseline_mse,
            labels=[r for r in removal.labels if r.label in folds],
        ),
        rank_agreement=RankAgreement(
            kendall_tau=kendall_tau(retrained, removed),
            disagree=[
                row.label
                for row in rows
                if not row.rank_range[0] <= row.removal_rank <= row.rank_range[1]
            ],
            rule="a label disagrees where its label-removal rank lies outside its retrain "
            "rank's 95% range",
        ),
        **dict(run),
        perturbation=perturbation,
    )


def rank_figure(result: RetrainResult, path: Path) -> None:
    """Retrain rank (with its 95% range) against label removal's rank, one point per label:
    on the diagonal, sensitivity and need agree."""
    rows = result.labels
    n = len(rows)
    fig = Figure(figsize=(5.2, 5.2))
    ax = fig.subplots()
    ax.plot([1, n], [1, n], color="grey", linewidth=0.8, linestyle="--", zorder=0)
    for row in rows:
        colour = np.array(CARLA_LABELS.by_name(row.label).color) / 255
        lo, hi = row.rank_range
        x, y = row.removal_rank, row.rank
        # the bootstrap's range need not hold the point rank: drawn as a range, not an error
        ax.vlines(x, lo, hi, color="grey", linewidth=1.0)
        ax.scatter(x, y, s=60, color=colour, edgecolor="black", linewidth=0.6, zorder=3)
        ax.annotate(row.label, (x, y), xytext=(5, 3), textcoords="offset points", fontsize=7)
    ax.set_xlim(0.3, n + 1.5)
    ax.set_ylim(n + 0.7, 0.3)  # rank 1 at the top
    ax.set_xlabel("rank under label removal (sensitivity of the all-label model)")
    ax.set_ylabel("rank under remove-and-retrain (need), 95% range")
    tau = result.rank_agreement.kendall_tau
    ax.set_title(
        f"remove and retrain vs label removal, {len(result.per_seed)} seed(s); "
        f"Kendall's tau {tau:.2f}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
