"""The shell both pipeline stages share: subscribe to one topic (newest sample only), run the
model, publish to the next topic per simulator, and answer remapping switches on the bus."""

from __future__ import annotations

import logging
import sys
import threading
from typing import Any, Protocol

import torch

from services.core.bus import Bus
from services.core.schemas import DecodeError, RemapCommand, RemapReply
from services.core.topics import REMAP, Topic
from services.models.checkpoint import Checkpoint, CheckpointError


class Runtime(Protocol):
    checkpoint: Checkpoint

    def process(self, message: Any) -> Any | None: ...

    def switch(self, remapping: str) -> Checkpoint: ...


def serve(service: str, make_runtime, source: Topic, target: Topic) -> None:
    """A stage service's main: settings, logging, the runtime (exit with the reason when its
    models are missing), the session, the loop."""
    from services.core.runtime import configure_logging, keep_freed_memory, shutdown_event
    from services.core.settings import Settings
    from services.models.store import ModelStore

    settings = Settings()
    log = configure_logging(settings, service)
    keep_freed_memory()
    stop = shutdown_event()
    try:
        runtime = make_runtime(
            ModelStore.default(settings.data_dir, settings.shipped_models), settings
        )
    except CheckpointError as err:
        sys.exit(f"{service} cannot start: {err}")
    with Bus.connect(settings, service) as bus:
        run_stage(bus, service, runtime, source, target, stop, log)


def run_stage(
    bus: Bus,
    service: str,
    runtime: Runtime,
    source: Topic,
    target: Topic,
    stop: threading.Event,
    log: logging.Logger,
) -> int:
    """Loop until `stop`; returns the number of messages published."""
    torch.set_num_threads(bus.settings.torch_threads)
    inputs = bus.subscribe(source, depth=1)
    publishers: dict[str, Any] = {}
    remaps, remap_key = bus.queryable(REMAP, service=service)
    bus.declare_alive(service)
    log.info(
        "%s ready with %s; %s -> %s",
        service,
        runtime.checkpoint.id,
        source.wildcard(bus.namespace),
        target.wildcard(bus.namespace),
    )
    published = 0
    while not stop.is_set():
        query = remaps.try_recv()
        if query is not None:
            answer_switch(query, remap_key, service, runtime, log)
        received = inputs.recv(timeout=0.05)
        if received is None:
            continue
        out = runtime.process(received.message)
        if out is None:
            continue
        publisher = publishers.get(out.sim)
        if publisher is None:
            publisher = publishers[out.sim] = bus.publisher(target, sim=out.sim)
        publisher.put(out)
        published += 1
    return published


def answer_switch(query, key: str, service: str, runtime: Runtime, log) -> None:
    try:
        command = Bus.request_of(query, RemapCommand.SCHEMA)
        checkpoint = runtime.switch(command.name)
    except (DecodeError, CheckpointError) as err:
        Bus.reply(
            query,
            key,
            RemapReply(
                ok=False,
                service=service,
                remapping=runtime.checkpoint.remapping.name,
                model=runtime.checkpoint.id,
                message=str(err),
            ),
        )
        return
    log.info("%s switched to %s", service, checkpoint.id)
    Bus.reply(
        query,
        key,
        RemapReply(
            ok=True, service=service, remapping=checkpoint.remapping.name, model=checkpoint.id
        ),
    )
