"""Wire schemas: every message that crosses the bus, with its encoder and decoder.

Array messages (Frame, Latent) are safetensors blobs whose scalars travel as strings in
`__metadata__`; small messages are JSON objects. Each carries its schema id (`slr.Name/version`)
in the payload and in the Zenoh encoding, so a tool that never imports slr decodes any message
with `safetensors` or `json` alone. Schemas only ever gain fields; a breaking change bumps the
version. Decoding never trusts the sender: every problem raises `DecodeError` with a `kind`.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields
from enum import StrEnum
from functools import cache, cached_property, lru_cache
from operator import index
from typing import Annotated, Any, ClassVar, Literal, get_type_hints

import numpy as np
import orjson
from annotated_types import Ge, Le
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    field_serializer,
    field_validator,
    model_validator,
)

from services.core.labels import NUM_CARLA_LABELS
from services.core.topics import CHUNK

SAFETENSORS = "application/safetensors"
JSON = "application/json"
MAX_HEADER_BYTES = 1 << 20
HEADER_LENGTH = struct.Struct("<Q")  # safetensors' 8-byte little-endian header length


class DecodeError(ValueError):
    """A payload that is not a valid message. `kind` groups errors for counting and logging."""

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.detail = message


def split_schema(schema: str) -> tuple[str, int]:
    """'slr.Frame/1' -> ('slr.Frame', 1)."""
    name, sep, version = schema.rpartition("/")
    if not sep or not name or not version.isdigit():
        raise DecodeError("schema", f"{schema!r} is not a schema id of the form slr.Name/N")
    return name, int(version)


def check_schema(found: Any, expected: str) -> None:
    if found == expected:
        return
    if not isinstance(found, str):
        raise DecodeError("schema", f"no schema id (expected {expected!r})")
    name, version = split_schema(found)
    expected_name, expected_version = split_schema(expected)
    if name != expected_name:
        raise DecodeError("schema", f"got {found!r}, expected {expected!r}")
    if version != expected_version:
        raise DecodeError("version", f"got {found!r}, this decoder reads {expected!r}")


def check_steer(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise DecodeError("steer_range", f"{name} is {value}, not a finite number")
    if not -1.0 <= value <= 1.0:
        raise DecodeError("steer_range", f"{name}={value} is outside [-1, 1]")
    return value


def check_finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise DecodeError("nan", f"{name} is {value}, not a finite number")
    return value


def check_not_negative(name: str, value: float) -> float:
    check_finite(name, value)
    if value < 0:
        raise DecodeError("range", f"{name}={value} is negative")
    return value


def check_count(name: str, value: int) -> int:
    if value < 0:
        raise DecodeError("range", f"{name}={value} is negative")
    return value


def check_sim_id(name: str, value: str) -> str:
    """A simulator id names keys (`sim/{sim}/frame`, and the stages' outputs): one key chunk."""
    if not CHUNK.match(value):
        raise DecodeError(
            "field", f"{name}={value!r} is not one key chunk (letters, digits, '_', '-', '.')"
        )
    return value


# ---------------------------------------------------------------- safetensors plumbing
# The format is an 8-byte little-endian header length, a JSON header, then the raw tensor bytes.
# safetensors' Python API copies every tensor on save and on load; we write the same bytes with
# one join and read them as zero-copy views. Tests check both directions against safetensors.

DTYPES = {
    np.dtype(np.uint8): "U8",
    np.dtype(np.float32): "F32",
    np.dtype(np.int64): "I64",
    np.dtype(np.float64): "F64",
    np.dtype(np.int32): "I32",
    np.dtype(np.uint16): "U16",
    np.dtype(np.float16): "F16",
    np.dtype(np.int8): "I8",
    np.dtype(np.int16): "I16",
    np.dtype(np.bool_): "BOOL",
}
NUMPY_DTYPES = {code: dtype for dtype, code in DTYPES.items()}
METADATA_OPEN = b'{"__metadata__":'
REUSED_BUFFER_MIN_BYTES = 256 * 1024  # below this, malloc reuses freed blocks: no faults
PADDING = tuple(b" " * n for n in range(8))


@dataclass(frozen=True)
class TensorTable:
    """The tensor entries of a header, for one layout of (name, dtype, shape)."""

    ending: bytes  # the JSON members after the metadata, and the header's closing brace
    data_bytes: int


@lru_cache(maxsize=256)  # a stream's layout never changes: each table is built once
def tensor_table(layout: tuple[tuple[str, np.dtype, tuple[int, ...]], ...]) -> TensorTable:
    members, offset = [], 0
    for name, dtype, shape in layout:
        nbytes = dtype.itemsize * math.prod(shape)
        entry = {
            "dtype": DTYPES[dtype],
            "shape": list(shape),
            "data_offsets": [offset, offset + nbytes],
        }
        members.append(b"," + orjson.dumps(name) + b":" + orjson.dumps(entry))
        offset += nbytes
    return TensorTable(b"".join(members) + b"}", offset)


def pack_safetensors(
    tensors: dict[str, np.ndarray], metadata: dict[str, str], out: bytearray | None = None
) -> bytes | bytearray:
    """The safetensors bytes of `tensors` with `metadata`. With `out`, large payloads are
    written into that buffer (resized to fit) and it is returned: a publisher reuses one buffer
    per stream, because a fresh megabyte-sized payload per message costs page faults that dwarf
    the copy itself. Small ones are joined fresh, which is faster there."""
    arrays = [np.ascontiguousarray(array) for array in tensors.values()]
    table = tensor_table(tuple((n, a.dtype, a.shape) for n, a in zip(tensors, arrays, strict=True)))
    metadata_json = orjson.dumps(metadata)
    head_len = len(METADATA_OPEN) + len(metadata_json) + len(table.ending)
    padding = PADDING[-head_len % 8]  # keep tensor data 8-byte aligned, as safetensors does
    head = [HEADER_LENGTH.pack(head_len + len(padding)), METADATA_OPEN, metadata_json]
    head += [table.ending, padding]
    total = 8 + head_len + len(padding) + table.data_bytes
    if out is None or total < REUSED_BUFFER_MIN_BYTES:  # arrays join through the buffer protocol
        return b"".join([*head, *arrays])
    prefix = b"".join(head)
    if len(out) > total:
        del out[total:]
    elif len(out) < total:
        out.extend(bytes(total - len(out)))
    with memoryview(out) as view:
        view[: len(prefix)] = prefix
        position = len(prefix)
        for array in arrays:
            chunk = memoryview(array).cast("B")
            view[position : position + len(chunk)] = chunk
            position += len(chunk)
    return out


def read_safetensors_header(payload: bytes) -> tuple[dict[str, str], dict[str, dict], int]:
    """(metadata, tensor table, data start) of a safetensors blob, checked against its size."""
    if len(payload) < 8:
        raise DecodeError("truncated", f"{len(payload)} bytes, shorter than a safetensors header")
    header_len = HEADER_LENGTH.unpack_from(payload)[0]
    if header_len > MAX_HEADER_BYTES:
        raise DecodeError("garbage", f"header length {header_len} is not plausible")
    if 8 + header_len > len(payload):
        raise DecodeError("truncated", f"header of {header_len} bytes, payload {len(payload)}")
    try:
        header = orjson.loads(memoryview(payload)[8 : 8 + header_len])
    except orjson.JSONDecodeError as err:
        raise DecodeError("garbage", f"header is not JSON ({err})") from None
    if not isinstance(header, dict):
        raise DecodeError("garbage", "header is not a JSON object")
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict):
        raise DecodeError("garbage", "__metadata__ is not an object")
    data_len = len(payload) - 8 - header_len
    for name, info in header.items():
        offsets = info.get("data_offsets") if isinstance(info, dict) else None
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(map(is_integer, offsets))):
            raise DecodeError("garbage", f"tensor {name!r} has no data offsets")
        if offsets[1] > data_len:
            raise DecodeError(
                "truncated",
                f"tensor {name!r} needs {offsets[1]} data bytes, payload has {data_len}",
            )
    return metadata, header, 8 + header_len


