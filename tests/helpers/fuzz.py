"""Malformed samples for the live keys, seeded: random bytes, truncated and mutated valid
payloads, wrong schema ids (in the payload and in the encoding) and out-of-range values; and
malformed requests for the queryables.

Each sample carries the DecodeError kind a subscriber of its topic counts it as, found by
decoding it the way `Subscription.recv` does; a candidate that decodes is never handed out, so
every sample is malformed and counts can be compared exactly. Only a mutation, or a wrong schema
drawn as the topic's own, may decode: any other candidate that decodes (garbage, a cut payload,
an out-of-range value, a malformed request), and any exception other than DecodeError, is a bug
of the decoder and is raised.
"""

from __future__ import annotations

import json
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from services.core.messages import (
    CODECS,
    DriveState,
    Frame,
    Latent,
    RemapCommand,
    SimCommand,
    Steering,
    decode,
)
from services.core.topics import FRAME, LATENT, STATE, STEERING, Topic
from services.core.wire import (
    DecodeError,
    pack_safetensors,
    read_safetensors_header,
    write_metadata,
)

FUZZED_TOPICS: tuple[Topic, ...] = (FRAME, LATENT, STEERING, STATE)
STRATEGIES = ("random", "truncated", "mutated", "wrong_schema", "out_of_range")  # `samples`
BAD_SIMS = ("", "a/b", "*", "**", "sim 0", "sim0/frame", "$*")
NON_FINITE = ("nan", "inf", "-inf", "1e400")
ODD_VALUES = (
    None,
    True,
    -1,
    0,
    2.5,
    10**30,
    "",
    "x",
    "F32",
    [],
    [1],
    ["a", "b"],
    [0, None],
    [88, 200, 3.5],
    [-4, -4],
    [[1, 2]],
    {"a": 1},
    "[" * 5000,
)


@dataclass(frozen=True)
class MalformedRequest:
    schema: str  # what the queryable reads
    payload: bytes | None  # None: a query without payload
    kind: str  # the DecodeError kind the service counts


REQUESTS = {
    SimCommand.SCHEMA: SimCommand(action="status"),
    RemapCommand.SCHEMA: RemapCommand(name="paper"),
}
ODD_REQUESTS = (
    {"action": "explode"},
    {"action": "collect", "spec": {"frames": -1}},
    {"action": "collect", "spec": {"frames": 10, "town": "Atlantis"}},
    {"action": "collect", "spec": {"frames": 10, "weather": "99"}},
    {"action": "collect", "spec": {"frames": 10, "size": "1x1"}},
    {"action": "collect", "spec": {"frames": 10, "surprise": 1}},
    {"name": 5},
    {"name": None},
    {"name": ["paper"]},
)


def request_kind(schema: str, payload: bytes | None) -> str | None:
    """The kind a queryable reading `schema` counts the request as; None when it decodes."""
    if payload is None:
        return "field"
    try:
        decode(payload, expected=schema)
    except DecodeError as err:
        return err.kind
    return None


@dataclass(frozen=True)
class Malformed:
    topic: Topic
    payload: bytes
    encoding: str  # the sample's Zenoh encoding
    strategy: str  # one of STRATEGIES
    kind: str  # the DecodeError kind a subscriber of `topic` counts


def kind_of(topic: Topic, payload: bytes, encoding: str) -> str | None:
    """The kind a subscriber of `topic` counts the sample as; None when it decodes."""
    try:
        decode(payload, encoding, topic.schema)
    except DecodeError as err:
        return err.kind
    return None


def valid_messages(sim: str, seed: int = 0) -> dict[str, Any]:
    """One valid message per fuzzed topic, the templates the fuzzer breaks."""
    rng = np.random.default_rng(seed)
    frame = Frame(
        rgb=rng.integers(0, 256, (88, 200, 3), dtype=np.uint8),
        semantic=rng.integers(0, 13, (88, 200), dtype=np.uint8),
        sim=sim,
        seq=5,
        sim_time_s=0.5,
        steer_expert=0.1,
        town="Town01",
        paint="carla08",
    )
    latent = Latent(
        latent=rng.standard_normal(64).astype(np.float32),
        sim=sim,
        seq=5,
        sim_time_s=0.5,
        model="perception:paper:fuzz",
        remapping="paper",
        num_classes=7,
        semantic=rng.integers(0, 7, (88, 200), dtype=np.uint8),
    )
    steering = Steering(sim=sim, seq=5, steer=0.2, sim_time_s=0.5, model="fuzz")
    state = DriveState(sim=sim, seq=5, sim_time_s=0.5, steer_applied=0.2, distance_m=3.0)
    return {FRAME.name: frame, LATENT.name: latent, STEERING.name: steering, STATE.name: state}


