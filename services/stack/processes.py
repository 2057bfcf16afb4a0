"""The one table of slr processes that `slr up` (and docker-compose.yml) runs, in start order."""

from __future__ import annotations

from dataclasses import dataclass

from services.core.topics import SERVICES


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    module: str  # started as `python -m <module>`
    description: str


PROCESSES: tuple[ProcessSpec, ...] = (
    ProcessSpec("router", "services.router", "Zenoh router every service connects to"),
    ProcessSpec("simulator", "services.simulator", "embedded driving simulator: frames, state"),
    ProcessSpec("perception", "services.perception", "encoder-decoder: frames -> latents"),
    ProcessSpec("control", "services.control", "latents -> steering (closes the loop)"),
    ProcessSpec("analysis", "services.analysis", "REST API: labels, remapping tables, health"),
)

if tuple(p.name for p in PROCESSES if p.name != "router") != SERVICES:
    raise RuntimeError(  # every service but the router is a bus user of the secure profile
        "the process table's services are not services.core.topics.SERVICES, in the same order"
    )


def by_name(names: list[str] | None) -> list[ProcessSpec]:
    """The processes to run, in table order; the router always comes first."""
    if not names:
        return list(PROCESSES)
    known = {p.name: p for p in PROCESSES}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown service {unknown[0]!r}; known: {', '.join(known)}")
    wanted = {"router", *names}
    return [p for p in PROCESSES if p.name in wanted]