def is_integer(value: Any) -> bool:
    """A JSON integer (a bool is not one, though Python counts it as an int)."""
    return isinstance(value, int) and not isinstance(value, bool)


def load_tensors(payload: bytes, table: dict[str, dict], data_start: int) -> dict[str, np.ndarray]:
    """Zero-copy views of every tensor (read-only where the payload is bytes)."""
    tensors = {}
    for name, info in table.items():
        code = info.get("dtype")
        dtype = NUMPY_DTYPES.get(code) if isinstance(code, str) else None
        if dtype is None:
            raise DecodeError("dtype", f"{name} has unsupported dtype {code!r}")
        shape = info.get("shape")
        if not (isinstance(shape, list) and all(map(is_integer, shape))):
            raise DecodeError("garbage", f"tensor {name!r} has no valid shape")
        shape = tuple(shape)
        begin, end = info["data_offsets"]  # integers: read_safetensors_header checked them
        if (
            end - begin != dtype.itemsize * math.prod(shape)
            or begin < 0
            or min(shape, default=0) < 0
        ):
            raise DecodeError("garbage", f"tensor {name!r}: shape {shape} does not fit its bytes")
        tensors[name] = np.ndarray(shape, dtype, payload, data_start + begin)
    return tensors


def unpack_safetensors(payload: bytes) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """(metadata, zero-copy views of every tensor)."""
    metadata, table, data_start = read_safetensors_header(payload)
    return metadata, load_tensors(payload, table, data_start)


