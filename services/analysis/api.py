"""Request and response models of the REST API (one place, Base/Create/Public style)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from annotated_types import Ge, Le
from fastapi import Path
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    WithJsonSchema,
    field_validator,
)

from services.analysis.presets import PresetName, check_preset
from services.analysis.store import JOB_ID_PATTERN
from services.core.labels import CARLA_LABELS, PAPER, TABLE_NAME_PATTERN
from services.core.schemas import CollectSpec, Count, JobStatus, integral
from services.core.topics import CHUNK
from services.models.ids import MODEL_ID_PATTERN

# What names a stored thing: checked against these before it reaches the store or a file path
NAME = TABLE_NAME_PATTERN.pattern  # a remapping table, or a dataset file's stem
TableName = Annotated[str, Path(pattern=NAME, description="a remapping table's name")]
JobId = Annotated[str, Path(pattern=JOB_ID_PATTERN.pattern, description="a job's id")]
ModelId = Annotated[str, Path(pattern=MODEL_ID_PATTERN.pattern, description="a cached model's id")]
# the largest seed a request may give: the seeds derived from it (the test town's data, one
# per training seed) stay within what numpy and torch take
REQUEST_SEED_MAX = 2**31 - 1
# bounds ahead of the validator that reads 5.0 as 5, so that the schema carries them
TrainingSeeds = Annotated[int, Strict(), Ge(1), Le(10), BeforeValidator(integral)]
LabelName = Literal[tuple(CARLA_LABELS.names)]


class LabelPublic(BaseModel):
    id: int
    name: str
    color: list[int]


# the schema names all 13 labels; the route checks them itself, so that a 422 names the one
# label that is missing or unknown
FULL_MAPPING_SCHEMA = {
    "type": "object",
    "properties": {name: {"enum": list(CARLA_LABELS.names)} for name in CARLA_LABELS.names},
    "required": list(CARLA_LABELS.names),
    "additionalProperties": False,
}


class RemappingCreate(BaseModel):
    """Every one of the 13 CARLA labels mapped to a target label name."""

    model_config = ConfigDict(extra="forbid")

    mapping: Annotated[dict[str, str], WithJsonSchema(FULL_MAPPING_SCHEMA)] = Field(
        description="source label name -> target label name, all 13 labels",
        examples=[PAPER.as_dict()],
    )


class RemappingPublic(BaseModel):
    name: str
    builtin: bool
    mapping: dict[str, str]
    targets: list[LabelPublic]  # the compact target label set


class Health(BaseModel):
    status: str
    bus: str
    services: list[dict[str, str]]
    database: str


class LiveViewer(BaseModel):
    sent: int
    skipped: int  # ticks built while this viewer still read an older one


class LiveStatus(BaseModel):
    hz: float  # SLR_DASHBOARD_HZ
    watching: bool  # subscribed to the live keys (only while someone watches)
    ticks: int
    encoded: int  # images encoded, once per new frame or latent however many viewers
    viewers: list[LiveViewer]


class PipelineRemap(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=NAME, description="a remapping table's name")


class PipelineState(BaseModel):
    remapping: str
    services: list[dict]


StudyKind = Literal["label_removal", "gradcam", "retrain"]
EvaluationSplit = Literal["test", "val"]


class PresetRun(BaseModel):
    """What every study, comparison and search takes: the preset's sizes, its data (or a
    stored dataset) and the training seeds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: PresetName = "smoke"
    dataset: str | None = Field(
        default=None,
        pattern=NAME,
        description="a stored dataset id; without it "
        "the preset's data is simulated in-process, deterministically",
    )
    seed: Count = Field(
        default=0, ge=0, le=REQUEST_SEED_MAX, description="data seed and first training seed"
    )
    seeds: TrainingSeeds | None = Field(
        default=None, description="training seeds (default: the preset's)"
    )

    known_preset = field_validator("preset", mode="before")(check_preset)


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


class JobPublic(BaseModel):
    id: str
    kind: str
    status: JobStatus
    progress: float
    message: str = ""
    request: dict
    result: dict | None = None
    created: str
    updated: str


class ModelPublic(BaseModel):
    """A model in the cache: what trained it and how well it did."""

    id: str
    kind: str
    labels: str  # the label set (remapping) it reads or predicts
    dataset: str  # content id of its training data
    dataset_path: str
    seed: int | None
    metrics: dict
    created: str


class ComparisonRequest(PresetRun):
    """Table II for one remapping table, as POST /comparisons takes it and `slr compare`
    builds it (a stored dataset needs a test split)."""

    remapping: str = Field(default="paper", pattern=NAME, description="a remapping table")
    loss_weights: Literal["uniform", "importance"] = Field(
        default="uniform",
        description="importance: a third row, the remapped perception trained with a per-class "
        "loss weight from label removal's measured importance",
    )


class DatasetCreate(CollectSpec):
    """Episodes to collect from a running simulator over the bus. Fields left out take the
    simulator's settings (town, weathers, seed, size, speed, paint, camera)."""

    frames: Count = Field(ge=1, le=1_000_000)
    sim: str | None = Field(
        default=None,
        pattern=CHUNK.pattern,
        max_length=64,
        description="simulator id (default SLR_SIM_ID)",
    )

    def spec(self) -> CollectSpec:
        """The collection spec alone, with only the fields the request set."""
        fields = self.model_dump(exclude_unset=True, exclude={"sim"})
        return CollectSpec.model_validate(fields)


# ---------------------------------------------------------------- errors, as routes declare them


class Problem(BaseModel):
    """An error, in words."""

    detail: str


class ValidationIssue(BaseModel):
    """One field or parameter that is wrong: where (`loc`), what (`msg`, `type`), and the
    value that was sent (`input`; a number JSON cannot carry, such as inf, as a string)."""

    loc: list[str | int]
    msg: str
    type: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class ValidationProblem(BaseModel):
    """422: each problem with the request, or why the request cannot be served as it is."""

    detail: list[ValidationIssue] | str


class TableIssue(BaseModel):
    message: str
    label: str | None  # the label that is missing or unknown


class TableProblem(BaseModel):
    """422 for a remapping table: the request's shape, or the one label that is wrong."""

    detail: list[ValidationIssue] | TableIssue


class PipelineRefusal(BaseModel):
    message: str
    services: list[dict[str, Any]]  # every reply: service, ok, model, message


class PipelineConflict(BaseModel):
    detail: PipelineRefusal


ERRORS: dict[int, tuple[type[BaseModel], str]] = {
    404: (Problem, "No such resource; the message names it"),
    409: (Problem, "The resource's state does not allow it"),
    422: (ValidationProblem, "The request is invalid; each problem is named"),
    503: (Problem, "Not connected to the bus, or no service on it answered"),
}


def errors(*codes: int, **models: type[BaseModel]) -> dict[int | str, dict[str, Any]]:
    """The `responses` of a route for these error codes; `models` (`e409=...`) override the
    default model of a code."""
    declared: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        model, description = ERRORS[code]
        declared[code] = {"model": models.get(f"e{code}", model), "description": description}
    return declared


def png(description: str) -> dict[int | str, dict[str, Any]]:
    """The 200 of a route that answers with a PNG image."""
    return {200: {"content": {"image/png": {}}, "description": description}}
