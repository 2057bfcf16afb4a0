"""The live pipeline: frame -> steering latency (p50/p99) and throughput through perception and
control over the router, side by side with the same models called in one process in a plain
loop (training rates: bench_training).

Goal: the bus adds at most 10% latency and keeps at least 90% of the throughput.
"""

from __future__ import annotations

import os
import queue
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.harness import Verdict, table, verdict
from services.core.bus import Bus, open_session
from services.core.labels import PAPER
from services.core.messages import Frame
from services.core.settings import Settings
from services.core.topics import FRAME, LATENT, STEERING, Delivery
from services.models.checkpoint import save_checkpoint
from services.models.control import ControlConfig, ControlNet
from services.models.perception import PerceptionConfig, PerceptionNet
from services.models.pipeline import ControlRuntime, PerceptionRuntime
from services.models.store import ModelStore
from services.stack.launcher import free_port, stop_process
from tests.helpers.processes import router_process

FRAMES = 300


def frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [
        Frame(
            rgb=rng.integers(0, 256, (88, 200, 3), dtype=np.uint8),
            semantic=rng.integers(0, 13, (88, 200), dtype=np.uint8),
            sim="bench",
            seq=i,
            sim_time_s=i / 10,
        )
        for i in range(n)
    ]


def store_with_models(root: Path) -> ModelStore:
    """Untrained perception + control for `paper`: latency does not depend on the weights."""
    store = ModelStore(root / "models")
    save_checkpoint(
        store.path("perception", "paper"), "perception", PerceptionNet(PerceptionConfig(7)), PAPER
    )
    save_checkpoint(store.path("control", "paper"), "control", ControlNet(ControlConfig()), PAPER)
    return store


IDLE_S = 0.002  # context row: the wait a live stage has before each frame


def in_process(
    store: ModelStore, inputs: list[Frame], idle_s: float = 0.0
) -> tuple[list[float], float]:
    """The same two models in one process, with the thread count each service gets."""
    threads = torch.get_num_threads()
    torch.set_num_threads(Settings().torch_threads)
    try:
        return plain_loop(store, inputs, idle_s)
    finally:
        torch.set_num_threads(threads)


def plain_loop(
    store: ModelStore, inputs: list[Frame], idle_s: float = 0.0
) -> tuple[list[float], float]:
    """Frame -> steering back to back; with `idle_s`, the process sleeps that long before each
    frame (latency is still timed from the frame on), as a live stage waits for its input."""
    perception, control = PerceptionRuntime(store, "paper"), ControlRuntime(store, "paper")
    for frame in inputs[:10]:
        control.process(perception.process(frame))
    latencies = []
    start = time.perf_counter()
    for frame in inputs:
        if idle_s:
            time.sleep(idle_s)
        t0 = time.perf_counter()
        control.process(perception.process(frame))
        latencies.append(time.perf_counter() - t0)
    return latencies, len(inputs) / (time.perf_counter() - start)


def over_the_bus(root: Path, inputs: list[Frame], offered_hz: float) -> tuple[list[float], float]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(
        os.environ,
        SLR_ZENOH_CONNECT=endpoint,
        SLR_DATA_DIR=str(root),
        SLR_SHIPPED_MODELS="false",
        SLR_REMAPPING="paper",
        PYTHONUNBUFFERED="1",
    )
    with router_process(endpoint, env):
        services = [
            subprocess.Popen(
                [sys.executable, "-m", f"services.{name}"],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for name in ("perception", "control")
        ]
        try:
            with Bus.connect(Settings(zenoh_connect=[endpoint]), "bench") as bus:
                publisher = bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim="bench")
                steering = bus.subscribe(STEERING, delivery=Delivery.RELIABLE, sim="bench")
                deadline = time.monotonic() + 120
                warm = 0
                while warm < 10 and time.monotonic() < deadline:  # both services are up
                    publisher.put(inputs[warm])
                    if steering.recv(timeout=1.0) is not None:
                        warm += 1
                while steering.try_recv() is not None:
                    pass
                latencies = []
                for frame in inputs:  # one frame in flight, like the lockstep closed loop
                    t0 = time.perf_counter()
                    publisher.put(frame)
                    while True:
                        got = steering.recv(timeout=10)
                        if got is None:
                            raise RuntimeError(f"no steering for frame {frame.seq}")
                        if got.message.seq == frame.seq:
                            break
                    latencies.append(time.perf_counter() - t0)
                return latencies, stream_rate(publisher, steering, inputs, offered_hz)
        finally:
            for process in services:
                stop_process(process)


def wire_sizes(store: ModelStore, frame: Frame) -> tuple[int, int, int]:
    """Bytes of the Frame, Latent and Steering of one pass through the pipeline."""
    latent = PerceptionRuntime(store, "paper").process(frame)
    steering = ControlRuntime(store, "paper").process(latent)
    return len(frame.encode()), len(latent.encode()), len(steering.encode())