def expect_array(
    tensors: dict[str, np.ndarray], name: str, dtype: np.dtype, ndim: int
) -> np.ndarray:
    if name not in tensors:
        raise DecodeError("shape", f"tensor {name!r} is missing")
    array = tensors[name]
    if array.dtype != dtype:
        raise DecodeError("dtype", f"{name} is {array.dtype}, expected {np.dtype(dtype)}")
    if array.ndim != ndim:
        raise DecodeError("shape", f"{name} has shape {array.shape}, expected {ndim} dimensions")
    return array


class Meta:
    """Typed reads of string metadata, each failure a DecodeError naming the field."""

    def __init__(self, metadata: dict[str, str]):
        self.metadata = metadata

    def text(self, key: str, default: str | None = None) -> str:
        value = self.metadata.get(key, default)
        if value is None:
            raise DecodeError("field", f"metadata field {key!r} is missing")
        return str(value)

    def number(self, key: str, default: float | None = None) -> float:
        raw = self.metadata.get(key)
        if raw is None:
            if default is None:
                raise DecodeError("field", f"metadata field {key!r} is missing")
            return default
        try:
            return float(raw)
        except (TypeError, ValueError):
            raise DecodeError("field", f"metadata field {key!r}={raw!r} is not a number") from None

    def integer(self, key: str, default: int | None = None) -> int:
        raw = self.metadata.get(key)
        if raw is None:
            if default is None:
                raise DecodeError("field", f"metadata field {key!r} is missing")
            return default
        try:
            return int(raw)
        except (TypeError, ValueError):
            raise DecodeError(
                "field", f"metadata field {key!r}={raw!r} is not an integer"
            ) from None

    def camera(self, key: str, default: Camera | None = None) -> Camera:
        if key not in self.metadata and default is not None:
            return default
        return Camera.from_json(self.text(key))


# ---------------------------------------------------------------- array messages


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


# An array message's fields other than its arrays travel in `__metadata__` as strings, each
# written and read by its dataclass field's type: the field declares its name, type and default
# in one place, and `metadata` on the field adds a range `check`.
WRITE: dict[type, Callable[[Any], str]] = {
    int: lambda value: str(index(value)),  # numpy integers too
    float: lambda value: repr(float(value)),  # np.float64's own repr is 'np.float64(0.1)'
    str: str,
    Camera: lambda camera: camera.json_text,
}
READ: dict[type, Callable[[Meta, str, Any], Any]] = {
    int: Meta.integer,
    float: Meta.number,
    str: Meta.text,
    Camera: Meta.camera,
}


