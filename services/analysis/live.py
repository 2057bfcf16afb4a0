"""The dashboard's live feed (docs/dashboard.md): one simulator's newest frame, latent, steering
and drive state, the services alive and the job events, built into one server-sent event per
tick, at most `SLR_DASHBOARD_HZ` ticks a second and only while someone watches.

Each tick's event is built once, its images encoded only when a new frame or latent arrived,
and the same bytes go to every viewer. A viewer waits for the newest tick and takes it when
it is ready again, so one that reads slowly skips ticks instead of queueing them: a viewer
holds at most one event, the transport's buffer aside.
"""

from __future__ import annotations

import asyncio
import base64
import collections
import contextlib
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import orjson

from services.core.labels import CARLA_LABELS, RemappingTable, colourise
from services.core.messages import DriveState, Frame, JobEvent, Latent, Steering
from services.core.topics import FRAME, JOB, LATENT, STATE, STEERING, Delivery

if TYPE_CHECKING:
    from services.core.bus import Bus, Subscription

JOBS_KEPT = 50  # job events a tick carries: the newest of each job
ALIVE_EVERY_S = 2.0  # how often the services alive on the bus are asked for
HEARTBEAT_S = 1.0  # a tick goes out this often even when nothing changed
IDLE_STOP_S = 5.0  # the subscriptions close this long after the last viewer left
JPEG_QUALITY = 85


def data_url(rgb: np.ndarray, kind: str) -> str:
    """An (H, W, 3) RGB image as a `data:` URL; JPEG for camera images, PNG for label maps
    (lossless, so a label's colour stays exact)."""
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if kind == "jpeg":
        ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    else:
        ok, encoded = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError(f"opencv could not encode a {rgb.shape} image as {kind}")
    return f"data:image/{kind};base64,{base64.b64encode(encoded.tobytes()).decode()}"


def reconstruction(
    latent: Latent, table: RemappingTable | None
) -> tuple[str | None, list[dict[str, Any]]]:
    """Perception's decoded map in its label set's palette, and that label set: the table the
    latent names; the 13 CARLA labels for a 13-class map of a table the service does not
    know; nothing for another size (a palette guessed would name the wrong labels)."""
    if latent.semantic is None:
        return None, []
    label_set = table.target_labels if table is not None else None
    if label_set is None or len(label_set) != latent.num_classes:
        if latent.num_classes != len(CARLA_LABELS):
            return None, []
        label_set = CARLA_LABELS
    return data_url(colourise(latent.semantic, label_set), "png"), label_set.to_dict()["labels"]


@dataclass
class Newest:
    """What the watch has seen last, and the images encoded for it."""

    frame: Frame | None = None
    latent: Latent | None = None
    steering: Steering | None = None
    state: DriveState | None = None
    camera: str | None = None
    semantic: str | None = None
    reconstruction: str | None = None
    reconstruction_labels: list[dict[str, Any]] = field(default_factory=list)
    services: list[dict[str, str]] = field(default_factory=list)
    jobs: collections.OrderedDict[str, dict[str, Any]] = field(
        default_factory=collections.OrderedDict
    )


