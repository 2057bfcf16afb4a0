"""The one registry of Zenoh key expressions (docs/design.md section 3.1).

No key string is written anywhere else: services, tools and tests build keys from these entries.
Keys are relative to the namespace root (`SLR_NAMESPACE`, default `slr`); fast-varying parts sit
on the right.
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass
from enum import StrEnum


class Delivery(StrEnum):
    """How a stream is published and consumed."""

    LATEST = "latest"  # live: drop under congestion, subscribers keep only the newest samples
    RELIABLE = "reliable"  # recording / control: block under congestion, nothing dropped


@dataclass(frozen=True)
class Topic:
    name: str
    pattern: str  # relative to the namespace, with {placeholders}
    schema: str | None  # wire schema id; None for liveliness tokens
    publisher: str
    rate_hz: float | None  # nominal rate; None when event-driven
    delivery: Delivery
    express: bool = False  # send at once rather than batch (small latency-critical messages)
    description: str = ""

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(f for _, f, _, _ in string.Formatter().parse(self.pattern) if f)

    def key(self, namespace: str, **parts: str) -> str:
        """A concrete key; every placeholder must be given and be one chunk."""
        missing = [p for p in self.parts if p not in parts]
        if missing:
            raise ValueError(f"topic {self.name!r} needs {', '.join(missing)}")
        for part, value in parts.items():
            if part not in self.parts:
                raise ValueError(f"topic {self.name!r} has no part {part!r}")
            if not CHUNK.match(str(value)):
                raise ValueError(
                    f"{part}={value!r} is not a valid key chunk (letters, digits, '_', '-', '.')"
                )
        return f"{namespace}/{self.pattern.format(**parts)}"

    def wildcard(self, namespace: str, **parts: str) -> str:
        """A key expression matching this topic; parts not given become `*`."""
        values = {p: str(parts.get(p, "*")) for p in self.parts}
        return f"{namespace}/{self.pattern.format(**values)}"

    def match(self, namespace: str, key: str) -> dict[str, str] | None:
        """The parts of a concrete key of this topic, or None when the key is not this topic's."""
        regex = re.escape(f"{namespace}/{self.pattern}")
        for part in self.parts:
            regex = regex.replace(re.escape("{" + part + "}"), f"(?P<{part}>[^/]+)")
        found = re.fullmatch(regex, key)
        return found.groupdict() if found else None


CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")
# the services that hold a bus session, in start order after the router (the process table,
# services/stack/processes.py, runs these): the registry names them, and each is a user of the
# secure router
SERVICES: tuple[str, ...] = ("simulator", "perception", "control", "analysis")

FRAME = Topic(
    "frame",
    "sim/{sim}/frame",
    "slr.Frame/1",
    "simulator",
    rate_hz=10.0,
    delivery=Delivery.LATEST,
    express=True,
    description="camera frame: RGB and the CARLA 0.8 semantic map of the same pose",
)
STATE = Topic(
    "state",
    "sim/{sim}/state",
    "slr.DriveState/1",
    "simulator",
    rate_hz=10.0,
    delivery=Delivery.LATEST,
    description="ego pose, speed and lane metrics",
)
LATENT = Topic(
    "latent",
    "perception/{sim}/latent",
    "slr.Latent/1",
    "perception",
    rate_hz=10.0,
    delivery=Delivery.LATEST,
    express=True,
    description="perception latent vector and its reconstructed semantic map",
)
STEERING = Topic(
    "steering",
    "control/{sim}/steering",
    "slr.Steering/1",
    "control",
    rate_hz=10.0,
    delivery=Delivery.RELIABLE,
    express=True,
    description="steering command that drives the closed loop",
)
JOB = Topic(
    "job",
    "analysis/jobs/{job}",
    "slr.JobEvent/1",
    "analysis",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="status and progress of long work",
)
ALIVE = Topic(
    "alive",
    "alive/{service}/{instance}",
    None,
    "every service",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="liveliness token: health and discovery",
)

COMMAND = Topic(
    "command",
    "sim/{sim}/command",
    "slr.SimCommand/1",
    "simulator (queryable; replies slr.SimReply/1)",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="ask a simulator for data-collection episodes or its status",
)

REMAP = Topic(
    "remap",
    "pipeline/{service}/remapping",
    "slr.RemapCommand/1",
    "perception and control (queryables; reply slr.RemapReply/1)",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="switch the live pipeline to the models trained for a remapping table",
)

STATUS = Topic(
    "status",
    "status/{service}/{instance}",
    "slr.ServiceStatus/1",
    "every service (queryable)",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="a service's counters: malformed samples per kind, subscription queues, drops",
)

TOPICS: dict[str, Topic] = {
    t.name: t for t in (FRAME, STATE, LATENT, STEERING, JOB, ALIVE, COMMAND, REMAP, STATUS)
}
