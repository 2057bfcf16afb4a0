"""Request and response models of the REST API (one place, Base/Create/Public style)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import Path
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    WithJsonSchema,
)

from services.analysis.store import JOB_ID_PATTERN
from services.core.collect_spec import CollectSpec, Count
from services.core.labels import CARLA_LABELS, PAPER
from services.core.messages import JobStatus
from services.core.topics import CHUNK
from services.models.ids import MODEL_ID_PATTERN
from services.studies.requests import NAME
from services.studies.results import (
    ComparisonResult,
    GradcamResult,
    LabelRemovalResult,
    Reproduction,
    RetrainResult,
    SearchResult,
)

# What names a stored thing: checked against these before it reaches the store or a file path
TableName = Annotated[str, Path(pattern=NAME, description="a remapping table's name")]
JobId = Annotated[str, Path(pattern=JOB_ID_PATTERN.pattern, description="a job's id")]
ModelId = Annotated[str, Path(pattern=MODEL_ID_PATTERN.pattern, description="a cached model's id")]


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


class JobBase(BaseModel):
    """A job as GET shows it; each kind's model below types its `result` (null until done)."""

    id: str
    kind: str
    status: JobStatus
    progress: float
    message: str = ""
    request: dict
    result: Any = None
    created: str
    updated: str


class RecordedDataset(BaseModel):
    """A dataset POST /datasets recorded: its file, size, camera and paint; the towns,
    weathers, episodes and splits it holds (null when it has no frames)."""

    id: str
    path: str
    frames: int
    camera: dict[str, Any]
    paint: str
    has_semantic: bool
    source: str
    seed: int | None
    towns: list[str] | None = None
    weathers: list[int] | None = None
    episodes: int | None = None
    splits: dict[str, int] | None = None


class LabelRemovalJob(JobBase):
    kind: Literal["label_removal"]
    result: LabelRemovalResult | None = None


class GradcamJob(JobBase):
    kind: Literal["gradcam"]
    result: GradcamResult | None = None


class RetrainJob(JobBase):
    kind: Literal["retrain"]
    result: RetrainResult | None = None


class ComparisonJob(JobBase):
    kind: Literal["comparison"]
    result: ComparisonResult | None = None


class SearchJob(JobBase):
    kind: Literal["search"]
    result: SearchResult | None = None


class DatasetJob(JobBase):
    kind: Literal["dataset"]
    result: RecordedDataset | None = None


class TrainingPlan(BaseModel):
    """What a reproduction trains, said once its data is there and before any of it trains."""

    models: int = Field(description="models to train")
    cached: int = Field(description="models it needs that the cache already has")
    seconds: float = Field(description="about how long their training takes here")
    cluster: str | None = Field(
        None, description="the address of the Ray cluster they train on instead (null: here)"
    )


class ReproductionJob(JobBase):
    kind: Literal["reproduction"]
    plan: TrainingPlan | None = None
    result: Reproduction | None = None


StudyJob = Annotated[LabelRemovalJob | GradcamJob | RetrainJob, Field(discriminator="kind")]
JobPublic = Annotated[
    LabelRemovalJob
    | GradcamJob
    | RetrainJob
    | ComparisonJob
    | SearchJob
    | DatasetJob
    | ReproductionJob,
    Field(discriminator="kind"),
]
JOB_PUBLIC: TypeAdapter[JobBase] = TypeAdapter(JobPublic)


def job_public(stored: dict[str, Any]) -> JobBase:
    """A stored job as its kind's model. A result that does not read as this version's result
    of its kind (stored by an older one) comes back null, the message saying why."""
    try:
        return JOB_PUBLIC.validate_python(stored)
    except ValidationError as err:
        if stored.get("result") is None:
            raise
        problems = err.errors()
        where = ".".join(str(part) for part in problems[0]["loc"])
        job = JOB_PUBLIC.validate_python(stored | {"result": None})
        job.message = (
            f"its stored result does not read as a {stored['kind']} result of this version "
            f"({len(problems)} problem(s), the first at {where}: {problems[0]['msg']}); "
            f"the job said: {stored.get('message', '')}"
        )
        return job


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
