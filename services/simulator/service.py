"""Simulator service shell: config, session, publishers, the command queryable, the loop."""

from __future__ import annotations

import time
from dataclasses import asdict

import zenoh

from services.core.bus import Bus
from services.core.camera import Camera
from services.core.collect_spec import CollectSpec, parse_size, parse_weathers
from services.core.messages import SimCommand, SimReply
from services.core.settings import Settings
from services.core.topics import COMMAND, FRAME, STATE, STEERING, Delivery
from services.core.wire import DecodeError
from services.runtime.service import Service, run_service
from services.simulator.loop import LiveLoop, Pacer, run_collection
from services.simulator.town import load_town
from services.simulator.world import World

SERVICE = "simulator"


def spec_from(command: SimCommand, settings: Settings) -> CollectSpec:
    """The command's collection spec, its unset fields from the service's settings."""
    if command.spec is None:
        raise ValueError("a collect command needs a spec (at least frames)")
    return command.spec.with_defaults(
        town=settings.sim_town,
        weathers=settings.sim_weathers,
        seed=settings.sim_seed,
        size=settings.sim_size,
        speed_mps=settings.sim_speed_mps,
        paint=settings.sim_paint,
        camera=settings.sim_camera,
    )


def main() -> None:
    with run_service(SERVICE) as service:
        simulate(service)


def simulate(service: Service) -> None:
    settings, log, stop = service.settings, service.log, service.stop
    sim = settings.sim_id
    width, height = parse_size(settings.sim_size)
    weathers = parse_weathers(settings.sim_weathers)
    started = time.monotonic()
    town = load_town(settings.sim_town, settings.sim_seed, settings.sim_paint)
    world = World(
        town,
        Camera.of_kind(settings.sim_camera, width, height),
        sim_id=sim,
        seed=settings.sim_seed,
        speed_mps=settings.sim_speed_mps,
    )
    log.info(
        "loaded %s (seed %d, %d props) in %.1f s",
        town.name,
        settings.sim_seed,
        len(town.props),
        time.monotonic() - started,
    )
    bus = service.connect()
    live_frames = bus.publisher(FRAME, sim=sim)
    reliable_frames = bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim=sim)
    states = bus.publisher(STATE, sim=sim)
    steering = bus.subscribe(STEERING, delivery=Delivery.RELIABLE, sim=sim)
    commands, command_key = bus.queryable(COMMAND, sim=sim)

    def wait_steering(seq: int, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            received = steering.recv(timeout=left)
            if received is None:
                return None
            if received.message.seq == seq:
                return received.message.steer
        return None

    # rate 0: frames go out as fast as subscribers take them, so block rather than drop
    live = reliable_frames if settings.sim_rate_hz == 0 else live_frames
    loop = LiveLoop(
        world,
        weathers,
        settings.sim_episode_frames,
        settings.sim_closed_loop,
        settings.sim_steer_timeout_s,
        live.put,
        states.put,
        wait_steering,
    )
    service.ready()
    mode = "closed loop (lockstep)" if settings.sim_closed_loop else "open loop (expert)"
    log.info(
        "simulator %s: %s (%s paint), %dx%d %s camera, %s, %s Hz",
        sim,
        town.name,
        town.paint.profile,
        width,
        height,
        world.camera.kind,
        mode,
        settings.sim_rate_hz or "max",
    )
    if settings.sim_closed_loop:
        wait_for_drivers(bus, live, stop, log, settings.sim_driver_wait_s)
    pacer = Pacer(settings.sim_rate_hz)
    while not stop.is_set():
        query = commands.try_recv()
        if query is not None:
            handle(bus, query, command_key, world, settings, reliable_frames.put, stop, log)
            continue
        loop.tick()
        pacer.wait()
    log.info("simulator stopping after %d frames", world.seq)


def wait_for_drivers(bus: Bus, frames, stop, log, patience_s: float = 30.0) -> None:
    """Closed loop: start once slr's perception and control are up (their liveliness tokens
    come after their subscriptions), so frame 0 is not steered by the expert for want of them.
    Another driver (no such tokens) is waited for only until something subscribes to frames
    and `patience_s` has passed."""
    log.info("closed loop: waiting for perception and control")
    deadline = time.monotonic() + patience_s
    while not stop.is_set():
        services = {p["service"] for p in bus.alive(timeout_s=0.3)}
        if {"perception", "control"} <= services:
            return
        if frames.has_subscribers and time.monotonic() > deadline:
            log.info("closed loop: starting without slr's pipeline (someone else steers)")
            return
        time.sleep(0.1)


def handle(
    bus: Bus, query: zenoh.Query, key: str, world: World, settings: Settings, publish, stop, log
) -> None:
    """Answer one command; a collection is answered first, then published reliably."""
    try:
        command = bus.request_of(query, SimCommand.SCHEMA)
        if command.action == "status":
            status = {
                "seq": world.seq,
                "town": world.town.name,
                "paint": world.town.paint.profile,
                "camera": asdict(world.camera) | {"kind": world.camera.kind},
                "episode": world.episode,
                "metrics": world.metrics.summary(),
            }
            Bus.reply(query, key, SimReply(ok=True, status=status))
            return
        spec = spec_from(command, settings)
    except (DecodeError, ValueError, TypeError) as err:
        Bus.reply(query, key, SimReply(ok=False, message=str(err)))
        return
    first = world.seq
    Bus.reply(
        query, key, SimReply(ok=True, message="collecting", first_seq=first, frames=spec.frames)
    )
    log.info(
        "collecting %d frames from seq %d (%s, seed %d)", spec.frames, first, spec.town, spec.seed
    )
    try:
        done = run_collection(world, spec, publish, stop)
    except Exception:  # a failed collection must not take the live simulator down
        log.exception("collection failed")
        return
    log.info("collected %d frames", done)
