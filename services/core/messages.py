"""The messages that cross the bus: the array messages (Frame, Latent), the JSON messages, and
the registry of their codecs that decodes any of them (`decode`). Schemas only ever gain fields;
a breaking change bumps the version. Imports labels, the wire codec, the camera and the collect
spec.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_serializer

from services.core.camera import LANE_FOLLOW, Camera, check_command
from services.core.collect_spec import CollectSpec
from services.core.labels import NUM_CARLA_LABELS
from services.core.topics import CHUNK
from services.core.wire import (
    JSON,
    SAFETENSORS,
    Codec,
    DecodeError,
    JsonMessage,
    check_count,
    check_finite,
    check_not_negative,
    check_schema,
    check_sim_id,
    check_steer,
    expect_array,
    looks_like_schema,
    pack_safetensors,
    read_metadata,
    schema_of_encoding,
    sniff_schema,
    split_schema,
    unpack_safetensors,
    write_metadata,
)


def check_num_classes(name: str, value: int) -> int:
    if not 1 <= value <= NUM_CARLA_LABELS:
        raise DecodeError("range", f"{name}={value} is outside 1..{NUM_CARLA_LABELS}")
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


def sim_chunk(value: str) -> str:
    if not CHUNK.match(value):
        raise ValueError(f"{value!r} is not one key chunk (letters, digits, '_', '-', '.')")
    return value


SteerValue = Field(ge=-1.0, le=1.0, allow_inf_nan=False, strict=True)  # a number, never "0.5"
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
    resets: Count = 0  # times the car was put back on its route (lost past 8 m)
    # the drive's states so far and those in lane, the window of lane_departures (gained
    # fields: absent read as 0, a drive that does not say)
    samples: Count = 0
    in_lane_samples: Count = 0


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
