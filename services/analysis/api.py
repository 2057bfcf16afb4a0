"""Request and response models of the REST API (one place, Base/Create/Public style)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from services.core.labels import PAPER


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


class StudyCreate(BaseModel):
    kind: Literal["label_removal", "gradcam"]
    perturbation: Literal["zero", "camouflage"] = "zero"
    camouflage: dict[str, str] | None = Field(
        default=None, description="label -> the label it is folded into (camouflage only)"
    )
    preset: Literal["smoke", "default", "paper"] = "smoke"
    dataset: str | None = Field(
        default=None,
        description="a stored dataset id; without it "
        "the preset's data is simulated in-process, deterministically",
    )
    seed: int = 0


class JobPublic(BaseModel):
    id: str
    kind: str
    status: Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]
    progress: float
    message: str = ""
    request: dict
    result: dict | None = None
    created: str
    updated: str


class ComparisonCreate(BaseModel):
    remapping: str = "paper"
    preset: Literal["smoke", "default", "paper"] = "smoke"
    seeds: int = Field(default=1, ge=1, le=10)
    dataset: str | None = None
    seed: int = 0


class DatasetCreate(BaseModel):
    """Episodes to collect from a running simulator over the bus."""

    frames: int = Field(ge=1, le=1_000_000)
    seed: int = 0
    town: str = "Town01"
    weathers: list[int] = Field(default=[1], min_length=1)
    noise: float = Field(default=0.2, ge=0.0, le=1.0)
    episode_frames: int = Field(default=200, ge=1)
    size: str = "200x88"
    paint: str | None = Field(
        default=None, description="carla08 | carla09 (default: the simulator's SLR_SIM_PAINT)"
    )
    camera: str | None = Field(
        default=None, description="corl2017 | pinhole | auto (default: the simulator's)"
    )
    sim: str | None = Field(default=None, description="simulator id (default SLR_SIM_ID)")
