"""What a frame shows and how it was taken: the camera on the ego vehicle, the road paint
profiles and the route's high-level commands (CoRL2017's directions). Imports the wire codec
(`DecodeError`) only.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from functools import cached_property, lru_cache

from services.core.wire import DecodeError

CAMERA_KINDS = ("auto", "corl2017", "pinhole")
# Road paint a frame shows (services/simulator/paint.py): CARLA 0.8's or 0.9.5+'s Town01/Town02.
PAINT_PROFILES = ("carla08", "carla09")
DEFAULT_PAINT = "carla08"
LEGACY_PAINT = "carla09"  # the paint of a dataset whose file names none


def check_camera_kind(kind: str) -> str:
    if kind not in CAMERA_KINDS:
        raise ValueError(f"unknown camera {kind!r}; known: {', '.join(CAMERA_KINDS)}")
    return kind


def check_paint(name: str) -> str:
    if name not in PAINT_PROFILES:
        raise ValueError(f"unknown paint profile {name!r}; known: {', '.join(PAINT_PROFILES)}")
    return name


CORL2017_SENSOR = (800, 600)  # CARLA's camera in CoRL2017's data collection
CORL2017_ROWS = (115, 510)  # imitation-learning's agent: image_cut = [115, 510]


@dataclass(frozen=True)
class Camera:
    """A camera on the ego vehicle (CoRL2017 mount by default): a pinhole sensor of
    `sensor_width` x `sensor_height` (default: the frame's own size), of which rows
    `crop_top` .. `crop_bottom` are kept and resized to `width` x `height`.

    The plain pinhole has square pixels; CoRL2017's 200x88 is the 800x600 sensor cut to rows
    115..510 and resized, so its pixels are 4.0 wide by 4.49 tall in the sensor."""

    width: int = 200
    height: int = 88
    fov_deg: float = 100.0
    x_m: float = 2.0
    z_m: float = 1.4
    pitch_deg: float = -15.0
    sensor_width: int | None = None
    sensor_height: int | None = None
    crop_top: int = 0
    crop_bottom: int | None = None

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera size {self.width}x{self.height} is not positive")
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"camera fov_deg {self.fov_deg} is outside (0, 180)")
        if self.sensor_size[0] < 1 or self.sensor_size[1] < 1:
            raise ValueError(f"camera sensor {self.sensor_size} is not positive")
        top, bottom = self.crop_rows
        if not 0 <= top < bottom <= self.sensor_size[1]:
            raise ValueError(
                f"camera crop rows {top}..{bottom} are not inside the sensor's "
                f"{self.sensor_size[1]} rows"
            )

    @classmethod
    def corl2017(cls, width: int = 200, height: int = 88) -> Camera:
        """CoRL2017's frames: CARLA's 800x600 FOV 100 image, rows 115..510, resized."""
        return cls(
            width=width,
            height=height,
            sensor_width=CORL2017_SENSOR[0],
            sensor_height=CORL2017_SENSOR[1],
            crop_top=CORL2017_ROWS[0],
            crop_bottom=CORL2017_ROWS[1],
        )

    @classmethod
    def of_kind(cls, kind: str, width: int, height: int) -> Camera:
        """`corl2017`, `pinhole`, or `auto`: corl2017 at 200x88 (CIL's size), else pinhole."""
        check_camera_kind(kind)
        if kind == "corl2017" or (kind == "auto" and (width, height) == (200, 88)):
            return cls.corl2017(width, height)
        return cls(width=width, height=height)

    @property
    def sensor_size(self) -> tuple[int, int]:
        return (self.sensor_width or self.width, self.sensor_height or self.height)

    @property
    def crop_rows(self) -> tuple[int, int]:
        return (self.crop_top, self.crop_bottom or self.sensor_size[1])

    @property
    def kind(self) -> str:
        """`corl2017`, `pinhole` (the whole sensor, square pixels), or `resized`."""
        if self == Camera.corl2017(self.width, self.height):
            return "corl2017"
        if self.sensor_size == (self.width, self.height) and self.crop_rows == (0, self.height):
            return "pinhole"
        return "resized"

    @property
    def sensor_focal_px(self) -> float:
        return self.sensor_size[0] / (2.0 * math.tan(math.radians(self.fov_deg) / 2.0))

    @property
    def focal_px(self) -> float:
        """Horizontal focal length in frame pixels (fx)."""
        return self.sensor_focal_px * self.width / self.sensor_size[0]

    @property
    def focal_y_px(self) -> float:
        top, bottom = self.crop_rows
        return self.sensor_focal_px * self.height / (bottom - top)

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy) in frame pixels: the sensor's centre, moved by the crop."""
        top, bottom = self.crop_rows
        return self.width / 2.0, (self.sensor_size[1] / 2.0 - top) * self.height / (bottom - top)

    # A stream carries one camera for its whole life: its JSON is computed once per instance
    # (cached_property writes the instance dict, so the frozen dataclass allows it).
    @cached_property
    def json_text(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> Camera:
        return camera_from_json(text)


@lru_cache(maxsize=64)
def camera_from_json(text: str) -> Camera:
    try:
        return Camera(**json.loads(text))
    # JSONDecodeError is a ValueError; the json module recurses per nesting level
    except (TypeError, ValueError, RecursionError) as err:
        raise DecodeError("field", f"camera {text!r} is not a camera ({err})") from None


# CARLA 0.8's planner directions, the CoRL2017 high-level command: which way the route goes
# at the next junction (REACH_GOAL, 0, reads as lane following)
REACH_GOAL, LANE_FOLLOW, TURN_LEFT, TURN_RIGHT, GO_STRAIGHT = 0, 2, 3, 4, 5
COMMANDS = (LANE_FOLLOW, TURN_LEFT, TURN_RIGHT, GO_STRAIGHT)
COMMAND_NAMES = {LANE_FOLLOW: "follow lane", TURN_LEFT: "left", TURN_RIGHT: "right"}
COMMAND_NAMES[GO_STRAIGHT] = "straight"


def command_branch(command: int) -> int:
    """The branch (0..3) of a command-conditioned model that a command selects."""
    return COMMANDS.index(command) if command in COMMANDS else 0


def check_command(name: str, value: int) -> int:
    if value != REACH_GOAL and value not in COMMANDS:
        raise DecodeError("range", f"{name}={value} is not a CARLA 0.8 direction (0, 2..5)")
    return value
