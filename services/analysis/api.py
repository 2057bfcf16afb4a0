"""Request and response models of the REST API (one place, Base/Create/Public style)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from services.analysis.presets import PresetName, check_preset
from services.core.labels import CARLA_LABELS, PAPER
from services.core.schemas import CollectSpec, JobStatus


class LabelPublic(BaseModel):
    id: int
    name: str
    color: list[int]


class RemappingCreate(BaseModel):
    """Every one of the 13 CARLA labels mapped to a target label name."""

    mapping: dict[str, str] = Field(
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


class PipelineRemap(BaseModel):
    name: str


class PipelineState(BaseModel):
    remapping: str
    services: list[dict]


StudyKind = Literal["label_removal", "gradcam"]
EvaluationSplit = Literal["test", "val"]


class StudyRequest(BaseModel):
    """A sensitivity study, as POST /studies takes it and `slr study` builds it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: StudyKind
    perturbation: Literal["zero", "camouflage"] = "zero"
    camouflage: dict[str, str] | None = Field(
        default=None, description="label -> the label it is folded into (camouflage only)"
    )
    preset: PresetName = "smoke"
    dataset: str | None = Field(
        default=None,
        description="a stored dataset id; without it "
        "the preset's data is simulated in-process, deterministically",
    )
    seed: int = Field(default=0, ge=0, description="data seed and first training seed")
    seeds: int | None = Field(
        default=None, ge=1, le=10, description="training seeds (default: the preset's)"
    )
    split: EvaluationSplit = Field(
        default="test", description="frames measured on: test (Town02, test weathers) or val"
    )

    known_preset = field_validator("preset", mode="before")(check_preset)

    @field_validator("camouflage")
    @classmethod
    def known_labels(cls, camouflage: dict[str, str] | None) -> dict[str, str] | None:
        for name, target in (camouflage or {}).items():
            for label in (name, target):
                if label not in CARLA_LABELS:
                    known = ", ".join(CARLA_LABELS.names)
                    raise ValueError(f"unknown label {label!r}; known: {known}")
        return camouflage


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


class ComparisonRequest(BaseModel):
    """Table II for one remapping table, as POST /comparisons takes it and `slr compare`
    builds it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    remapping: str = "paper"
    preset: PresetName = "smoke"
    seeds: int | None = Field(
        default=None, ge=1, le=10, description="training seeds to average (default: the preset's)"
    )
    dataset: str | None = None
    seed: int = Field(default=0, ge=0, description="data seed and first training seed")

    known_preset = field_validator("preset", mode="before")(check_preset)


class DatasetCreate(CollectSpec):
    """Episodes to collect from a running simulator over the bus. Fields left out take the
    simulator's settings (town, weathers, seed, size, speed, paint, camera)."""

    frames: int = Field(le=1_000_000)
    sim: str | None = Field(default=None, description="simulator id (default SLR_SIM_ID)")

    def spec(self) -> CollectSpec:
        """The collection spec alone, with only the fields the request set."""
        fields = self.model_dump(exclude_unset=True, exclude={"sim"})
        return CollectSpec.model_validate(fields)
