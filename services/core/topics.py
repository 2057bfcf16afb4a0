"""The one registry of Zenoh key expressions (docs/design.md section 3.1).

No key string is written anywhere else: services, tools and tests build keys from these entries.
Keys are relative to the namespace root (`SLR_NAMESPACE`, default `slr`); fast-varying parts sit
on the right. Each entry names, as typed fields, the services that publish it or serve its
queryable and the users that may query it: the secure router's access control is built from
them (`secure.py`).
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass
from enum import StrEnum

# the services that hold a bus session, in start order after the router (the process table,
# services/stack/processes.py, runs these): the registry names them, and each is a user of the
# secure router
SERVICES: tuple[str, ...] = ("simulator", "perception", "control", "analysis")
VIEWER = "viewer"  # the secure router's user for outside tools: it never puts or serves
USERS: tuple[str, ...] = (*SERVICES, VIEWER)
OPERATOR = "analysis"  # the user that queries the services' own queryables (datasets, remapping)


class Delivery(StrEnum):
    """How a stream is published and consumed."""

    LATEST = "latest"  # live: drop under congestion, subscribers keep only the newest samples
    RELIABLE = "reliable"  # recording / control: block under congestion, nothing dropped


@dataclass(frozen=True)
class Topic:
    """A key of the bus: a stream (or liveliness token) its `publishers` put (or hold), or a
    queryable its `servers` declare, which its `queriers` may ask. A name is a service of
    `SERVICES` (or, among the queriers, `VIEWER`); on a `{service}` key each serves its own."""

    name: str
    pattern: str  # relative to the namespace, with {placeholders}
    schema: str | None  # wire schema id (a queryable's request); None for liveliness tokens
    rate_hz: float | None  # nominal rate; None when event-driven
    delivery: Delivery
    express: bool = False  # send at once rather than batch (small latency-critical messages)
    description: str = ""
    publishers: tuple[str, ...] = ()  # the services that put its samples or hold its tokens
    servers: tuple[str, ...] = ()  # a queryable: the services that declare it and reply
    queriers: tuple[str, ...] = ()  # a queryable: the users that may query it
    reply: str | None = None  # a queryable: the schema of its replies

    def __post_init__(self) -> None:
        if bool(self.publishers) == bool(self.servers):
            raise ValueError(f"topic {self.name!r} needs either publishers or servers")
        if not self.servers and (self.queriers or self.reply):
            raise ValueError(f"topic {self.name!r}: queriers and reply are a queryable's")
        for field, names, known in (
            ("publishers", self.publishers, SERVICES),
            ("servers", self.servers, SERVICES),
            ("queriers", self.queriers, USERS),
        ):
            unknown = [n for n in names if n not in known]
            if unknown:
                raise ValueError(
                    f"topic {self.name!r}: {field} {', '.join(unknown)} are not users of slr "
                    f"({', '.join(known)})"
                )

    @property
    def is_queryable(self) -> bool:
        return bool(self.servers)

    @property
    def publisher(self) -> str:
        """Who publishes it, or serves its queryable, as docs/topics.md's table says it."""
        names = self.servers or self.publishers
        return "every service" if set(names) == set(SERVICES) else ", ".join(names)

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

FRAME = Topic(
    "frame",
    "sim/{sim}/frame",
    "slr.Frame/1",
    rate_hz=10.0,
    delivery=Delivery.LATEST,
    express=True,
    description="camera frame: RGB and the CARLA 0.8 semantic map of the same pose",
    publishers=("simulator",),
)
STATE = Topic(
    "state",
    "sim/{sim}/state",
    "slr.DriveState/1",
    rate_hz=10.0,
    delivery=Delivery.LATEST,
    description="ego pose, speed and lane metrics",
    publishers=("simulator",),
)
LATENT = Topic(
    "latent",
    "perception/{sim}/latent",
    "slr.Latent/1",
    rate_hz=10.0,
    delivery=Delivery.LATEST,
    express=True,
    description="perception latent vector and its reconstructed semantic map",
    publishers=("perception",),
)
STEERING = Topic(
    "steering",
    "control/{sim}/steering",
    "slr.Steering/1",
    rate_hz=10.0,
    delivery=Delivery.RELIABLE,
    express=True,
    description="steering command that drives the closed loop",
    publishers=("control",),
)
JOB = Topic(
    "job",
    "analysis/jobs/{job}",
    "slr.JobEvent/1",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="status and progress of long work",
    publishers=("analysis",),
)
ALIVE = Topic(
    "alive",
    "alive/{service}/{instance}",
    None,
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="liveliness token: health and discovery",
    publishers=SERVICES,
)

COMMAND = Topic(
    "command",
    "sim/{sim}/command",
    "slr.SimCommand/1",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="ask a simulator for data-collection episodes or its status",
    servers=("simulator",),
    queriers=(OPERATOR,),
    reply="slr.SimReply/1",
)

REMAP = Topic(
    "remap",
    "pipeline/{service}/remapping",
    "slr.RemapCommand/1",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="switch the live pipeline to the models trained for a remapping table",
    servers=("perception", "control"),
    queriers=(OPERATOR,),
    reply="slr.RemapReply/1",
)

STATUS = Topic(
    "status",
    "status/{service}/{instance}",
    "slr.ServiceStatus/1",
    rate_hz=None,
    delivery=Delivery.RELIABLE,
    description="a service's counters: malformed samples per kind, subscription queues, drops",
    servers=SERVICES,
    queriers=USERS,  # outside tools too: the counters are what `slr health` reads
    reply="slr.ServiceStatus/1",  # the query itself carries no payload
)

TOPICS: dict[str, Topic] = {
    t.name: t for t in (FRAME, STATE, LATENT, STEERING, JOB, ALIVE, COMMAND, REMAP, STATUS)
}
