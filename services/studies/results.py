"""What a study, comparison or search returns: typed models that the study functions build,
`slr reproduce`, the analysis service's REST API, the CLI and the tests read by field, and
that serialise (`model_dump(mode="json")`) to the JSON of docs/design.md's result contract.
An interval is a `[lo, hi]` pair; a part a request did not ask for is null. Imports only
pydantic and the presets' names."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.studies.presets import PresetName

Interval = tuple[float, float]  # a 95% bootstrap interval, [lo, hi]
RankRange = tuple[int, int]  # a label's 95% rank range, [best, worst]


# ---------------------------------------------------------------- a label's place in a ranking


class RankedLabel(BaseModel):
    """A label's rank (1: the largest estimate) and its bootstrap rank range; important by the
    study's rule."""

    label: str
    rank: int
    rank_range: RankRange
    important: bool


class RemovalRow(RankedLabel):
    """Label removal: the steering MSE with the label taken away and its increase over the
    baseline."""

    increase: float
    increase_ci: Interval
    mse: float


class RetrainRow(RemovalRow):
    """Remove and retrain: the increase of the model trained without the label, the label it
    was folded into, its rank under label removal (among the folded labels) and the seeds
    whose retrained model is dead."""

    folded_into: str
    removal_rank: int
    dead_seeds: list[int]


class GradcamRow(RankedLabel):
    """Grad-CAM: the label's share of the |steer| heat, its share of the pixels and the
    excess of the one over the other."""

    share: float
    share_ci: Interval
    pixel_share: float
    excess: float
    excess_ci: Interval


# ---------------------------------------------------------------- what every study reports


class StudyCost(BaseModel):
    """What the study said it trains before it started."""

    models: int
    cached: int
    estimated_s: float


class FrameCounts(BaseModel):
    train: int
    eval: int


class StudyModels(BaseModel):
    """The steering CNN a study perturbs or attributes: its kind, each seed's validation loss
    and the frames it trained and is measured on."""

    kind: str
    val_loss: list[float]
    frames: FrameCounts


class StudyRun(BaseModel):
    """What every study result carries beside its measurement."""

    seeds: list[int]
    dead_seeds: list[int]
    cost: StudyCost
    split: str
    models: list[str]  # model ids in the cache
    trained: int
    model: StudyModels
    labelling: dict[str, str] | None = None  # how the dataset's labels were made


class SeedIncrease(BaseModel):
    """One seed's baseline MSE and each label's MSE increase."""

    baseline_mse: float
    increase: dict[str, float]


class IncreaseSummary(BaseModel):
    """Each label's MSE increase over the baseline, paired by seed and frame, ranked with
    bootstrap intervals: label removal's measurement, and remove and retrain's."""

    baseline_mse: float
    baseline_mse_ci: Interval
    labels: list[RemovalRow]
    kendall_tau: float | None  # mean over pairs of seeds; None with one seed
    per_seed: list[SeedIncrease]
    rule: str


# ---------------------------------------------------------------- the studies


class LabelRemovalResult(IncreaseSummary, StudyRun):
    """A label removal study: each label zeroed (or camouflaged) at test time."""

    perturbation: Literal["zero", "camouflage"]


class RemovalRanking(BaseModel):
    """Label removal on the all-label models, for the folded labels only."""

    baseline_mse: float
    labels: list[RemovalRow]


class RankAgreement(BaseModel):
    """Remove and retrain's ranking against label removal's."""

    kendall_tau: float
    disagree: list[str]
    rule: str


class RetrainResult(IncreaseSummary, StudyRun):
    """A remove and retrain study: each label folded and the model trained again."""

    labels: list[RetrainRow]
    removal: RemovalRanking
    rank_agreement: RankAgreement
    perturbation: Literal["zero", "camouflage"]


class EmptyMaps(BaseModel):
    """Grad-CAM maps with no heat left after the ReLU, per target, of `frames` maps."""

    magnitude: int
    right: int
    left: int
    frames: int


class SanityCheck(BaseModel):
    """Fig. 3's sanity check: the trained network's maps against a randomised copy's."""

    spearman: float
    passes: bool
    rule: str
    frames: int
    empty_trained: int
    empty_randomised: int
    spearman_before_relu: float


class Panel(BaseModel):
    """A frame of Fig. 3: its index in the evaluation split, why it was picked, its steer."""

    frame: int
    why: str
    steer: float


class GradcamResult(StudyRun):
    """A Grad-CAM study: labels ranked by their share of the |steer| heat, and Fig. 3."""

    target: str
    labels: list[GradcamRow]
    kendall_tau: float | None
    empty_maps: EmptyMaps
    sanity_check: SanityCheck
    panels: list[Panel]
    rule: str


StudyResult = LabelRemovalResult | GradcamResult | RetrainResult


# ---------------------------------------------------------------- Table II


class PairedDifference(BaseModel):
    """Treated minus control, paired, with its 95% interval (None: one seed, no interval)."""

    difference: float
    ci: Interval | None


class ClosedLoopMeans(BaseModel):
    """A row's closed loop: each metric's mean over seeds, the distance summed."""

    time_in_lane: float
    rms_lateral_m: float
    lane_departures: float
    offroad_events: float
    distance_km: float


class ClosedLoopSpread(BaseModel):
    """Each closed-loop metric's standard deviation over seeds (None with one seed)."""

    time_in_lane: float | None
    rms_lateral_m: float | None
    lane_departures: float | None
    offroad_events: float | None


