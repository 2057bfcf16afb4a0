"""The shell both pipeline stages share: subscribe to one topic (newest sample only), run the
model, publish to the next topic per simulator, and answer remapping switches on the bus."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import Any, Protocol

import torch
import zenoh

from services.core.bus import Bus, Publisher
from services.core.labels import RemappingTable
from services.core.messages import RemapCommand, RemapReply
from services.core.settings import Settings
from services.core.topics import REMAP, Topic
from services.core.wire import DecodeError
from services.runtime.process import keep_freed_memory
from services.runtime.service import Service, run_service


class Model(Protocol):
    """What the loop reports of the model it runs: its id and the remapping it reads."""

    id: str
    remapping: RemappingTable


class Runtime(Protocol):
    checkpoint: Model

    def check(self, message: Any) -> None: ...  # DecodeError for what the model cannot take

    def process(self, message: Any) -> Any | None: ...

    def switch(self, remapping: str) -> Model: ...


def serve(
    name: str,
    make_runtime: Callable[[Settings], Runtime],
    source: Topic,
    target: Topic,
    unavailable: tuple[type[Exception], ...],
) -> None:
    """A stage service's main: the runtime (exit with the reason when its models are missing,
    before waiting for a router), the session, the loop. `unavailable`: what building the
    runtime or switching its model raises when a model cannot be had."""
    with run_service(name) as service:
        keep_freed_memory()
        try:
            runtime = make_runtime(service.settings)
        except unavailable as err:
            sys.exit(f"{name} cannot start: {err}")
        service.connect()
        run_stage(service, runtime, source, target, unavailable)


def run_stage(
    service: Service,
    runtime: Runtime,
    source: Topic,
    target: Topic,
    unavailable: tuple[type[Exception], ...],
) -> int:
    """Loop until the service's stop event; returns the number of messages published."""
    bus, name, log = service.bus, service.name, service.log
    torch.set_num_threads(bus.settings.torch_threads)
    # the ring checks each message as it arrives: one the model cannot take never pushes a
    # frame it can out of the ring
    inputs = bus.subscribe(source, depth=1, check=runtime.check)
    publishers: dict[str, Publisher] = {}
    remaps, remap_key = bus.queryable(REMAP, service=name)
    service.ready()
    log.info(
        "%s ready with %s; %s -> %s",
        name,
        runtime.checkpoint.id,
        source.wildcard(bus.namespace),
        target.wildcard(bus.namespace),
    )
    published = 0
    while not service.stop.is_set():
        query = remaps.try_recv()
        if query is not None:
            answer_switch(bus, query, remap_key, name, runtime, unavailable, log)
        received = inputs.recv(timeout=0.05)
        if received is None:
            continue
        try:
            out = runtime.process(received.message)
        except DecodeError as error:  # taken before a switch to a model that does not take it
            inputs.reject(received, error)
            continue
        if out is None:
            continue
        publisher = publishers.get(out.sim)
        if publisher is None:
            publisher = publishers[out.sim] = bus.publisher(target, sim=out.sim)
        publisher.put(out)
        published += 1
    return published


def answer_switch(
    bus: Bus,
    query: zenoh.Query,
    key: str,
    service: str,
    runtime: Runtime,
    unavailable: tuple[type[Exception], ...],
    log: logging.Logger,
) -> None:
    try:
        command = bus.request_of(query, RemapCommand.SCHEMA)
        checkpoint = runtime.switch(command.name)
    except (DecodeError, *unavailable) as err:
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
