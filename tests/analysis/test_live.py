"""The dashboard's live stream (`GET /live`) of a real analysis service on a real router: what
a viewer sees is what was published, its images are encoded once for every viewer, a viewer
that reads slowly skips to the newest tick, and a stop ends every stream."""

from __future__ import annotations

import asyncio
import base64
import json
import signal
import threading
import time
from collections.abc import Iterator

import cv2
import httpx
import numpy as np
import pytest

from services.analysis.live import LiveFeed, Newest, data_url, event_of, reconstruction
from services.core.bus import Bus
from services.core.labels import CARLA_LABELS, PAPER, colourise
from services.core.messages import DriveState, Frame, JobEvent, JobStatus, Latent, Steering
from services.core.settings import Settings
from services.core.topics import FRAME, JOB, LATENT, STATE, STEERING
from services.stack.launcher import free_port
from tests.analysis.conftest import ServedApi, served_api
from tests.conftest import bus_env
from tests.helpers.processes import router_process

pytestmark = [pytest.mark.bus, pytest.mark.slow]

SIM = "livetest"
HEIGHT, WIDTH = 88, 200
PUBLISH_HZ = 20.0
DASHBOARD_HZ = 5.0  # below the publishing rate: the feed keeps to its own


def semantic_of(seq: int) -> np.ndarray:
    """Stripes of every label, shifted by seq: each frame's map differs and is checkable."""
    return np.broadcast_to((np.arange(WIDTH) // 10 + seq) % 13, (HEIGHT, WIDTH)).astype(np.uint8)


def rgb_of(seq: int) -> np.ndarray:
    rgb = np.empty((HEIGHT, WIDTH, 3), dtype=np.uint8)
    rgb[..., 0] = np.arange(WIDTH) * 255 // WIDTH
    rgb[..., 1] = (np.arange(HEIGHT) * 255 // HEIGHT)[:, None]
    rgb[..., 2] = (seq * 10) % 256
    return rgb


def steer_of(seq: int) -> float:
    return ((seq % 20) - 10) / 20


def in_lane_of(seq: int) -> bool:
    return seq % 4 != 0


class Publisher:
    """What a running pipeline publishes for one simulator, derived from seq, and job events."""

    def __init__(self, settings: Settings):
        self.bus = Bus.connect(settings, "live-test")
        self.frames = self.bus.publisher(FRAME, sim=SIM)
        self.latents = self.bus.publisher(LATENT, sim=SIM)
        self.steering = self.bus.publisher(STEERING, sim=SIM)
        self.states = self.bus.publisher(STATE, sim=SIM)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        seq = 0
        while not self.stop.wait(1.0 / PUBLISH_HZ):
            t = seq / 10
            semantic = semantic_of(seq)
            self.frames.put(
                Frame(
                    rgb=rgb_of(seq),
                    semantic=semantic,
                    sim=SIM,
                    seq=seq,
                    sim_time_s=t,
                    steer_expert=steer_of(seq) / 2,
                    town="Town02",
                    weather=4,
                )
            )
            self.latents.put(
                Latent(
                    latent=np.ones(8, dtype=np.float32),
                    sim=SIM,
                    seq=seq,
                    sim_time_s=t,
                    model="test-perception",
                    remapping=PAPER.name,
                    num_classes=len(PAPER.target_labels),
                    semantic=PAPER.apply(semantic),
                )
            )
            self.steering.put(
                Steering(sim=SIM, seq=seq, steer=steer_of(seq), sim_time_s=t, model="test-control")
            )
            self.states.put(
                DriveState(
                    sim=SIM,
                    seq=seq,
                    sim_time_s=t,
                    steer_applied=steer_of(seq),
                    driver="bus",
                    in_lane=in_lane_of(seq),
                    distance_m=seq * 0.6,
                    lane_departures=seq // 4,
                    samples=seq + 1,  # the drive began at seq 0
                    in_lane_samples=sum(map(in_lane_of, range(seq + 1))),
                )
            )
            seq += 1

    def job(self, event: JobEvent) -> None:
        self.bus.publisher(JOB, job=event.job).put(event)

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.bus.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory) -> Iterator[tuple[ServedApi, Publisher]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process(endpoint, bus_env(endpoint)):
        settings = Settings(zenoh_connect=[endpoint], zenoh_listen=[endpoint], instance="pytest")
        publisher = Publisher(settings)
        env = {
            "SLR_ZENOH_CONNECT": endpoint,
            "SLR_SIM_ID": SIM,
            "SLR_DASHBOARD_HZ": str(DASHBOARD_HZ),
        }
        try:
            with served_api(tmp_path_factory.mktemp("live"), **env) as api:
                deadline = time.monotonic() + 30
                while httpx.get(f"{api.url}/health", timeout=5).status_code != 200:
                    assert time.monotonic() < deadline, "the service did not join the bus"
                    time.sleep(0.2)
                yield api, publisher
        finally:
            publisher.close()


def live_events(
    url: str, count: int, until=lambda event: True, while_watching=lambda: None
) -> list[dict]:
    """`count` live events, read as a browser's EventSource would, once `until` holds;
    `while_watching` runs on each event until then (the feed is subscribed while one views)."""
    events: list[dict] = []
    with httpx.stream("GET", f"{url}/live", timeout=30) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        kind = None
        for line in response.iter_lines():
            if line.startswith("event: "):
                kind = line[len("event: ") :]
            elif line.startswith("data: "):
                assert kind == "live"
                event = json.loads(line[len("data: ") :])
                if not events and not until(event):
                    while_watching()
                if events or until(event):
                    events.append(event)
                if len(events) >= count:
                    return events
    raise AssertionError(f"the stream ended after {len(events)} events")


def image_of(url: str) -> np.ndarray:
    """A data URL's image as RGB."""
    head, _, body = url.partition(",")
    assert head in ("data:image/png;base64", "data:image/jpeg;base64"), head
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(body), np.uint8), cv2.IMREAD_COLOR)
    return bgr[..., ::-1]


def driving(event: dict) -> bool:
    return all(event[k] is not None for k in ("frame", "latent", "steering", "state"))


def test_a_viewer_sees_what_the_pipeline_published(live):
    api, _ = live
    events = live_events(api.url, 3, until=driving)
    for event in events:
        assert event["bus"] == "connected" and event["sim"] == SIM
        frame = event["frame"]
        seq = frame["seq"]
        assert (frame["town"], frame["weather"], frame["width"], frame["height"]) == (
            "Town02",
            4,
            WIDTH,
            HEIGHT,
        )
        assert frame["steer_expert"] == pytest.approx(steer_of(seq) / 2)
        # label maps are lossless: every pixel's colour is its label's
        assert np.array_equal(image_of(event["semantic"]), colourise(semantic_of(seq)))
        camera = image_of(event["camera"]).astype(int)
        assert np.abs(camera - rgb_of(seq)).mean() < 3  # JPEG
        assert [x["name"] for x in event["semantic_labels"]] == CARLA_LABELS.names
        latent = event["latent"]
        assert (latent["remapping"], latent["model"]) == (PAPER.name, "test-perception")
        expected = colourise(PAPER.apply(semantic_of(latent["seq"])), PAPER.target_labels)
        assert np.array_equal(image_of(event["reconstruction"]), expected)
        assert [x["name"] for x in event["reconstruction_labels"]] == PAPER.target_labels.names
        steering = event["steering"]
        assert steering["steer"] == pytest.approx(steer_of(steering["seq"]))
        assert steering["model"] == "test-control"
        state = event["state"]
        assert state["in_lane"] == in_lane_of(state["seq"])
        assert state["lane_departures"] == state["seq"] // 4
    # 3 s of drive states later (about 60): the share is the drive's own, the window of its
    # departures, though the feed ticks at a quarter of their rate and began after the drive
    first = events[0]["state"]["seq"]
    (later,) = live_events(
        api.url, 1, until=lambda e: driving(e) and e["state"]["seq"] >= first + 3 * PUBLISH_HZ
    )
    assert later["in_lane_pct"] == pytest.approx(75.0, abs=5.0)
    drive = later["state"]
    assert later["in_lane_pct"] == 100.0 * drive["in_lane_samples"] / drive["samples"]
    assert "analysis" in {s["service"] for s in later["services"]}


def test_the_feed_keeps_to_its_rate_and_encodes_once_for_every_viewer(live):
    api, _ = live
    received: list[list[dict]] = [[] for _ in range(3)]
    window_s = 4.0

    def watch_for(into: list[dict]) -> None:
        deadline = time.monotonic() + window_s
        with httpx.stream("GET", f"{api.url}/live", timeout=30) as response:
            for line in response.iter_lines():
                if line.startswith("data: "):
                    into.append(json.loads(line[len("data: ") :]))
                if time.monotonic() > deadline:
                    return

    before = httpx.get(f"{api.url}/live/status").json()
    viewers = [threading.Thread(target=watch_for, args=(r,)) for r in received]
    for viewer in viewers:
        viewer.start()
    for viewer in viewers:
        viewer.join()
    after = httpx.get(f"{api.url}/live/status").json()
    ticks = after["ticks"] - before["ticks"]
    encoded = after["encoded"] - before["encoded"]
    assert after["hz"] == DASHBOARD_HZ
    # at most SLR_DASHBOARD_HZ ticks a second, though frames come at 20 Hz
    assert ticks <= DASHBOARD_HZ * (window_s + 1.5)
    assert ticks >= DASHBOARD_HZ * window_s * 0.5
    # three images a tick at most (camera, map, reconstruction), however many viewers
    assert encoded <= 3 * ticks
    for events in received:
        assert len(events) >= 0.8 * DASHBOARD_HZ * window_s
        ticks_seen = [e["tick"] for e in events]
        assert ticks_seen == sorted(set(ticks_seen))


def test_job_events_reach_the_viewers(live):
    api, publisher = live
    event = JobEvent(
        job="0123456789abcdef", kind="label_removal", status=JobStatus.RUNNING, progress=0.25
    )
    # published while a viewer watches: the feed subscribes to job events only then
    seen = live_events(
        api.url,
        1,
        until=lambda e: any(j["job"] == event.job for j in e["jobs"]),
        while_watching=lambda: publisher.job(event),
    )
    job = next(j for j in seen[0]["jobs"] if j["job"] == event.job)
    assert (job["kind"], job["status"], job["progress"]) == ("label_removal", "running", 0.25)


def test_a_viewer_that_reads_slowly_skips_to_the_newest_tick(live):
    _, publisher = live

    def tick_of(event: bytes) -> int:
        return json.loads(event.split(b"data: ", 1)[1])["tick"]

    async def watch(feed: LiveFeed) -> tuple[list[int], list[int], dict]:
        fast, slow = feed.stream(), feed.stream()
        fast_ticks: list[int] = []
        slow_ticks: list[int] = []

        async def read_fast() -> None:
            async for event in fast:
                fast_ticks.append(tick_of(event))
                if len(fast_ticks) >= 50:
                    return

        async def read_slow() -> None:
            for _ in range(3):
                slow_ticks.append(tick_of(await anext(slow)))
                await asyncio.sleep(1.0)  # busy elsewhere: the ticks meanwhile are not queued

        await asyncio.gather(read_fast(), read_slow())
        status = feed.status()
        await fast.aclose()
        await slow.aclose()
        await feed.close()
        return fast_ticks, slow_ticks, status

    with Bus.connect(publisher.bus.settings, "live-test-feed") as bus:
        feed = LiveFeed(20.0, SIM, lambda: bus, lambda: "connected", lambda name: None)
        fast_ticks, slow_ticks, status = asyncio.run(watch(feed))
    assert fast_ticks == list(range(fast_ticks[0], fast_ticks[0] + len(fast_ticks)))
    gaps = [b - a for a, b in zip(slow_ticks, slow_ticks[1:], strict=False)]
    assert min(gaps) > 5, slow_ticks  # about 20 ticks a second went by between its reads
    slow_status = status["viewers"][1]
    assert slow_status["skipped"] >= sum(gaps) - len(gaps)
    assert slow_status["sent"] == 3


def test_the_feed_stops_watching_once_no_one_views(live):
    api, _ = live
    live_events(api.url, 1)
    deadline = time.monotonic() + 15
    while httpx.get(f"{api.url}/live/status").json()["watching"]:
        assert time.monotonic() < deadline, "the feed kept its subscriptions"
        time.sleep(0.5)


def test_without_a_router_the_feed_says_what_it_waits_for(tmp_path):
    with served_api(tmp_path) as api:
        (event,) = live_events(api.url, 1)
        assert event["bus"].startswith("waiting for tcp/127.0.0.1:")
        assert event["frame"] is None and event["camera"] is None and event["services"] == []


def test_a_stop_ends_every_open_stream(tmp_path):
    with served_api(tmp_path) as api:
        ended = threading.Event()

        def view() -> None:
            with httpx.stream("GET", f"{api.url}/live", timeout=30) as response:
                for _ in response.iter_lines():
                    pass
            ended.set()

        for _ in range(2):
            threading.Thread(target=view, daemon=True).start()
        time.sleep(1.5)
        started = time.monotonic()
        api.process.send_signal(signal.SIGINT)
        api.process.wait(timeout=10)
        assert time.monotonic() - started < 3.0
        assert ended.wait(2)
        log = api.process.stderr.read()
        assert "Traceback" not in log and "CancelledError" not in log, log


def test_the_share_in_lane_is_the_drives_beside_its_departures():
    # a feed that began watching after the drive's one departure still says it was out of lane
    state = DriveState(
        sim=SIM,
        seq=41,
        sim_time_s=4.1,
        steer_applied=0.0,
        in_lane=True,
        lane_departures=1,
        samples=42,
        in_lane_samples=36,
    )
    event = event_of(7, "connected", SIM, Newest(state=state))
    assert event["in_lane_pct"] == pytest.approx(100.0 * 36 / 42)
    assert event["state"]["lane_departures"] == 1
    uncounted = state.model_copy(update={"samples": 0, "in_lane_samples": 0})
    assert event_of(8, "connected", SIM, Newest(state=uncounted))["in_lane_pct"] is None
    assert event_of(9, "connected", SIM, None)["in_lane_pct"] is None


def test_reconstructions_are_drawn_in_their_label_sets_palette():
    label_map = semantic_of(3)
    compact = PAPER.apply(label_map)
    paper = Latent(
        latent=np.zeros(2, np.float32),
        sim=SIM,
        seq=0,
        sim_time_s=0.0,
        remapping="paper",
        num_classes=len(PAPER.target_labels),
        semantic=compact,
    )
    url, labels = reconstruction(paper, PAPER)
    assert np.array_equal(image_of(url), colourise(compact, PAPER.target_labels))
    assert [x["name"] for x in labels] == PAPER.target_labels.names
    # a table the service does not know: 13 classes read as CARLA's, another size as nothing
    unknown = Latent(latent=paper.latent, sim=SIM, seq=0, sim_time_s=0.0, semantic=label_map)
    url, labels = reconstruction(unknown, None)
    assert np.array_equal(image_of(url), colourise(label_map))
    assert reconstruction(paper, None) == (None, [])
    assert data_url(colourise(label_map), "png").startswith("data:image/png;base64,")
