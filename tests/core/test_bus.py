"""The bus against a real Zenoh router that each test starts on a free loopback port."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.core.bus import QUERY_QUEUE, Bus, SequenceGapError, zenoh_config
from services.core.messages import Frame, SimCommand, SimReply, Steering
from services.core.topics import COMMAND, FRAME, STEERING, Delivery
from services.core.wire import DecodeError
from services.stack.launcher import stop_process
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
                assert isinstance(frame, Frame)
                assert received.key == f"{bus_settings.namespace}/sim/sim0/frame"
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


@pytest.mark.own_router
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


def wait_until(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def a_frame(seq: int) -> Frame:
    rgb, semantic = pattern(seq, 88, 200)
    return Frame(rgb=rgb, semantic=semantic, sim="sim0", seq=seq, sim_time_s=seq * 0.1)


def test_garbage_never_pushes_a_valid_sample_out_of_a_live_ring(bus_settings):
    with Bus.connect(bus_settings, "pytest") as bus:
        live = bus.subscribe(FRAME, depth=1)  # a stage's input: the newest frame only
        publisher = bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim="sim0")
        assert wait_until(lambda: publisher.has_subscribers)
        publisher.put(a_frame(3))
        valid = a_frame(4).encode()
        for cut in range(1, 201):  # 200 truncated frames after the valid one
            publisher.put_raw(valid[: cut * 300])
        assert wait_until(lambda: live.status().received == 201)
        received = live.recv(timeout=1)
        status = live.status()
    assert received is not None and received.message.seq == 3
    assert status.malformed == {"truncated": 200} and status.dropped == 0
    assert (status.received, status.delivered, status.queued) == (201, 1, 0)


def test_a_subscription_accounts_for_every_sample_it_received(bus_settings):
    with Bus.connect(bus_settings, "pytest") as bus:
        inbox = bus.subscribe(STEERING, delivery=Delivery.RELIABLE, sim="sim0")
        ring = bus.subscribe(STEERING, delivery=Delivery.LATEST, depth=2, sim="sim0")
        publisher = bus.publisher(STEERING, sim="sim0")
        assert wait_until(lambda: publisher.has_subscribers)
        for seq in range(5):
            publisher.put(Steering(sim="sim0", seq=seq, steer=0.0))
        publisher.put_raw(b'{"schema":"slr.Steering/1","sim":"sim0"}')  # no seq, no steer
        publisher.put(Steering(sim="sim0", seq=9, steer=0.0))
        publisher.put_raw(  # a valid payload, its encoding naming another schema
            Steering(sim="sim0", seq=9, steer=0.0).encode(), "application/json;slr.Latent/1"
        )
        assert wait_until(lambda: inbox.status().received == 8 == ring.status().received)
        got = [inbox.recv(timeout=1).message.seq for _ in range(6)]
        assert inbox.recv(timeout=0.2) is None  # the two malformed ones are counted, not given
        reliable, live = inbox.status(), ring.status()
        malformed = dict(bus.malformed.counts)
    assert got == [0, 1, 2, 3, 4, 9]
    assert reliable.malformed == {"field": 1, "schema": 1} == live.malformed
    assert (reliable.delivered, reliable.dropped, reliable.queued) == (6, 0, 0)
    assert (live.delivered, live.dropped, live.queued) == (0, 4, 2)  # the newest two wait
    assert live.key_expr == f"{bus_settings.namespace}/control/sim0/steering"
    assert live.delivery == "latest"
    assert malformed == {"field": 2, "schema": 2}  # the bus counts both subscriptions


def next_query(queryable, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while (query := queryable.try_recv()) is None and time.monotonic() < deadline:
        time.sleep(0.02)
    return query


def until_queries_arrive(sender: Bus, key: str, queryable) -> None:
    """Ask until a query reaches `queryable` (and answer it): the router knows the route."""
    for _ in range(20):
        replies = sender.session.get(key, payload=b"ping", timeout=0.5)
        query = next_query(queryable, timeout_s=0.5)
        if query is not None:
            query.drop()
            list(replies)
            return
    raise AssertionError(f"no query reached {key}")


def test_a_flood_of_queries_never_blocks_the_session_that_holds_the_queryable(bus_settings):
    with Bus.connect(bus_settings, "service") as service, Bus.connect(bus_settings) as sender:
        queryable, key = service.queryable(COMMAND, sim="sim0")  # polled only at the end
        until_queries_arrive(sender, key, queryable)
        inbox = service.subscribe(STEERING, delivery=Delivery.RELIABLE, sim="sim0")
        publisher = sender.publisher(STEERING, sim="sim0")
        assert wait_until(lambda: publisher.has_subscribers)
        pending = [sender.session.get(key, payload=b"x", timeout=2.0) for _ in range(600)]
        publisher.put(Steering(sim="sim0", seq=1, steer=0.0))
        received = inbox.recv(timeout=5)  # zenoh's default FIFO would hold its thread by now
        held = 0
        while queryable.try_recv() is not None:
            held += 1
        del pending
    assert received is not None and received.message.seq == 1
    assert 0 < held <= QUERY_QUEUE


def test_malformed_requests_are_counted_apart_and_in_the_bus_total(bus_settings):
    requests = [
        None,
        b"\x00",
        b'{"schema":"slr.SimCommand/1","action":"explode"}',
        SimCommand(action="status").encode(),
    ]
    kinds = []
    with Bus.connect(bus_settings, "service") as service, Bus.connect(bus_settings) as sender:
        queryable, key = service.queryable(COMMAND, sim="sim0")
        until_queries_arrive(sender, key, queryable)
        for payload in requests:
            replies = sender.session.get(
                key, timeout=5.0, **({"payload": payload} if payload else {})
            )
            query = next_query(queryable)
            try:
                service.request_of(query, SimCommand.SCHEMA)
                kinds.append(None)
            except DecodeError as err:
                kinds.append(err.kind)
            Bus.reply(query, key, SimReply(ok=True))
            assert [r.ok is not None for r in replies] == [True]
    assert kinds == ["field", "garbage", "field", None]
    assert service.malformed_requests.counts == {"field": 2, "garbage": 1}
    assert service.malformed.counts == {"field": 2, "garbage": 1}