@dataclass(frozen=True)
class MetadataField:
    name: str
    type: type  # a key of WRITE and READ
    default: Any  # None: the field is required
    check: Callable[[str, Any], Any] | None


@cache
def metadata_fields(cls: type) -> tuple[MetadataField, ...]:
    """The fields of array message `cls` that travel in its metadata, in declaration order."""
    hints = get_type_hints(cls)
    out = []
    for f in fields(cls):
        if hints[f.name] not in READ:  # an array: it travels as a tensor
            continue
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        default = None if default is MISSING else default
        out.append(MetadataField(f.name, hints[f.name], default, f.metadata.get("check")))
    return tuple(out)


def write_metadata(message: Any) -> dict[str, str]:
    metadata = {"schema": message.SCHEMA}
    for f in metadata_fields(type(message)):
        metadata[f.name] = WRITE[f.type](getattr(message, f.name))
    return metadata


def read_metadata(cls: type, metadata: dict[str, str]) -> dict[str, Any]:
    """The constructor arguments of `cls` its metadata holds; absent fields read as defaults."""
    meta, values = Meta(metadata), {}
    for f in metadata_fields(cls):
        value = READ[f.type](meta, f.name, f.default)
        values[f.name] = value if f.check is None else f.check(f.name, value)
    return values


def check_num_classes(name: str, value: int) -> int:
    if not 1 <= value <= NUM_CARLA_LABELS:
        raise DecodeError("range", f"{name}={value} is outside 1..{NUM_CARLA_LABELS}")
    return value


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


COMMAND = {"check": check_command}
IN_STEER_RANGE = {"check": check_steer}
FINITE = {"check": check_finite}
NOT_NEGATIVE = {"check": check_not_negative}
COUNT = {"check": check_count}
SIM_ID = {"check": check_sim_id}


@dataclass(slots=True)  # not frozen: a frozen init costs a setattr per field
class Frame:
    """One camera frame: RGB and the CARLA 0.8 semantic map of the same pose and instant."""

    SCHEMA = "slr.Frame/1"

    rgb: np.ndarray  # (H, W, 3) uint8
    semantic: np.ndarray  # (H, W) uint8, CARLA 0.8 ids 0..12
    sim: str = field(metadata=SIM_ID)
    seq: int = field(metadata=COUNT)
    sim_time_s: float = field(metadata=FINITE)
    # clean expert command in [-1, 1]: the label
    steer_expert: float = field(default=0.0, metadata=IN_STEER_RANGE)
    # what drove the car (noisy or learned) in [-1, 1]
    steer_applied: float = field(default=0.0, metadata=IN_STEER_RANGE)
    speed_mps: float = field(default=0.0, metadata=NOT_NEGATIVE)
    weather: int = 1
    town: str = ""
    pose_x_m: float = field(default=0.0, metadata=FINITE)
    pose_y_m: float = field(default=0.0, metadata=FINITE)
    pose_yaw_rad: float = field(default=0.0, metadata=FINITE)
    camera: Camera = field(default_factory=Camera)  # travels as its JSON text
    # data-collection episode (gained field: absent reads as 0)
    episode: int = field(default=0, metadata=COUNT)
    paint: str = ""  # road paint profile of the world (gained field: absent reads as "")
    # the route's high-level command (gained field: absent reads as lane following)
    command: int = field(default=LANE_FOLLOW, metadata=COMMAND)

    def encode(self, out: bytearray | None = None) -> bytes | bytearray:
        tensors = {
            "rgb": np.ascontiguousarray(self.rgb, np.uint8),
            "semantic": np.ascontiguousarray(self.semantic, np.uint8),
        }
        return pack_safetensors(tensors, write_metadata(self), out)

    @classmethod
    def decode(cls, payload: bytes) -> Frame:
        metadata, tensors = unpack_safetensors(payload)
        check_schema(metadata.get("schema"), cls.SCHEMA)
        rgb = expect_array(tensors, "rgb", np.uint8, 3)
        semantic = expect_array(tensors, "semantic", np.uint8, 2)
        if rgb.shape[2] != 3:
            raise DecodeError("shape", f"rgb has shape {rgb.shape}, expected (H, W, 3)")
        if 0 in rgb.shape:
            raise DecodeError("shape", f"rgb has shape {rgb.shape}: a frame has pixels")
        if rgb.shape[:2] != semantic.shape:
            raise DecodeError(
                "size_mismatch", f"rgb is {rgb.shape[:2]} but semantic is {semantic.shape}"
            )
        check_label_range(semantic, NUM_CARLA_LABELS)
        return cls(rgb=rgb, semantic=semantic, **read_metadata(cls, metadata))


