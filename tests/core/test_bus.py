"""The bus against a real Zenoh router that each test starts on a free loopback port."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.core.bus import Bus, SequenceGapError, zenoh_config
from services.core.schemas import Frame, Steering
from services.core.topics import FRAME, STEERING, Delivery
from services.launcher import stop_process
from tests.conftest import REPO, bus_env
from tests.helpers.publish_frames import pattern

pytestmark = pytest.mark.bus


def rss_mb() -> float:
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * 4096 / 2**20


def start_publisher(endpoint: str, count: int, h: int, w: int, rate_hz: float, delivery: str):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.helpers.publish_frames",
            str(count),
            str(h),
            str(w),
            str(rate_hz),
            delivery,
        ],
        env=bus_env(endpoint),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_config_is_client_mode_with_explicit_endpoints_and_no_multicast(bus_settings):
    config = zenoh_config(bus_settings)
    read = lambda key: json.loads(config.get_json(key))  # noqa: E731
    assert read("mode") == "client"
    assert read("connect/endpoints") == bus_settings.zenoh_connect
    assert read("connect/timeout_ms") == -1
    assert read("scouting/multicast/enabled") is False


def test_two_processes_exchange_frames_through_the_router(router_endpoint, bus_settings):
    count = 50
    with Bus.connect(bus_settings, "pytest") as bus:
        subscription = bus.subscribe(FRAME, delivery=Delivery.RELIABLE, check_sequence=True)
        publisher = start_publisher(router_endpoint, count, 88, 200, 0, "reliable")
        try:
            seen = []
            while len(seen) < count:
                received = subscription.recv(timeout=20)
                assert received is not None, f"only {len(seen)} of {count} frames arrived"
                frame = received.message
                assert isinstance(frame, Frame) and received.key == "slr/sim/sim0/frame"
                assert received.encoding == "application/safetensors;slr.Frame/1"
                rgb, semantic = pattern(frame.seq, 88, 200)
                assert np.array_equal(frame.rgb, rgb) and np.array_equal(frame.semantic, semantic)
                seen.append(frame.seq)
            assert seen == list(range(count))
            assert publisher.wait(timeout=20) == 0
        finally:
            stop_process(publisher)


@pytest.mark.slow
def test_a_subscriber_ten_times_slower_keeps_bounded_memory_and_sees_the_newest(
    router_endpoint, bus_settings
):
    count, rate_hz = 300, 100.0  # 3 s of 800x600 frames: 570 MB if they piled up
    with Bus.connect(bus_settings, "pytest") as bus:
        subscription = bus.subscribe(FRAME, depth=2)
        publisher = start_publisher(router_endpoint, count, 600, 800, rate_hz, "latest")
        try:
            first = subscription.recv(timeout=20)
            assert first is not None
            rss_start, seqs, peak_queue = rss_mb(), [first.message.seq], 0
            while True:
                time.sleep(10 / rate_hz)  # ten times slower than the publisher
                peak_queue = max(peak_queue, len(subscription))
                received = subscription.recv(timeout=1.5)
                if received is None:
                    break
                seqs.append(received.message.seq)
            rss_growth = rss_mb() - rss_start
        finally:
            stop_process(publisher)
    assert peak_queue <= 2
    assert subscription.dropped > count // 2
    assert seqs == sorted(seqs) and seqs[-1] == count - 1  # newest frame always reached us
    steps = np.diff(seqs)
    assert np.median(steps) >= 5  # it skipped old frames rather than falling behind
    assert rss_growth < 100, f"memory grew by {rss_growth:.0f} MB"


def test_sequence_gap_is_an_error_never_a_silent_loss(bus_settings):
    with Bus.connect(bus_settings, "pytest") as bus:
        subscription = bus.subscribe(STEERING, check_sequence=True)
        publisher = bus.publisher(STEERING, sim="sim0")
        time.sleep(0.3)
        for seq in (0, 1, 3):
            publisher.put(Steering(sim="sim0", seq=seq, steer=0.0))
        assert subscription.recv(timeout=5).message.seq == 0
        assert subscription.recv(timeout=5).message.seq == 1
        with pytest.raises(SequenceGapError, match="1 sample"):
            subscription.recv(timeout=5)


def test_malformed_samples_are_counted_per_kind_logged_once_and_dropped(bus_settings, caplog):
    with Bus.connect(bus_settings, "pytest") as bus:
        subscription = bus.subscribe(STEERING, delivery=Delivery.RELIABLE)
        publisher = bus.publisher(STEERING, sim="sim0")
        time.sleep(0.3)
        publisher.put_raw(b"\x00garbage", encoding="application/json;slr.Steering/1")
        publisher.put_raw(b"\x00garbage")
        publisher.put_raw(b'{"schema":"slr.Steering/1","sim":"a","seq":1,"steer":7}')
        publisher.put(Steering(sim="sim0", seq=5, steer=0.5))
        received = subscription.recv(timeout=5)
        assert received is not None and received.message.seq == 5
    assert bus.malformed.counts == {"garbage": 2, "steer_range": 1}
    warnings = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert len(warnings) == 2  # once per kind


def test_liveliness_tokens_announce_services(bus_settings):
    with Bus.connect(bus_settings, "probe") as bus:
        bus.declare_alive("simulator")
        deadline, alive = time.monotonic() + 10, []
        while time.monotonic() < deadline:
            alive = bus.alive(timeout_s=1)
            if {p["service"] for p in alive} >= {"router", "simulator"}:
                break
            time.sleep(0.2)
    assert {"service": "simulator", "instance": "pytest"} in alive
    assert any(p["service"] == "router" for p in alive)


def test_publisher_refuses_the_wrong_schema(bus_settings):
    with Bus.connect(bus_settings, "pytest") as bus:
        publisher = bus.publisher(STEERING, sim="sim0")
        frame = Frame(
            rgb=np.zeros((2, 2, 3), np.uint8),
            semantic=np.zeros((2, 2), np.uint8),
            sim="sim0",
            seq=0,
            sim_time_s=0,
        )
        with pytest.raises(TypeError, match="slr.Steering/1"):
            publisher.put(frame)


def test_a_reused_publish_buffer_never_mixes_messages(bus_settings):
    """Large frames are encoded into one buffer per publisher; each sample keeps its own bytes,
    also when the size changes from one message to the next."""
    sizes = [(600, 800), (480, 640), (600, 800), (88, 200), (600, 800)]
    sent = [
        Frame(
            rgb=np.full((h, w, 3), index, np.uint8),
            semantic=np.full((h, w), index % 13, np.uint8),
            sim="sim0",
            seq=index,
            sim_time_s=index,
        )
        for index, (h, w) in enumerate(sizes)
    ]
    with Bus.connect(bus_settings, "pytest") as bus:
        inbox = bus.subscribe(FRAME, delivery=Delivery.RELIABLE, sim="sim0")
        publisher = bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim="sim0")
        deadline = time.monotonic() + 10
        while not publisher.has_subscribers and time.monotonic() < deadline:
            time.sleep(0.02)
        for frame in sent:
            publisher.put(frame)
        got = [inbox.recv(timeout=10) for _ in sent]
    for frame, received in zip(sent, got, strict=True):
        assert received is not None
        assert received.message.seq == frame.seq
        assert np.array_equal(received.message.rgb, frame.rgb)
        assert np.array_equal(received.message.semantic, frame.semantic)
