"""Small results of each kind, valid by the result models, for tests that store a finished job
without running its study."""

from __future__ import annotations

from services.core.labels import IDENTITY
from services.studies.results import (
    ClosedLoopMeans,
    ClosedLoopSpread,
    ComparisonResult,
    ComparisonRow,
    DifferenceFromAllLabels,
    EmptyMaps,
    FrameCounts,
    GradcamResult,
    LabelRemovalResult,
    RankAgreement,
    RemovalRanking,
    RemovalRow,
    Reproduction,
    RetrainResult,
    SanityCheck,
    SearchResult,
    SearchStep,
    SeedIncrease,
    StudyCost,
    StudyModels,
    StudyRun,
)


def study_run() -> StudyRun:
    return StudyRun(
        seeds=[0],
        dead_seeds=[],
        cost=StudyCost(models=0, cached=1, estimated_s=0.0),
        split="test",
        models=["0123456789abcdef0123"],
        trained=0,
        model=StudyModels(
            kind="steering-semantic", val_loss=[0.01], frames=FrameCounts(train=200, eval=50)
        ),
    )


def gradcam_result() -> GradcamResult:
    return GradcamResult(
        target="|steer|",
        labels=[],
        kendall_tau=None,
        empty_maps=EmptyMaps(magnitude=0, right=0, left=0, frames=50),
        sanity_check=SanityCheck(
            spearman=0.1,
            passes=True,
            rule="a rule",
            frames=50,
            empty_trained=0,
            empty_randomised=0,
            spearman_before_relu=0.1,
        ),
        panels=[],
        rule="a rule",
        **dict(study_run()),
    )


def retrain_result(baseline_mse: float = 0.01) -> RetrainResult:
    return RetrainResult(
        baseline_mse=baseline_mse,
        baseline_mse_ci=(baseline_mse, baseline_mse),
        labels=[],
        kendall_tau=None,
        per_seed=[],
        rule="a rule",
        removal=RemovalRanking(baseline_mse=baseline_mse, labels=[]),
        rank_agreement=RankAgreement(kendall_tau=0.0, disagree=[], rule="a rule"),
        perturbation="zero",
        **dict(study_run()),
    )


def search_result() -> SearchResult:
    all_labels = SearchStep(
        classes=len(IDENTITY.target_labels),
        name=IDENTITY.name,
        mapping=IDENTITY.as_dict(),
        targets=IDENTITY.target_labels.names,
        merge=None,
        val_mse=0.01,
        test_mse=0.02,
        test_mse_ci=(0.01, 0.03),
        test_increase=0.0,
        test_increase_ci=(0.0, 0.0),
        dead_seeds=[],
    )
    return SearchResult(
        preset="smoke",
        seeds=[0],
        tolerance=0.05,
        top_k=1,
        steps=[all_labels],
        chosen=all_labels.classes,
        paper=all_labels,
        rule="a rule",
        cost="a cost",
        trained=0,
    )


def label_removal_result() -> LabelRemovalResult:
    row = RemovalRow(
        label="Roads",
        rank=1,
        rank_range=(1, 1),
        important=True,
        increase=0.02,
        increase_ci=(0.01, 0.03),
        mse=0.03,
    )
    return LabelRemovalResult(
        baseline_mse=0.01,
        baseline_mse_ci=(0.009, 0.011),
        labels=[row],
        kendall_tau=None,
        per_seed=[SeedIncrease(baseline_mse=0.01, increase={"Roads": 0.02})],
        rule="a rule",
        perturbation="zero",
        **dict(study_run()),
    )


def comparison_result() -> ComparisonResult:
    closed_loop = {"time_in_lane": 0.9, "rms_lateral_m": 0.5, "lane_departures": 1.0}
    row = ComparisonRow(
        model="all_labels",
        remapping="identity",
        train_mse=0.001,
        train_mse_std=None,
        val_mse=0.002,
        val_mse_std=None,
        test_mse=0.003,
        test_mse_std=None,
        pixel_accuracy=0.9,
        pixel_accuracy_std=None,
        miou=0.5,
        miou_std=None,
        iou={"Roads": 0.9, "Poles": None},
        closed_loop=ClosedLoopMeans(**closed_loop, offroad_events=0.0, distance_km=0.03),
        closed_loop_std=ClosedLoopSpread(**dict.fromkeys([*closed_loop, "offroad_events"])),
    )
    difference = DifferenceFromAllLabels(
        metric="test_mse", all_labels=0.003, difference=0.0, ci=None, verdict="a verdict"
    )
    return ComparisonResult(
        remapping="paper",
        seeds=[0],
        preset="smoke",
        loss_weights="uniform",
        rows=[row, row.model_copy(update={"model": "remapped", "remapping": "paper"})],
        differences=[difference],
        models=[],
        trained=0,
    )


def reproduction_result() -> Reproduction:
    """The paper's part: its studies and Table II, nothing beyond."""
    return Reproduction(
        preset="smoke",
        part="paper",
        seed=0,
        seeds=[0],
        models_trained=7,
        label_removal=label_removal_result(),
        camouflage=label_removal_result(),
        gradcam=gradcam_result(),
        label_removal_carla09=label_removal_result(),
        paint_fidelity={"datasets": []},
        table2=comparison_result(),
        timings_s={"total": 1.0},
        data={"frames": 10},
    )


FINISHED = {
    "label_removal": label_removal_result,
    "gradcam": gradcam_result,
    "retrain": retrain_result,
    "comparison": comparison_result,
    "search": search_result,
    "reproduction": reproduction_result,
}
