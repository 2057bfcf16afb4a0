"""Request and response models of the REST API (one place, Base/Create/Public style)."""

from __future__ import annotations

from pydantic import BaseModel, Field


class LabelPublic(BaseModel):
    id: int
    name: str
    color: list[int]


class RemappingCreate(BaseModel):
    """Every one of the 13 CARLA labels mapped to a target label name."""

    mapping: dict[str, str] = Field(
        description="source label name -> target label name, all 13 labels",
        examples=[
            {
                "None": "None",
                "Buildings": "Other",
                "Fences": "Fences",
                "Other": "Other",
                "Pedestrians": "Other",
                "Poles": "Fences",
                "RoadLines": "RoadLines",
                "Roads": "Roads",
                "Sidewalks": "Sidewalks",
                "Vegetation": "Other",
                "Vehicles": "Vehicles",
                "Walls": "Other",
                "TrafficSigns": "Fences",
            }
        ],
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