def check_label_range(label_map: np.ndarray, num_classes: int) -> None:
    if label_map.size and int(label_map.max()) >= num_classes:
        raise DecodeError(
            "label_range",
            f"label id {int(label_map.max())} in semantic map; valid ids are 0..{num_classes - 1}",
        )


@dataclass(slots=True)  # not frozen: a frozen init costs a setattr per field
class Latent:
    """Perception output for one frame: the latent vector and, optionally, its decoded map."""

    SCHEMA = "slr.Latent/1"

    latent: np.ndarray  # (D,) float32
    sim: str = field(metadata=SIM_ID)
    seq: int = field(metadata=COUNT)
    sim_time_s: float = field(metadata=FINITE)
    model: str = ""  # absent reads as ""
    remapping: str = ""  # absent reads as ""
    # size of the label set the map is in
    num_classes: int = field(default=NUM_CARLA_LABELS, metadata={"check": check_num_classes})
    semantic: np.ndarray | None = None  # (H, W) uint8 in the remapping's compact ids
    # passed through from the frame, for evaluation
    steer_expert: float = field(default=0.0, metadata=IN_STEER_RANGE)
    # passed through from the frame: control's branch (gained field: absent reads as 2)
    command: int = field(default=LANE_FOLLOW, metadata=COMMAND)

    def encode(self, out: bytearray | None = None) -> bytes | bytearray:
        tensors = {"latent": np.ascontiguousarray(self.latent, dtype=np.float32)}
        if self.semantic is not None:
            tensors["semantic"] = np.ascontiguousarray(self.semantic, dtype=np.uint8)
        return pack_safetensors(tensors, write_metadata(self), out)

    @classmethod
    def decode(cls, payload: bytes) -> Latent:
        metadata, tensors = unpack_safetensors(payload)
        check_schema(metadata.get("schema"), cls.SCHEMA)
        latent = expect_array(tensors, "latent", np.float32, 1)
        if not latent.size:
            raise DecodeError("shape", "latent is empty")
        if not np.isfinite(latent).all():
            raise DecodeError("nan", "latent holds NaN or infinite values")
        values = read_metadata(cls, metadata)
        semantic = None
        if "semantic" in tensors:
            semantic = expect_array(tensors, "semantic", np.uint8, 2)
            check_label_range(semantic, values["num_classes"])
        return cls(latent=latent, semantic=semantic, **values)


# ---------------------------------------------------------------- JSON messages


class JsonMessage(BaseModel):
    """Base of the JSON messages: `schema` is the first field; unknown fields are ignored so
    newer senders (schemas only gain fields) stay readable."""

    model_config = ConfigDict(populate_by_name=True, extra="ignore", frozen=True)
    SCHEMA: ClassVar[str] = ""

    def encode(self) -> bytes:
        body = {"schema": self.SCHEMA, **self.model_dump(mode="json")}
        return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()

    @classmethod
    def decode(cls, payload: bytes) -> JsonMessage:
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            kind = "truncated" if payload[:1] == b"{" and not payload.endswith(b"}") else "garbage"
            raise DecodeError(kind, f"not a JSON object ({err})") from None
        except RecursionError:  # the json module recurses per nesting level
            raise DecodeError("garbage", "JSON nested too deep") from None
        if not isinstance(body, dict):
            raise DecodeError("garbage", "not a JSON object")
        check_schema(body.pop("schema", None), cls.SCHEMA)
        try:
            return cls.model_validate(body)
        except ValidationError as err:
            problem = err.errors()[0]
            where = ".".join(str(p) for p in problem["loc"])
            kind = json_error_kind(where, problem["type"])
            raise DecodeError(kind, f"{where}: {problem['msg']}") from None


