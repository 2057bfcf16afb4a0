"""What a study, comparison or search is asked to do: the requests that POST /studies,
/comparisons and /searches take and the CLI builds, validated before any work starts."""

from __future__ import annotations

from typing import Annotated, Literal

from annotated_types import Ge, Le
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Strict, field_validator

from services.core.collect_spec import Count, integral
from services.core.labels import CARLA_LABELS, TABLE_NAME_PATTERN
from services.studies.presets import PRESETS, PresetName, check_preset
from services.studies.results import ReproductionPart

NAME = TABLE_NAME_PATTERN.pattern  # a remapping table, or a dataset file's stem

# the largest seed a request may give: the seeds derived from it (the test town's data, one
# per training seed) stay within what numpy and torch take
REQUEST_SEED_MAX = 2**31 - 1
# bounds ahead of the validator that reads 5.0 as 5, so that the schema carries them
TrainingSeeds = Annotated[int, Strict(), Ge(1), Le(10), BeforeValidator(integral)]
LabelName = Literal[tuple(CARLA_LABELS.names)]


StudyKind = Literal["label_removal", "gradcam", "retrain"]
EvaluationSplit = Literal["test", "val"]


class SeededRun(BaseModel):
    """The preset's sizes and the training seeds: what every study, comparison, search and
    reproduction takes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: PresetName = "smoke"
    seed: Count = Field(
        default=0, ge=0, le=REQUEST_SEED_MAX, description="data seed and first training seed"
    )
    seeds: TrainingSeeds | None = Field(
        default=None, description="training seeds (default: the preset's)"
    )

    known_preset = field_validator("preset", mode="before")(check_preset)

    def training_seeds(self) -> list[int]:
        """The training seeds: `seeds` of them (default: the preset's) from `seed` on, so
        asking for more seeds keeps the ones already trained."""
        return list(range(self.seed, self.seed + (self.seeds or PRESETS[self.preset].seeds)))


class PresetRun(SeededRun):
    """A study, comparison or search: on the preset's simulated data or a stored dataset."""

    dataset: str | None = Field(
        default=None,
        pattern=NAME,
        description="a stored dataset id; without it "
        "the preset's data is simulated in-process, deterministically",
    )


class ReproductionRequest(SeededRun):
    """`slr reproduce` as POST /reproductions takes it, on the preset's simulated data."""

    part: ReproductionPart = Field(
        default="paper",
        description="paper: Fig. 3 and 4, camouflage, the paint check and Table II; beyond: "
        "remove and retrain, the label-set search and importance-weighted perception (Table II "
        "with its third row); all: both",
    )


class StudyRequest(PresetRun):
    """A sensitivity study, as POST /studies takes it and `slr study` builds it."""

    kind: StudyKind = Field(
        description="label_removal: zero (or camouflage) a label's channel of the all-label "
        "model; retrain: train the model again without the label; gradcam: attribution"
    )
    perturbation: Literal["zero", "camouflage"] = Field(
        default="zero",
        description="zero: a label is removed (retrain: folded into None); camouflage: it is "
        "folded into its camouflage target",
    )
    camouflage: dict[LabelName, LabelName] | None = Field(
        default=None, description="label -> the label it is folded into (camouflage only)"
    )
    split: EvaluationSplit = Field(
        default="test", description="frames measured on: test (Town02, test weathers) or val"
    )


class SearchRequest(PresetRun):
    """The smallest label set that still drives, as POST /searches takes it and `slr search`
    builds it (a stored dataset needs a test split)."""

    tolerance: float = Field(
        default=0.05,
        gt=0,
        lt=1,
        allow_inf_nan=False,
        description="how much higher than all labels' a table's validation MSE may be and "
        "still be chosen (0.05: 5%)",
    )
    top_k: Annotated[int, Strict(), Ge(1), Le(20), BeforeValidator(integral)] | None = Field(
        default=None,
        description="merges trained per step, the most promising by label removal's ranking "
        "(default: the preset's: 1, 3, 5)",
    )
    drive: bool = Field(
        default=True,
        description="drive all labels, the chosen table and the paper's closed loop on Town02",
    )


class ComparisonRequest(PresetRun):
    """Table II for one remapping table, as POST /comparisons takes it and `slr compare`
    builds it (a stored dataset needs a test split)."""

    remapping: str = Field(default="paper", pattern=NAME, description="a remapping table")
    loss_weights: Literal["uniform", "importance"] = Field(
        default="uniform",
        description="importance: a third row, the remapped perception trained with a per-class "
        "loss weight from label removal's measured importance",
    )
