"""Wire format: Frame encode+decode, and Frame vs raw-bytes throughput through a real router.

Goal: at 800x600, where the wire matters, Frame keeps at least 0.8 of raw throughput
between two processes. 200x88 is reported without a goal: the pipeline runs at 10 Hz, where the
codec's microseconds per message are invisible.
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

from bench.harness import Verdict, table, time_per_call, verdict
from services.core.bus import Bus
from services.core.camera import Camera
from services.core.messages import Frame
from services.core.settings import Settings
from services.core.topics import FRAME, Delivery
from services.stack.launcher import free_port
from tests.helpers.processes import router_process

SIZES = {"200x88": (88, 200, 6000), "800x600": (600, 800, 400)}  # (H, W, messages per round)
# raw: one prebuilt payload put again and again (transport alone, the baseline);
# raw-copy: the pixels copied into a reused buffer per message, no header and no decoding (the
# least any publisher of live camera arrays does); frame: Frame encode, put, decode with validation.
MODES = ("raw", "raw-copy", "frame")
ROUNDS = 15
GOALS = {"800x600": 0.8}  # Frame / raw, by size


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


class WireSession:
    """One subscriber process with a reliable subscription per mode, and one publisher session
    with a publisher per mode, kept for every round of one size: rounds measure processes in
    their steady state, not the start of a fresh one."""

    def __init__(self, endpoint: str, h: int, w: int):
        self.h, self.w = h, w
        keys = {mode: FRAME.key("slr", sim=f"bench-{mode}") for mode in MODES}
        env = dict(os.environ, SLR_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
        self.subscriber = subprocess.Popen(
            [sys.executable, "-m", "bench.wire_subscriber"]
            + [f"{mode}={key}" for mode, key in keys.items()],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.bus = Bus.connect(Settings(zenoh_connect=[endpoint]), "bench-publisher")
        try:
            if self.subscriber.stdout.readline().strip() != "ready":
                raise RuntimeError("the bench subscriber did not start")
            self.publishers = {
                mode: self.bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim=f"bench-{mode}")
                for mode in MODES
            }
            while not all(p.has_subscribers for p in self.publishers.values()):
                time.sleep(0.02)
            time.sleep(0.3)
        except BaseException:
            self.close()
            raise
        self.pixels = [sample_pixels(h, w, seed) for seed in range(4)]
        self.frames = [sample_frame(h, w, seq, self.pixels[seq]) for seq in range(4)]

    def round(self, mode: str, count: int) -> dict:
        """Publish `count` messages in `mode`; the subscriber's rate over them."""
        self.subscriber.stdin.write(f"{mode} {count}\n")
        self.subscriber.stdin.flush()
        publisher, h, w = self.publishers[mode], self.h, self.w
        if mode == "frame":  # a new message per frame, as a live publisher makes
            for seq in range(count):
                publisher.put(sample_frame(h, w, seq, self.pixels[seq % 4]))
        elif mode == "raw-copy":
            first = self.frames[0]
            buffer = bytearray(first.rgb.nbytes + first.semantic.nbytes)
            split = first.rgb.nbytes
            for seq in range(count):
                base = self.frames[seq % 4]
                with memoryview(buffer) as view:
                    view[:split] = memoryview(base.rgb).cast("B")
                    view[split:] = memoryview(base.semantic).cast("B")
                publisher.put_raw(buffer)
        else:
            payload = self.frames[0].encode()  # same size as a Frame, no encoding work
            for _ in range(count):
                publisher.put_raw(payload)
        line = self.subscriber.stdout.readline()
        if not line:
            raise RuntimeError(f"{mode}: the bench subscriber exited")
        result = json.loads(line)
        if result["received"] != count:
            raise RuntimeError(f"{mode}: received {result['received']} of {count}")
        return result

    def close(self) -> None:
        self.bus.close()
        if self.subscriber.stdin:
            self.subscriber.stdin.close()
        try:
            self.subscriber.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.subscriber.kill()
            self.subscriber.wait()


def run() -> list[Verdict]:
    table(
        "Frame encode + decode alone (median, one core)",
        ["size", "bytes", "encode µs", "decode µs", "round trip MB/s", "raw pixel copy µs"],
        codec_rows(),
    )
    rows: list[list[object]] = []
    verdicts: list[Verdict] = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process(endpoint):
        for name, (h, w, count) in SIZES.items():
            rates: dict[str, list[float]] = {mode: [] for mode in MODES}
            session = WireSession(endpoint, h, w)
            try:
                for mode in MODES:  # warm-up: the first rounds on a new route are slow
                    session.round(mode, count // 4)
                for index in range(ROUNDS):  # interleaved, order rotated, so drift hits all alike
                    for mode in MODES[index % 3 :] + MODES[: index % 3]:
                        rates[mode].append(session.round(mode, count)["msgs_per_s"])
            finally:
                session.close()
            raw, copy, frame = (statistics.median(rates[m]) for m in MODES)
            paired = [f / r for f, r in zip(rates["frame"], rates["raw"], strict=True)]
            low, _, high = statistics.quantiles(paired, n=4)
            size_mb = len(sample_frame(h, w).encode()) / 2**20
            rows.append(
                [name, raw, copy, frame, frame * size_mb, frame / raw, f"{low:.2f}-{high:.2f}"]
            )
            label = f"wire throughput {name} (Frame / raw bytes)"
            if name in GOALS:
                verdicts.append(verdict(label, frame / raw, GOALS[name]))
            else:
                verdicts.append(Verdict(label, frame / raw))
            verdicts.append(
                Verdict(
                    f"wire throughput {name} (Frame / raw-copy bytes, what the pixel copy alone "
                    "leaves)",
                    frame / copy,
                )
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
            "Frame / raw IQR",
        ],
        rows,
    )
    return verdicts