STEER_FIELDS = ("steer", "steer_applied", "steer_expert")
BOUND_ERRORS = ("greater_than", "greater_than_equal", "less_than", "less_than_equal")


def json_error_kind(where: str, error_type: str) -> str:
    """The DecodeError kind of a field a JSON message refused, as the array messages name it."""
    if where in STEER_FIELDS:
        return "steer_range"
    if error_type == "finite_number":
        return "nan"
    if error_type in BOUND_ERRORS:
        return "range"
    return "field"


def sim_chunk(value: str) -> str:
    if not CHUNK.match(value):
        raise ValueError(f"{value!r} is not one key chunk (letters, digits, '_', '-', '.')")
    return value


SteerValue = Field(ge=-1.0, le=1.0, allow_inf_nan=False)
SimId = Annotated[str, AfterValidator(sim_chunk)]  # it names keys, as the array messages' sim
Finite = Annotated[float, Field(allow_inf_nan=False)]
NotNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Count = Annotated[int, Field(ge=0)]


class Steering(JsonMessage):
    """A steering command for frame `seq` of simulator `sim`."""

    SCHEMA = "slr.Steering/1"

    sim: SimId
    seq: Count
    steer: float = SteerValue
    sim_time_s: float = Field(default=0.0, allow_inf_nan=False)
    model: str = ""  # which control model produced it ("expert" for the simulator's own)


class DriveState(JsonMessage):
    """Ego state and lane-keeping metrics, published by the simulator each tick."""

    SCHEMA = "slr.DriveState/1"

    sim: SimId
    seq: Count
    sim_time_s: Finite
    town: str = ""
    weather: int = 1
    x_m: Finite = 0.0
    y_m: Finite = 0.0
    yaw_rad: Finite = 0.0
    speed_mps: NotNegative = 0.0
    steer_applied: float = SteerValue
    driver: str = "expert"  # expert | bus (closed loop on received steering)
    lateral_deviation_m: Finite = 0.0
    in_lane: bool = True
    distance_m: NotNegative = 0.0
    lane_departures: Count = 0
    offroad_events: Count = 0
    expert_takeovers: Count = 0


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"
    INTERRUPTED = "interrupted"


class JobEvent(JsonMessage):
    """Status and progress of a long job of the analysis service."""

    SCHEMA = "slr.JobEvent/1"

    job: str
    kind: str
    status: JobStatus
    progress: float = Field(ge=0.0, le=1.0, allow_inf_nan=False)
    message: str = ""
    result: dict[str, Any] | None = None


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
    episode_frames: Count = Field(default=200, ge=1, le=100_000)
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


class SimCommand(JsonMessage):
    """A request to a simulator: `collect` runs the data-collection episodes of `spec` (only its
    set fields travel; the simulator's settings fill the rest), published reliably; `status`."""

    SCHEMA = "slr.SimCommand/1"

    action: Literal["collect", "status"]
    spec: CollectSpec | None = None

    @field_serializer("spec")
    def only_set_fields(self, spec: CollectSpec | None) -> dict[str, Any] | None:
        return None if spec is None else spec.model_dump(mode="json", exclude_unset=True)


class SimReply(JsonMessage):
    SCHEMA = "slr.SimReply/1"

    ok: bool
    message: str = ""
    first_seq: int | None = None  # collected frames carry seq first_seq .. first_seq+frames-1
    frames: int = 0
    status: dict[str, Any] = Field(default_factory=dict)


class RemapCommand(JsonMessage):
    """Switch perception and control to the models trained for remapping table `name`."""

    SCHEMA = "slr.RemapCommand/1"

    name: str


class RemapReply(JsonMessage):
    SCHEMA = "slr.RemapReply/1"

    ok: bool
    service: str
    remapping: str  # the table in use after the request
    model: str = ""
    message: str = ""