class Fuzzer:
    """Malformed samples for the live keys of one simulator."""

    def __init__(self, seed: int, sim: str = "sim0"):
        self.rng = random.Random(seed)
        self.numbers = np.random.default_rng(seed)
        self.valid = valid_messages(sim, seed)
        self.payloads = {name: bytes(message.encode()) for name, message in self.valid.items()}

    def sample(self, topic: Topic, strategy: str | None = None) -> Malformed:
        """One malformed sample for `topic` (of `strategy`, else of a random one)."""
        own_encoding = CODECS[topic.schema].encoding
        for _ in range(1000):
            chosen = strategy or self.rng.choice(STRATEGIES)
            payload, encoding = getattr(self, chosen)(topic)
            encoding = encoding or own_encoding
            kind = kind_of(topic, payload, encoding)
            if kind is not None:
                return Malformed(topic, payload, encoding, chosen, kind)
            if not self.may_decode(topic, chosen, payload, encoding):
                raise AssertionError(f"a {chosen} {topic.name} sample decoded: {payload[:200]!r}")
        raise RuntimeError(f"no malformed {strategy} sample for {topic.name} in 1000 tries")

    def may_decode(self, topic: Topic, strategy: str, payload: bytes, encoding: str) -> bool:
        """Whether a candidate of `strategy` may be a valid message: a mutation can land where
        it changes nothing, and a wrong schema can be drawn as the topic's own encoding over its
        own payload. Garbage, a cut payload and an out-of-range value never are."""
        if strategy == "mutated":
            return True
        own = (self.payloads[topic.name], CODECS[topic.schema].encoding)
        return strategy == "wrong_schema" and (payload, encoding) == own

    def request(self, schema: str) -> MalformedRequest:
        """A malformed request for a queryable that reads `schema`."""
        valid = REQUESTS[schema].encode()
        payload = self.rng.choice(
            [
                lambda: None,
                lambda: self.numbers.integers(0, 256, 64, dtype=np.uint8).tobytes(),
                lambda: valid[: self.rng.randrange(len(valid))],
                lambda: b"[" * 20_000,
                lambda: self.payloads[STEERING.name],
                lambda: valid.replace(b"/1", b"/7"),
                lambda: json.dumps({"schema": schema, **self.rng.choice(ODD_REQUESTS)}).encode(),
            ]
        )()
        kind = request_kind(schema, payload)
        if kind is None:  # every candidate above is malformed
            raise AssertionError(f"a malformed {schema} request decoded: {payload[:200]!r}")
        return MalformedRequest(schema, payload, kind)

    def unusable(self, topic: Topic) -> Malformed:
        """A valid message the live pipeline's models cannot take (a frame of another size, a
        latent of another width): perception and control count it as `model_input`."""
        if topic is FRAME:
            frame: Frame = self.valid[FRAME.name]
            message = replace(frame, rgb=frame.rgb[:44, :100], semantic=frame.semantic[:44, :100])
        elif topic is LATENT:
            latent: Latent = self.valid[LATENT.name]
            message = replace(latent, latent=latent.latent[:10])
        else:
            raise ValueError(f"no model reads {topic.name}")
        payload, encoding = bytes(message.encode()), CODECS[topic.schema].encoding
        assert kind_of(topic, payload, encoding) is None, "an unusable message is a valid one"
        return Malformed(topic, payload, encoding, "model_input", "model_input")

    def samples(self, count: int, topics: tuple[Topic, ...] = FUZZED_TOPICS) -> Iterator[Malformed]:
        """`count` samples, the topics taken in turn."""
        for index in range(count):
            yield self.sample(topics[index % len(topics)])

    # ------------------------------------------------------------ strategies: (payload, encoding)

    def random(self, topic: Topic) -> tuple[bytes, str | None]:
        size = self.rng.choice((0, 1, 7, 8, 64, 512, 4096))
        noise = self.numbers.integers(0, 256, size, dtype=np.uint8).tobytes()
        shapes = [
            noise,
            b"{" + noise,  # starts like JSON
            b"[" * self.rng.randint(1, 50_000),  # nested past any parser's recursion
            len(noise).to_bytes(8, "little") + noise,  # a header length that fits
        ]
        return self.rng.choice(shapes), None

    def truncated(self, topic: Topic) -> tuple[bytes, str | None]:
        payload = self.payloads[topic.name]
        return payload[: self.rng.randrange(len(payload))], None

    def mutated(self, topic: Topic) -> tuple[bytes, str | None]:
        if self.rng.random() < 0.5:
            return self.odd_value(topic), None
        payload = bytearray(self.payloads[topic.name])
        # the header (or the JSON text) is where a flipped byte changes meaning
        span = len(payload) if payload[:1] == b"{" else 8 + int.from_bytes(payload[:8], "little")
        for _ in range(self.rng.randint(1, 8)):
            where = self.rng.randrange(span)
            action = self.rng.random()
            if action < 0.6:
                payload[where] = self.rng.randrange(256)
            elif action < 0.8:
                payload.insert(where, self.rng.randrange(256))
                span += 1
            elif span > 1:
                del payload[where]
                span -= 1
        return bytes(payload), None

    def wrong_schema(self, topic: Topic) -> tuple[bytes, str | None]:
        own = self.payloads[topic.name]
        others = [name for name in self.payloads if name != topic.name]
        name, version = topic.schema.split("/")
        choices: list[Callable[[], tuple[bytes, str | None]]] = [
            # another topic's valid payload, under this topic's encoding
            lambda: (self.payloads[self.rng.choice(others)], None),
            # a valid payload whose encoding names another schema or version
            lambda: (own, self.rng.choice([c.encoding for c in CODECS.values()])),
            lambda: (own, f"{CODECS[topic.schema].format};{name}/{int(version) + 1}"),
            # the payload's own schema id changed
            lambda: (self.with_schema(topic, f"{name}/{int(version) + 1}"), None),
            lambda: (self.with_schema(topic, "other.Thing/1"), None),
            lambda: (self.with_schema(topic, None), None),
        ]
        return self.rng.choice(choices)()

    def out_of_range(self, topic: Topic) -> tuple[bytes, str | None]:
        return getattr(self, f"out_of_range_{topic.name}")(), None

    # ------------------------------------------------------------ out-of-range values per topic

    def out_of_range_frame(self) -> bytes:
        frame: Frame = self.valid[FRAME.name]
        rgb, semantic = frame.rgb, frame.semantic
        height, width = semantic.shape
        fields = {
            "steer_expert": ["1.5", "-1.01", *NON_FINITE],
            "steer_applied": ["2", "-7", *NON_FINITE],
            "seq": ["-1", "x", "1.5"],
            "sim": list(BAD_SIMS),
            "sim_time_s": list(NON_FINITE),
            "speed_mps": ["-3", *NON_FINITE],
            "pose_x_m": list(NON_FINITE),
            "pose_yaw_rad": list(NON_FINITE),
            "episode": ["-2"],
            "camera": ['{"width": -1}', '{"fov_deg": 200}', "[1]", "{"],
        }
        labels = semantic.copy()
        labels[self.rng.randrange(height), self.rng.randrange(width)] = self.rng.randint(13, 255)
        tensors = [
            {"rgb": rgb[..., :2], "semantic": semantic},  # (H, W, 2)
            {"rgb": np.zeros((height, width, 4), np.uint8), "semantic": semantic},
            {"rgb": rgb, "semantic": semantic[:-1]},  # sizes differ
            {"rgb": rgb, "semantic": labels},  # a label id above 12
            {"rgb": np.zeros((0, width, 3), np.uint8), "semantic": np.zeros((0, width), np.uint8)},
            {"rgb": rgb.astype(np.float32), "semantic": semantic},
            {"rgb": rgb},
        ]
        if self.rng.random() < 0.5:
            name = self.rng.choice(list(fields))
            return self.with_metadata(frame, name, self.rng.choice(fields[name]))
        chosen = self.rng.choice(tensors)
        return bytes(pack_safetensors(chosen, write_metadata(frame)))

    def out_of_range_latent(self) -> bytes:
        latent: Latent = self.valid[LATENT.name]
        fields = {
            "steer_expert": ["3", *NON_FINITE],
            "seq": ["-1"],
            "sim": list(BAD_SIMS),
            "sim_time_s": list(NON_FINITE),
            "num_classes": ["0", "14", "-3"],
        }
        vector = latent.latent.copy()
        vector[self.rng.randrange(len(vector))] = self.rng.choice([np.nan, np.inf, -np.inf])
        above = latent.semantic.copy()
        above[0, 0] = latent.num_classes  # one id past the label set
        tensors = [
            {"latent": vector},
            {"latent": latent.latent.reshape(8, 8)},
            {"latent": np.zeros(0, np.float32)},
            {"latent": latent.latent.astype(np.float64)},
            {"latent": latent.latent, "semantic": above},
            {"latent": latent.latent, "semantic": latent.semantic[None]},
        ]
        if self.rng.random() < 0.5:
            name = self.rng.choice(list(fields))
            return self.with_metadata(latent, name, self.rng.choice(fields[name]))
        return bytes(pack_safetensors(self.rng.choice(tensors), write_metadata(latent)))

    def out_of_range_steering(self) -> bytes:
        fields = {
            "steer": ["NaN", "Infinity", "-Infinity", 1.5, -1.0001, 1e400, "0.5", None],
            "seq": [-1, 0.5, "x", None],
            "sim": list(BAD_SIMS) + [5, None],
            "sim_time_s": ["NaN", "Infinity"],
        }
        return self.json_with(STEERING, fields)

    def out_of_range_state(self) -> bytes:
        fields = {
            "steer_applied": [2.0, -3.0, "NaN"],
            "seq": [-1],
            "sim": list(BAD_SIMS),
            "sim_time_s": ["NaN", "-Infinity"],
            "x_m": ["NaN", "Infinity"],
            "speed_mps": [-1.0, "Infinity"],
            "distance_m": [-5.0, "NaN"],
            "lateral_deviation_m": ["NaN"],
            "lane_departures": [-1],
            "expert_takeovers": [-2, 0.5],
            "in_lane": ["maybe"],
        }
        return self.json_with(STATE, fields)

    def odd_value(self, topic: Topic) -> bytes:
        """A valid payload with one JSON value (a field, or a tensor's dtype, shape or offsets)
        replaced by a value of another type or size."""
        value = self.rng.choice(ODD_VALUES)
        payload = self.payloads[topic.name]
        if payload[:1] == b"{":
            body = json.loads(payload)
            body[self.rng.choice([n for n in body if n != "schema"])] = value
            return json.dumps(body).encode()
        header_len = int.from_bytes(payload[:8], "little")
        header = json.loads(payload[8 : 8 + header_len])
        entry = self.rng.choice(list(header))
        if entry == "__metadata__":
            header[entry][self.rng.choice([n for n in header[entry] if n != "schema"])] = value
        else:
            header[entry][self.rng.choice(["dtype", "shape", "data_offsets"])] = value
        text = json.dumps(header).encode()
        return len(text).to_bytes(8, "little") + text + payload[8 + header_len :]

    # ------------------------------------------------------------ building blocks

    def with_metadata(self, message: Frame | Latent, name: str, value: str) -> bytes:
        return bytes(pack_safetensors(tensors_of(message), write_metadata(message) | {name: value}))

    def json_with(self, topic: Topic, fields: dict[str, list[Any]]) -> bytes:
        body = json.loads(self.payloads[topic.name])
        name = self.rng.choice(list(fields))
        value = self.rng.choice(fields[name])
        if value in ("NaN", "Infinity", "-Infinity") or value == 1e400:
            # json.dumps writes these as the bare literals a careless sender emits
            body[name] = float(value)
            return json.dumps(body).encode()
        if value is None and self.rng.random() < 0.5:
            body.pop(name, None)
        else:
            body[name] = value
        return json.dumps(body).encode()

    def with_schema(self, topic: Topic, schema: str | None) -> bytes:
        payload = self.payloads[topic.name]
        if payload[:1] == b"{":
            body = json.loads(payload)
            if schema is None:
                body.pop("schema")
            else:
                body["schema"] = schema
            return json.dumps(body).encode()
        metadata = dict(read_safetensors_header(payload)[0])
        if schema is None:
            metadata.pop("schema")
        else:
            metadata["schema"] = schema
        return bytes(pack_safetensors(tensors_of(self.valid[topic.name]), metadata))


def tensors_of(message: Frame | Latent) -> dict[str, np.ndarray]:
    if isinstance(message, Frame):
        return {"rgb": message.rgb, "semantic": message.semantic}
    tensors = {"latent": message.latent}
    if message.semantic is not None:
        tensors["semantic"] = message.semantic
    return tensors