def transport_floor(endpoint: str, sizes: tuple[int, int, int], count: int) -> list[float]:
    """Frame -> steering latency through a router of the same kind and the same hops, with plain
    eclipse-zenoh and payloads of the same sizes, but no slr code and no models: two relay
    processes answer from their callbacks (bench/relay.py). No live pipeline of these processes
    can be faster."""
    frame_size, latent_size, steering_size = sizes
    frame_key, latent_key, steering_key = (
        topic.key("slr", sim="floor") for topic in (FRAME, LATENT, STEERING)
    )
    relays = [
        subprocess.Popen(
            [sys.executable, "-m", "bench.relay", endpoint, source, target, str(size)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for source, target, size in (
            (frame_key, latent_key, latent_size),
            (latent_key, steering_key, steering_size),
        )
    ]
    try:
        for relay in relays:
            if relay.stdout.readline().strip() != "ready":
                raise RuntimeError("a relay of the transport floor did not start")
        arrived: queue.Queue[float] = queue.Queue()
        with open_session(Settings(zenoh_connect=[endpoint])) as session:
            session.declare_subscriber(steering_key, lambda _: arrived.put(time.perf_counter()))
            publisher = session.declare_publisher(frame_key)
            payload = bytes(frame_size)
            latencies = []
            for index in range(count + 20):  # the first 20 warm the routes up
                t0 = time.perf_counter()
                publisher.put(payload)
                latency = arrived.get(timeout=10) - t0
                if index >= 20:
                    latencies.append(latency)
            return latencies
    except queue.Empty:
        raise RuntimeError("the transport floor lost a sample") from None
    finally:
        for relay in relays:
            stop_process(relay)


def stream_rate(
    publisher, steering, inputs: list[Frame], offered_hz: float, seconds: float = 5.0
) -> float:
    """Steering messages per second while frames stream in at `offered_hz`: twice what the
    models sustain in one process, so a stage always finds a fresh frame waiting (it keeps only
    the newest). Offering more only spends a core of this 2-core machine publishing and routing
    frames the stages drop."""
    while steering.try_recv() is not None:
        pass
    count, seq = 0, 10_000
    period = 1.0 / offered_hz
    start = time.perf_counter()
    next_put, stop = start, start + seconds
    while (now := time.perf_counter()) < stop:
        if now >= next_put:
            frame = inputs[seq % len(inputs)]
            publisher.put(Frame(**{**{f: getattr(frame, f) for f in frame.__slots__}, "seq": seq}))
            seq += 1
            next_put += period
        while steering.try_recv() is not None:
            count += 1
        time.sleep(max(0.0, min(next_put - time.perf_counter(), 0.001)))
    return count / (time.perf_counter() - start)


def run() -> list[Verdict]:
    inputs = frames(FRAMES)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        store = store_with_models(root)
        local_lat, local_rate = in_process(store, inputs)
        bus_lat, bus_rate = over_the_bus(root, inputs, offered_hz=2 * local_rate)
        local_lat2, local_rate2 = in_process(store, inputs)  # again: drift hits both alike
        idle_lat, _ = in_process(store, inputs, idle_s=IDLE_S)
        with router_process(f"tcp/127.0.0.1:{free_port()}") as endpoint:
            floor_lat = transport_floor(endpoint, wire_sizes(store, inputs[0]), FRAMES)
    local_lat += local_lat2
    local_rate = statistics.median([local_rate, local_rate2])

    def ms(values, q):
        return float(np.percentile(values, q)) * 1e3

    rows = [
        ["in one process", ms(local_lat, 50), ms(local_lat, 99), local_rate],
        ["over Zenoh (3 processes)", ms(bus_lat, 50), ms(bus_lat, 99), bus_rate],
        [
            f"context: in one process, idle {IDLE_S * 1e3:g} ms before each frame",
            ms(idle_lat, 50),
            ms(idle_lat, 99),
            "—",
        ],
        [
            "context: transport floor (plain zenoh, same hops and sizes, no slr, no models)",
            ms(floor_lat, 50),
            ms(floor_lat, 99),
            "—",
        ],
    ]
    table(
        f"frame -> steering at 200x88: p50/p99 with one frame in flight ({FRAMES} frames); "
        "frames/s with frames offered at 2x the in-process rate for 5 s (bus) or a plain loop",
        ["path", "p50 ms", "p99 ms", "frames/s"],
        rows,
    )
    latency_ratio = ms(bus_lat, 50) / ms(local_lat, 50)
    print(
        "context: the idle row is the same models in one process, asleep before each frame as "
        f"a live stage is; it takes {ms(idle_lat, 50) / ms(local_lat, 50):.2f}x the back-to-back "
        "loop on this machine, without any bus"
    )
    print(
        "context: the floor row is the three hops alone, frame -> router -> relay -> router -> "
        "relay -> router, with plain eclipse-zenoh and nothing else; it is "
        f"{ms(floor_lat, 50) / ms(local_lat, 50):.0%} of the in-process latency, which the goal "
        "allows the whole bus (10%)"
    )
    return [
        verdict(
            "pipeline latency p50 (bus / in-process)", latency_ratio, 1.1, higher_is_better=False
        ),
        verdict("pipeline throughput (bus / in-process)", bus_rate / local_rate, 0.9),
    ]
