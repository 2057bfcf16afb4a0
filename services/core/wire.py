"""The wire codec: how a message becomes bytes and back, for every message of the bus.

Array messages are safetensors blobs whose scalars travel as strings in `__metadata__`, each
written and read by its dataclass field's type; small messages are JSON objects (`JsonMessage`).
Each carries its schema id (`slr.Name/version`) in the payload and in the Zenoh encoding, so a
tool that never imports slr decodes any message with `safetensors` or `json` alone. Decoding
never trusts the sender: every problem raises `DecodeError` with a `kind`. The messages
themselves, and the registry that decodes any of them, are in `messages.py`. Imports only the
key-chunk rule of `topics.py`.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields
from functools import cache, lru_cache
from operator import attrgetter, index
from typing import Any, ClassVar, Literal, get_type_hints

import numpy as np
import orjson
from pydantic import BaseModel, ConfigDict, ValidationError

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
        return self._converted(key, default, float, "a number")

    def integer(self, key: str, default: int | None = None) -> int:
        return self._converted(key, default, int, "an integer")

    def _converted(self, key: str, default: Any, convert: Callable[[str], Any], what: str) -> Any:
        raw = self.metadata.get(key)
        if raw is None:
            if default is None:
                raise DecodeError("field", f"metadata field {key!r} is missing")
            return default
        try:
            return convert(raw)
        except (TypeError, ValueError):
            raise DecodeError("field", f"metadata field {key!r}={raw!r} is not {what}") from None

    def parsed(self, key: str, default: Any, parse: Callable[[str], Any]) -> Any:
        """`parse` of a text field (a Camera's JSON); absent, `default` when there is one."""
        if key not in self.metadata and default is not None:
            return default
        return parse(self.text(key))


# An array message's fields other than its arrays travel in `__metadata__` as strings, each
# written and read by its dataclass field's type: the field declares its name, type and default
# in one place, and `metadata` on the field adds a range `check`.
WRITE: dict[type, Callable[[Any], str]] = {
    int: lambda value: str(index(value)),  # numpy integers too
    float: lambda value: repr(float(value)),  # np.float64's own repr is 'np.float64(0.1)'
    str: str,
}
READ: dict[type, Callable[[Meta, str, Any], Any]] = {
    int: Meta.integer,
    float: Meta.number,
    str: Meta.text,
}


def metadata_codec(
    kind: Any,
) -> tuple[Callable[[Any], str], Callable[[Meta, str, Any], Any]] | None:
    """(write, read) of a field of type `kind` in the metadata; None for an array (a tensor).
    A type with `json_text` and a `from_json` classmethod (a Camera) travels as its JSON text."""
    if kind in READ:
        return WRITE[kind], READ[kind]
    if isinstance(kind, type) and hasattr(kind, "from_json") and hasattr(kind, "json_text"):
        parse = kind.from_json
        return attrgetter("json_text"), lambda meta, key, default: meta.parsed(key, default, parse)
    return None


@dataclass(frozen=True)
class MetadataField:
    name: str
    write: Callable[[Any], str]
    read: Callable[[Meta, str, Any], Any]
    default: Any  # None: the field is required
    check: Callable[[str, Any], Any] | None


@cache
def metadata_fields(cls: type) -> tuple[MetadataField, ...]:
    """The fields of array message `cls` that travel in its metadata, in declaration order."""
    hints = get_type_hints(cls)
    out = []
    for f in fields(cls):
        codec = metadata_codec(hints[f.name])
        if codec is None:  # an array: it travels as a tensor
            continue
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        default = None if default is MISSING else default
        out.append(MetadataField(f.name, *codec, default, f.metadata.get("check")))
    return tuple(out)


def write_metadata(message: Any) -> dict[str, str]:
    metadata = {"schema": message.SCHEMA}
    for f in metadata_fields(type(message)):
        metadata[f.name] = f.write(getattr(message, f.name))
    return metadata


def read_metadata(cls: type, metadata: dict[str, str]) -> dict[str, Any]:
    """The constructor arguments of `cls` its metadata holds; absent fields read as defaults."""
    meta, values = Meta(metadata), {}
    for f in metadata_fields(cls):
        value = f.read(meta, f.name, f.default)
        values[f.name] = value if f.check is None else f.check(f.name, value)
    return values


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


# ---------------------------------------------------------------- schema ids and encodings


@dataclass(frozen=True)
class Codec:
    schema: str
    format: Literal["application/safetensors", "application/json"]
    decode: Callable[[bytes], Any]

    @property
    def encoding(self) -> str:
        """The Zenoh encoding string: format and schema."""
        return f"{self.format};{self.schema}"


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
