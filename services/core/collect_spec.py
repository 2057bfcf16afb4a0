"""The collect spec: data-collection episodes a simulator drives, with the vocabulary it is
written in (the towns and CARLA 0.8 weathers the simulator builds, camera sizes, paints), and
the JSON numbers of specs and requests. Imports the camera module only.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from annotated_types import Ge, Le
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from services.core.camera import (
    CAMERA_KINDS,
    DEFAULT_PAINT,
    PAINT_PROFILES,
    Camera,
    check_camera_kind,
    check_paint,
)

COLLECT_SIZES = ((200, 88), (800, 600))  # the smallest and largest camera a spec may ask for
(MIN_WIDTH, MIN_HEIGHT), (MAX_WIDTH, MAX_HEIGHT) = COLLECT_SIZES
SEED_MAX = 2**32 - 1  # numpy's legacy seeding takes no more


def integral(value: Any) -> Any:
    """JSON's integers include 5.0; true and "5" are not numbers."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


# numbers in specs and requests are JSON numbers as JSON Schema reads them
Count = Annotated[int, Strict(), BeforeValidator(integral)]
Real = Annotated[float, Strict(), Field(allow_inf_nan=False)]
WeatherId = Annotated[int, Strict(), Ge(0), Le(14), BeforeValidator(integral)]  # CARLA 0.8's
TOWN_PATTERN = r"^(Town01|Town02|procedural:[0-9]{1,18})$"  # the towns the simulator builds
# CARLA's road networks the simulator ships (services/simulator/towns/); procedural:<seed> besides
CARLA_TOWNS = ("Town01", "Town02")
# CARLA 0.8's WeatherId order: a spec names a weather by its index here or by its name
WEATHER_NAMES = (
    "Default",
    "ClearNoon",
    "CloudyNoon",
    "WetNoon",
    "WetCloudyNoon",
    "MidRainyNoon",
    "HardRainNoon",
    "SoftRainNoon",
    "ClearSunset",
    "CloudySunset",
    "WetSunset",
    "WetCloudySunset",
    "MidRainSunset",
    "HardRainSunset",
    "SoftRainSunset",
)


def check_town_name(name: str) -> str:
    """The name if it is a town the simulator builds; ValueError naming the choices otherwise."""
    if name in CARLA_TOWNS:
        return name
    kind, sep, seed = name.partition(":")
    if kind == "procedural" and sep and seed.isdigit():
        return name
    raise ValueError(
        f"unknown town {name!r}: expected {', '.join(CARLA_TOWNS)} or procedural:<seed>"
    )


def weather_id(ref: int | str) -> int:
    """The CARLA 0.8 weather id of `ref`: an id (`3`, `"3"`) or a name (`WetNoon`, any case)."""
    if isinstance(ref, int) or str(ref).isdigit():
        key = int(ref)
        if not 0 <= key < len(WEATHER_NAMES):
            raise ValueError(f"weather id {key} is not one of CARLA 0.8's 0..14")
        return key
    for key, name in enumerate(WEATHER_NAMES):
        if name.lower() == str(ref).lower():
            return key
    raise ValueError(f"unknown weather {ref!r}; known: {', '.join(WEATHER_NAMES)}")


def parse_size(text: str) -> tuple[int, int]:
    """'200x88' -> (200, 88)."""
    width, sep, height = str(text).lower().partition("x")
    if not sep or not width.strip().isdigit() or not height.strip().isdigit():
        raise ValueError(f"size {text!r} is not WIDTHxHEIGHT, e.g. 200x88")
    return int(width), int(height)


def parse_weathers(text: str) -> tuple[int, ...]:
    """'1,3,WetNoon' -> (1, 3, 3)."""
    return tuple(weather_id(part.strip()) for part in text.split(",") if part.strip())


class CollectSpec(BaseModel):
    """Data-collection episodes, deterministic from the seed: what `slr simulate` drives, what
    `SimCommand(collect)` asks a simulator for and what `POST /datasets` records.

    `size` ("WIDTHxHEIGHT") spells width and height, `weather` or a comma-separated string
    ("1,WetNoon") spells weathers. Sent to a simulator, only the fields set travel: the others
    take the simulator's own settings (town, weathers, seed, size, speed, paint, camera)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: Count = Field(ge=1)
    seed: Count = Field(default=0, ge=0, le=SEED_MAX)
    town: str = Field(default="Town01", pattern=TOWN_PATTERN)
    weathers: tuple[WeatherId, ...] = Field(default=(1,), min_length=1, max_length=64)
    # fraction of episodes with steering noise (CARLA's collector: ~20%)
    noise: Real = Field(default=0.2, ge=0.0, le=1.0)
    # fraction of frames the camera sees from beside the car's pose (shifted up to 1 m, turned
    # up to 15 degrees), labelled with the expert's steer from there
    offset_share: Real = Field(default=0.5, ge=0.0, le=1.0)
    episode_frames: Count = Field(default=200, ge=1, le=100_000)
    # simulation ticks from one recorded frame to the next: three times the road, and the
    # junctions, for the same frames (the car drives every tick; every third is recorded)
    frame_stride: Count = Field(default=3, ge=1, le=100)
    width: Count = Field(default=200, ge=MIN_WIDTH, le=MAX_WIDTH)
    height: Count = Field(default=88, ge=MIN_HEIGHT, le=MAX_HEIGHT)
    speed_mps: Real = Field(default=6.0, ge=0.5, le=30.0)
    # traffic and pedestrians spawned per episode, bounded so a frame stays quick to render
    vehicles: Count = Field(default=25, ge=0, le=200)
    pedestrians: Count = Field(default=40, ge=0, le=400)
    paint: Literal[PAINT_PROFILES] = DEFAULT_PAINT  # road paint profile
    camera: Literal[CAMERA_KINDS] = "auto"  # auto: corl2017 at 200x88, else pinhole

    @model_validator(mode="before")
    @classmethod
    def read_spellings(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data = dict(data)
        if "size" in data:  # width or height given as well wins
            width, height = parse_size(str(data.pop("size")))
            data.setdefault("width", width)
            data.setdefault("height", height)
        if "weather" in data:
            data["weathers"] = data.pop("weather")
        if isinstance(data.get("weathers"), str):
            data["weathers"] = parse_weathers(data["weathers"])
        return data

    @field_validator("town", "paint", "camera", mode="before")
    @classmethod
    def known_name(cls, value: Any, info: ValidationInfo) -> Any:
        """An unknown town, paint or camera is refused naming the known ones (the bounds and
        patterns of the fields refuse the rest)."""
        if isinstance(value, str):
            if info.field_name == "town":
                check_town_name(value)
            elif info.field_name == "paint":
                check_paint(value)
            else:
                check_camera_kind(value)
        return value

    @property
    def render_camera(self) -> Camera:
        return Camera.of_kind(self.camera, self.width, self.height)

    @property
    def episodes(self) -> int:
        return math.ceil(self.frames / self.episode_frames)

    def with_defaults(self, **defaults: Any) -> CollectSpec:
        """This spec, its unset fields taken from `defaults` (a simulator's settings)."""
        return CollectSpec.model_validate(defaults | self.model_dump(exclude_unset=True))


def validation_message(err: ValidationError) -> str:
    """A pydantic error as one line a user reads: each problem, naming its field."""
    problems = []
    for problem in err.errors():
        message = str(problem["msg"]).removeprefix("Value error, ")
        where = ".".join(str(p) for p in problem["loc"])
        problems.append(f"{where}: {message}" if where else message)
    return "; ".join(problems)