class ComparisonRow(BaseModel):
    """A row of Table II: one pipeline's control MSE per split, perception quality and closed
    loop, mean (and std, None with one seed) over seeds; None where no seed measured it."""

    model: str
    remapping: str
    train_mse: float | None
    train_mse_std: float | None
    val_mse: float | None
    val_mse_std: float | None
    test_mse: float | None
    test_mse_std: float | None
    pixel_accuracy: float | None
    pixel_accuracy_std: float | None
    miou: float | None
    miou_std: float | None
    iou: dict[str, float | None]  # per class of the row's label set
    closed_loop: ClosedLoopMeans
    closed_loop_std: ClosedLoopSpread


class DifferenceFromAllLabels(BaseModel):
    """Remapped minus all labels for one metric, the all-label value beside it."""

    metric: str
    all_labels: float
    difference: float
    ci: Interval | None
    verdict: str


class DifferenceFromUniform(BaseModel):
    """Importance-weighted minus uniformly weighted remapped, the uniform value beside it."""

    metric: str
    remapped: float
    difference: float
    ci: Interval | None
    verdict: str


class ImportanceWeighting(BaseModel):
    """The loss weight per class of the remapped table, from label removal's increases."""

    weights: dict[str, float]
    increase: dict[str, float]
    rule: str


class ComparisonResult(BaseModel):
    """Table II for one remapping table; with importance weighting a third row and its
    differences from the uniform one (both null without)."""

    remapping: str
    seeds: list[int]
    preset: str
    loss_weights: Literal["uniform", "importance"]
    rows: list[ComparisonRow]
    differences: list[DifferenceFromAllLabels]
    models: list[str]
    trained: int
    labelling: dict[str, str] | None = None  # how the dataset's labels were made
    importance_weighting: ImportanceWeighting | None = None
    differences_importance: list[DifferenceFromUniform] | None = None


# ---------------------------------------------------------------- the search


class MergeCandidate(BaseModel):
    """A merge of one class into another, with the increase label removal predicts for it."""

    merge: tuple[str, str]  # [source, into]
    predicted_increase: float


class TriedMerge(MergeCandidate):
    """A merge the search trained, with its models' validation MSE."""

    val_mse: float


class ScoredTable(BaseModel):
    """A remapping table's validation and test MSE, and its test-MSE increase over the
    all-label table's, paired by seed and frame."""

    val_mse: float
    test_mse: float
    test_mse_ci: Interval
    test_increase: float
    test_increase_ci: Interval


class StepRecord(ScoredTable):
    """A table on the greedy path as the search records it: what it is, the merge that made it
    (None for all labels and the paper's table), the merges tried and the wall times of the
    step (None where no merge made it, or in a record from before steps were timed)."""

    classes: int
    name: str
    mapping: dict[str, str]  # what PUT /remappings/{name} takes as {"mapping": this}
    targets: list[str]
    merge: tuple[str, str] | None
    candidates: list[TriedMerge] | None = None
    candidates_ranked: int | None = None
    ranking_s: float | None = None
    training_s: float | None = None


class SearchStep(StepRecord):
    """A step of the result: its record and the seeds whose model is dead."""

    dead_seeds: list[int]


class SeedDrive(BaseModel):
    """One seed's pipeline driven on Town02."""

    time_in_lane: float
    departures_per_km: float
    offroad_per_km: float
    distance_km: float


class TableDrive(BaseModel):
    """A table's pipelines driven on Town02: means over seeds, the distance summed."""

    table: str
    classes: int
    time_in_lane: float
    departures_per_km: float
    offroad_per_km: float
    distance_km: float
    per_seed: list[SeedDrive]


class SearchResult(BaseModel):
    """The greedy search: every step, the chosen class count, the paper's table scored alike
    and (with `drive`) the closed loop of all labels, the chosen table and the paper's."""

    preset: str
    seeds: list[int]
    tolerance: float
    top_k: int
    steps: list[SearchStep]
    chosen: int  # the chosen step's class count
    paper: SearchStep
    rule: str
    cost: str
    closed_loop: list[TableDrive] | None = None
    trained: int

    def chosen_step(self) -> SearchStep:
        return next(step for step in self.steps if step.classes == self.chosen)


ReproductionPart = Literal["paper", "beyond", "all"]
OTHER_PAINT = "carla09"  # the paint label removal is repeated under, beside the default


class Reproduction(BaseModel):
    """results.json: the studies of `slr reproduce`'s part, Table II, the search, the paint
    fidelity report and the data they ran on."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True)

    preset: PresetName
    part: ReproductionPart = "all"  # a results.json without the field holds every part
    seed: int
    seeds: list[int]
    models_trained: int
    models_cached: int = 0  # of those its studies train up front, found in the cache at the start
    # the paper's part (null when only the part beyond it ran)
    label_removal: LabelRemovalResult | None = None
    camouflage: LabelRemovalResult | None = None
    gradcam: GradcamResult | None = None
    label_removal_other_paint: LabelRemovalResult | None = Field(
        default=None, alias=f"label_removal_{OTHER_PAINT}"
    )
    paint_fidelity: dict[str, Any] | None = None  # services.studies.fidelity's report
    table2: ComparisonResult  # with the importance-weighted row where the part beyond ran
    # the part beyond the paper (null when only the paper's ran)
    retrain: RetrainResult | None = None
    search: SearchResult | None = None
    timings_s: dict[str, float]
    data: dict[str, Any]  # the dataset's info
