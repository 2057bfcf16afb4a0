"""Wire format: Frame encode+decode, and Frame vs raw-bytes throughput through a real router.

Goal (issue 2): the schema keeps at least 0.8 of raw throughput between two processes.
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

from bench.harness import table, time_per_call, verdict
from services.core.bus import Bus
from services.core.schemas import Camera, Frame
from services.core.settings import Settings
from services.core.topics import FRAME, Delivery
from services.launcher import free_port, router_process

SIZES = {"200x88": (88, 200, 6000), "800x600": (600, 800, 400)}  # (H, W, messages per round)
# raw: one prebuilt payload put again and again (transport alone, the baseline);
# raw-copy: the pixels copied into a reused buffer per message, no header and no decoding (the
# least any publisher of live camera arrays does); frame: Frame encode, put, decode with validation.
MODES = ("raw", "raw-copy", "frame")
ROUNDS = 7


def sample_pixels(h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        rng.integers(0, 13, (h, w), dtype=np.uint8),
    )


def sample_frame(
    h: int, w: int, seq: int = 0, pixels: tuple[np.ndarray, np.ndarray] | None = None
) -> Frame:
    """A Frame built the way the simulator builds one, from its pixels and this instant."""
    rgb, semantic = pixels or sample_pixels(h, w, seq)
    return Frame(
        rgb=rgb,
        semantic=semantic,
        sim="bench",
        seq=seq,
        sim_time_s=seq * 0.1,
        steer_expert=0.1,
        steer_applied=0.1,
        speed_mps=5.0,
        weather=1,
        town="Town01",
        camera=camera_of(w, h),
    )


@functools.lru_cache
def camera_of(w: int, h: int) -> Camera:  # one camera per stream, as in the simulator
    return Camera(width=w, height=h)


def codec_rows() -> list[list[object]]:
    rows = []
    for name, (h, w, _) in SIZES.items():
        frame = sample_frame(h, w)
        blob = frame.encode()
        encode_s = time_per_call(frame.encode)
        decode_s = time_per_call(lambda blob=blob: Frame.decode(blob))

        def raw_copy(frame=frame) -> bytes:  # the least any serialiser must do: copy the pixels
            return frame.rgb.tobytes() + frame.semantic.tobytes()

        raw_s = time_per_call(raw_copy)
        mb = len(blob) / 2**20
        rows.append(
            [
                name,
                len(blob),
                encode_s * 1e6,
                decode_s * 1e6,
                mb / (encode_s + decode_s),
                raw_s * 1e6,
            ]
        )
    return rows


def one_round(endpoint: str, h: int, w: int, count: int, mode: str) -> dict:
    env = dict(os.environ, SLR_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    sim = f"bench-{mode}"
    key = FRAME.key("slr", sim=sim)
    subscriber = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.wire_subscriber",
            key,
            str(count),
            "frame" if mode == "frame" else "raw",
        ],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert subscriber.stdout.readline().strip() == "ready"
        settings = Settings(zenoh_connect=[endpoint])
        with Bus.connect(settings, "bench-publisher") as bus:
            publisher = bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim=sim)
            while not publisher.has_subscribers:
                time.sleep(0.02)
            time.sleep(0.3)
            pixels = [sample_pixels(h, w, seed) for seed in range(4)]
            frames = [sample_frame(h, w, seq, pixels[seq]) for seq in range(4)]
            if mode == "frame":  # a new message per frame, as a live publisher makes
                for seq in range(count):
                    publisher.put(sample_frame(h, w, seq, pixels[seq % 4]))
            elif mode == "raw-copy":
                buffer = bytearray(frames[0].rgb.nbytes + frames[0].semantic.nbytes)
                split = frames[0].rgb.nbytes
                for seq in range(count):
                    base = frames[seq % 4]
                    with memoryview(buffer) as view:
                        view[:split] = memoryview(base.rgb).cast("B")
                        view[split:] = memoryview(base.semantic).cast("B")
                    publisher.put_raw(buffer)
            else:
                payload = frames[0].encode()  # same size as a Frame, no encoding work
                for _ in range(count):
                    publisher.put_raw(payload)
            result = json.loads(subscriber.stdout.readline())
    finally:
        subscriber.wait(timeout=60)
    if result["received"] != count:
        raise RuntimeError(f"{mode}: received {result['received']} of {count}")
    return result


def run() -> list[str]:
    table(
        "Frame encode + decode alone (median, one core)",
        ["size", "bytes", "encode µs", "decode µs", "round trip MB/s", "raw pixel copy µs"],
        codec_rows(),
    )
    rows: list[list[object]] = []
    verdicts: list[str] = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process(endpoint):
        for name, (h, w, count) in SIZES.items():
            rates: dict[str, list[float]] = {mode: [] for mode in MODES}
            for mode in MODES:  # warm-up: the first rounds on a new route are slow
                one_round(endpoint, h, w, count // 4, mode)
            for index in range(ROUNDS):  # interleaved, order rotated, so drift hits all alike
                for mode in MODES[index % 3 :] + MODES[: index % 3]:
                    rates[mode].append(one_round(endpoint, h, w, count, mode)["msgs_per_s"])
            raw, copy, frame = (statistics.median(rates[m]) for m in MODES)
            size_mb = len(sample_frame(h, w).encode()) / 2**20
            rows.append([name, raw, copy, frame, frame * size_mb, frame / raw, frame / copy])
            verdicts.append(
                verdict(f"wire throughput {name} (Frame / raw bytes)", frame / raw, 0.8)
            )
            verdicts.append(
                f"wire throughput {name} (Frame / raw-copy bytes): ratio {frame / copy:.3f} "
                "(context: what the pixel copy alone leaves)"
            )
    table(
        f"pub -> router -> sub between two processes (median of {ROUNDS} interleaved rounds)",
        [
            "size",
            "raw msg/s",
            "raw-copy msg/s",
            "Frame msg/s",
            "Frame MB/s",
            "Frame / raw",
            "Frame / raw-copy",
        ],
        rows,
    )
    return verdicts