class LiveWatch:
    """The live keys of one simulator and the job events, subscribed latest-only on a bus;
    `take()` folds what arrived since into `newest` and says whether anything changed."""

    def __init__(self, bus: Bus, sim: str, table_of: Callable[[str], RemappingTable | None]):
        self.bus, self.table_of = bus, table_of
        self.encoded = 0  # images encoded: once per new frame or latent
        self.newest = Newest()
        live = {"delivery": Delivery.LATEST, "depth": 1, "sim": sim}
        self.frames = bus.subscribe(FRAME, **live)
        self.latents = bus.subscribe(LATENT, **live)
        self.steering = bus.subscribe(STEERING, **live)
        self.states = bus.subscribe(STATE, **live)
        self.jobs = bus.subscribe(JOB)  # reliable: every status change
        self._stop = threading.Event()
        self._alive_changed = False
        # asking who is alive waits for replies: on a thread of its own, it never delays a tick
        self._alive = threading.Thread(target=self._ask_alive, name="live-alive", daemon=True)
        self._alive.start()

    @property
    def subscriptions(self) -> tuple[Subscription, ...]:
        return (self.frames, self.latents, self.steering, self.states, self.jobs)

    def _ask_alive(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(Exception):  # a bus going down: the next ask says so
                services = self.bus.alive(timeout_s=0.5)
                if services != self.newest.services:
                    self.newest.services, self._alive_changed = services, True
            self._stop.wait(ALIVE_EVERY_S)

    @staticmethod
    def last(subscription: Subscription) -> Any:
        message = None
        while (received := subscription.try_recv()) is not None:
            message = received.message
        return message

    def take(self) -> bool:
        newest, changed = self.newest, self._alive_changed
        self._alive_changed = False
        if (frame := self.last(self.frames)) is not None:
            newest.frame, changed = frame, True
            newest.camera = data_url(frame.rgb, "jpeg")
            newest.semantic = data_url(colourise(frame.semantic), "png")
            self.encoded += 2
        if (latent := self.last(self.latents)) is not None:
            newest.latent, changed = latent, True
            table = self.table_of(latent.remapping) if latent.remapping else None
            newest.reconstruction, newest.reconstruction_labels = reconstruction(latent, table)
            self.encoded += newest.reconstruction is not None
        if (steering := self.last(self.steering)) is not None:
            newest.steering, changed = steering, True
        if (state := self.last(self.states)) is not None:
            newest.state, changed = state, True
        while (received := self.jobs.try_recv()) is not None:
            event: JobEvent = received.message
            newest.jobs[event.job] = event.model_dump(mode="json", exclude={"result"})
            newest.jobs.move_to_end(event.job)
            while len(newest.jobs) > JOBS_KEPT:
                newest.jobs.popitem(last=False)
            changed = True
        return changed

    def close(self) -> None:
        self._stop.set()
        for subscription in self.subscriptions:
            self.bus.release(subscription)


def in_lane_pct(state: DriveState | None) -> float | None:
    """The share of the drive in lane (0..100), from the simulator's own counts: the window of
    its lane departures. None before a state, or from a simulator that does not count."""
    if state is None or not state.samples:
        return None
    return 100.0 * state.in_lane_samples / state.samples


def event_of(tick: int, bus_status: str, sim: str, newest: Newest | None) -> dict[str, Any]:
    """One tick's event (docs/dashboard.md lists its fields)."""
    n = newest or Newest()
    frame = n.frame
    return {
        "tick": tick,
        "bus": bus_status,
        "sim": sim,
        "frame": None
        if frame is None
        else {
            "seq": frame.seq,
            "sim_time_s": frame.sim_time_s,
            "town": frame.town,
            "weather": frame.weather,
            "width": int(frame.rgb.shape[1]),
            "height": int(frame.rgb.shape[0]),
            "steer_expert": frame.steer_expert,
            "speed_mps": frame.speed_mps,
        },
        "camera": n.camera,
        "semantic": n.semantic,
        "semantic_labels": CARLA_LABELS.to_dict()["labels"],
        "reconstruction": n.reconstruction,
        "reconstruction_labels": n.reconstruction_labels,
        "latent": None
        if n.latent is None
        else {
            "seq": n.latent.seq,
            "sim_time_s": n.latent.sim_time_s,
            "model": n.latent.model,
            "remapping": n.latent.remapping,
            "num_classes": n.latent.num_classes,
        },
        "steering": None if n.steering is None else n.steering.model_dump(mode="json"),
        "state": None if n.state is None else n.state.model_dump(mode="json"),
        "in_lane_pct": in_lane_pct(n.state),
        "services": n.services,
        "jobs": list(reversed(n.jobs.values())),
    }


def sse(event: dict[str, Any]) -> bytes:
    """A server-sent `live` event (orjson writes no newline, so one `data:` line holds it)."""
    return b"event: live\ndata: " + orjson.dumps(event) + b"\n\n"


@dataclass
class Viewer:
    since: int  # the newest tick when it came: every later one is sent or skipped
    sent: int = 0

    def skipped(self, tick: int) -> int:
        """Ticks built since it came that it did not get (it was still sending an older one,
        or is now)."""
        return max(0, tick - self.since - self.sent)


class LiveFeed:
    """Ticks while viewers watch; `stream()` is one viewer's events.

    `bus` and `bus_status` are read at each tick: the analysis service hands its bus over once
    its router answers, and the feed subscribes then."""

    def __init__(
        self,
        hz: float,
        sim: str,
        bus: Callable[[], Bus | None],
        bus_status: Callable[[], str],
        table_of: Callable[[str], RemappingTable | None],
    ):
        self.period_s = 1.0 / hz
        self.hz, self.sim = hz, sim
        self.bus, self.bus_status, self.table_of = bus, bus_status, table_of
        self.tick = 0
        self.event = b""
        self.viewers: dict[int, Viewer] = {}
        self.watch: LiveWatch | None = None
        self.encoded_before = 0  # images encoded by watches that have closed
        self._last_tick = 0.0  # monotonic time of the newest tick
        self._ticked: asyncio.Condition | None = None
        self._producer: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.ending = False  # the service stops: every stream ends

    def status(self) -> dict[str, Any]:
        return {
            "hz": self.hz,
            "watching": self.watch is not None,
            "ticks": self.tick,
            "encoded": self.encoded_before + (self.watch.encoded if self.watch else 0),
            "viewers": [
                {"sent": v.sent, "skipped": v.skipped(self.tick)} for v in self.viewers.values()
            ],
        }

    def build(self) -> bytes | None:
        """The next tick's event, or None when nothing changed since the last one (runs in a
        worker thread: decoding what arrived and encoding images stay off the event loop)."""
        bus = self.bus()
        if bus is not None and (self.watch is None or self.watch.bus is not bus):
            self.close_watch()
            self.watch = LiveWatch(bus, self.sim, self.table_of)
        changed = self.watch.take() if self.watch is not None else False
        if not changed and self.tick and time.monotonic() - self._last_tick < HEARTBEAT_S:
            return None
        newest = self.watch.newest if self.watch is not None else None
        return sse(event_of(self.tick + 1, self.bus_status(), self.sim, newest))

    async def produce(self) -> None:
        loop = asyncio.get_running_loop()
        idle_since: float | None = None
        try:
            while True:
                started = loop.time()
                if self.viewers:
                    idle_since = None
                elif idle_since is None:
                    idle_since = started
                elif started - idle_since > IDLE_STOP_S:
                    return
                if self.viewers and (event := await asyncio.to_thread(self.build)) is not None:
                    self.event, self.tick, self._last_tick = event, self.tick + 1, time.monotonic()
                    async with self._ticked:
                        self._ticked.notify_all()
                await asyncio.sleep(max(0.0, self.period_s - (loop.time() - started)))
        finally:
            await asyncio.to_thread(self.close_watch)
            self._producer = None

    def close_watch(self) -> None:
        if self.watch is not None:
            self.encoded_before += self.watch.encoded
            self.watch.close()
            self.watch = None

    async def stream(self) -> AsyncIterator[bytes]:
        """One viewer's events: the newest tick each time it is ready for one."""
        if self._ticked is None:
            self._ticked, self._loop = asyncio.Condition(), asyncio.get_running_loop()
        seen = self.tick
        viewer = Viewer(since=max(0, seen - 1))
        self.viewers[id(viewer)] = viewer
        if self._producer is None:
            self._producer = asyncio.create_task(self.produce(), name="live-feed")
        try:
            if seen:  # the newest tick at once: a page shows something before the next
                viewer.sent += 1
                yield self.event
            while True:
                async with self._ticked:
                    await self._ticked.wait_for(lambda seen=seen: self.tick > seen or self.ending)
                if self.ending:
                    return
                seen = self.tick
                viewer.sent += 1
                yield self.event
        finally:
            del self.viewers[id(viewer)]

    def end_streams(self) -> None:
        """End every viewer's stream (callable from any thread, a signal handler too)."""
        self.ending = True
        if self._loop is not None and self._ticked is not None:
            self._loop.call_soon_threadsafe(asyncio.ensure_future, self._wake_streams())

    async def _wake_streams(self) -> None:
        async with self._ticked:
            self._ticked.notify_all()

    async def close(self) -> None:
        if self._producer is not None:
            self._producer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._producer
        self.close_watch()
