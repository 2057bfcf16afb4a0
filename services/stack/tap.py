"""`slr tap`: print every slr message on matching keys, one line each; name malformed ones."""

from __future__ import annotations

import json
from dataclasses import fields, is_dataclass
from typing import Any

import numpy as np

from services.core.messages import decode
from services.core.wire import DecodeError, JsonMessage


def summarise_array(array: np.ndarray) -> str:
    if array.size == 0:
        return f"{array.dtype}{list(array.shape)}"
    return f"{array.dtype}{list(array.shape)} min={array.min():.4g} max={array.max():.4g}"


def summarise(message: Any) -> dict[str, Any]:
    """A JSON-friendly summary: scalars as they are, arrays by dtype, shape, min and max."""
    if isinstance(message, JsonMessage):
        return {"schema": message.SCHEMA, **message.model_dump(mode="json")}
    if is_dataclass(message):
        out: dict[str, Any] = {"schema": type(message).SCHEMA}
        for f in fields(message):
            value = getattr(message, f.name)
            if isinstance(value, np.ndarray):
                out[f.name] = summarise_array(value)
            elif is_dataclass(value):
                out[f.name] = value.__dict__
            else:
                out[f.name] = value
        return out
    raise TypeError(f"not an slr message: {type(message).__name__}")


def describe(key: str, payload: bytes, encoding: str) -> tuple[bool, str]:
    """(ok, line) for one sample."""
    try:
        message = decode(payload, encoding if ";" in encoding else None)
    except DecodeError as error:
        return False, f"MALFORMED {key} ({encoding}, {len(payload)} bytes): {error}"
    summary = summarise(message)
    schema = summary.pop("schema")
    body = " ".join(
        f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in summary.items()
    )
    return True, f"{key} {schema} {body}"