class SubscriptionStatus(BaseModel):
    """One subscription of a service: its queue and what became of every sample it received
    (`received` = `delivered` + malformed + `dropped` + `queued`, once its consumer decoded
    what it took)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    key_expr: str
    delivery: str  # latest | reliable
    depth: int  # samples a latest ring keeps
    queued: int
    queued_bytes: int
    received: int
    delivered: int  # decoded and used by the service
    dropped: int  # overwritten in a latest ring before the service took them
    malformed: dict[str, int] = Field(default_factory=dict)  # per DecodeError kind


class ServiceStatus(JsonMessage):
    """What a service counts, as its status queryable answers it."""

    SCHEMA = "slr.ServiceStatus/1"

    service: str
    instance: str
    pid: int
    uptime_s: float
    rss_bytes: int
    open_fds: int
    threads: int
    declared: int  # publishers, subscriptions, queryables and tokens its session holds
    malformed: dict[str, int] = Field(default_factory=dict)  # samples, requests and replies
    malformed_requests: dict[str, int] = Field(default_factory=dict)  # queries among them
    subscriptions: list[SubscriptionStatus] = Field(default_factory=list)

    @property
    def queued(self) -> int:
        return sum(s.queued for s in self.subscriptions)

    @property
    def dropped(self) -> int:
        return sum(s.dropped for s in self.subscriptions)


# ---------------------------------------------------------------- registry of codecs


@dataclass(frozen=True)
class Codec:
    schema: str
    format: Literal["application/safetensors", "application/json"]
    decode: Callable[[bytes], Any]

    @property
    def encoding(self) -> str:
        """The Zenoh encoding string: format and schema."""
        return f"{self.format};{self.schema}"


MESSAGE_TYPES: tuple[type, ...] = (
    Frame,
    Latent,
    Steering,
    DriveState,
    JobEvent,
    SimCommand,
    SimReply,
    RemapCommand,
    RemapReply,
    ServiceStatus,
)
ARRAY_MESSAGES = (Frame, Latent)  # safetensors payloads, encodable into a reused buffer
CODECS: dict[str, Codec] = {
    t.SCHEMA: Codec(t.SCHEMA, SAFETENSORS if t in ARRAY_MESSAGES else JSON, t.decode)
    for t in MESSAGE_TYPES
}


def codec_for(message: Any) -> Codec:
    return CODECS[type(message).SCHEMA]


def schema_of_encoding(encoding: str) -> str | None:
    """'application/json;slr.Steering/1' -> 'slr.Steering/1'."""
    _, sep, schema = encoding.partition(";")
    return schema if sep and schema else None


def looks_like_schema(text: str) -> bool:
    """'slr.Steering/1' is a schema id; an encoding's other parameters ('charset=utf-8') are not."""
    name, sep, version = text.rpartition("/")
    return bool(sep and name and version.isdigit())


def sniff_schema(payload: bytes) -> str:
    """The schema id written inside a payload (JSON field or safetensors metadata)."""
    if payload[:1] == b"{":
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
            raise DecodeError("garbage", f"not a JSON object ({err})") from None
        schema = body.get("schema") if isinstance(body, dict) else None
    else:
        schema = read_safetensors_header(payload)[0].get("schema")
    if not isinstance(schema, str):
        raise DecodeError("schema", "payload names no schema")
    return schema


def decode(payload: bytes, encoding: str | None = None, expected: str | None = None) -> Any:
    """Decode any slr message. The schema comes from `expected`, else the Zenoh encoding, else
    the payload itself; the payload's own schema id must agree."""
    named = schema_of_encoding(encoding) if encoding else None
    if expected is not None and named is not None and looks_like_schema(named):
        try:
            check_schema(named, expected)
        except DecodeError as err:
            raise DecodeError(
                err.kind, f"the encoding names {named!r}, this key carries {expected!r}"
            ) from None
    schema = expected or named
    if schema is None:
        schema = sniff_schema(payload)
    codec = CODECS.get(schema)
    if codec is not None:
        return codec.decode(payload)
    name, _ = split_schema(schema)
    known = [s for s in CODECS if split_schema(s)[0] == name]
    kind = "version" if known else "schema"
    raise DecodeError(kind, f"no decoder for {schema!r}; known: {', '.join(CODECS)}")
