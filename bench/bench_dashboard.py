"""The closed loop with dashboards open: a real `slr up` on free loopback ports drives in
lockstep as fast as the loop goes (unpaced: at a paced 10 Hz the loop would keep its rate by
construction while it has headroom, so the ratio would judge nothing) while three clients of
`GET /live` read every event (parse the stream, decode its JSON and its three images) or none
do, in interleaved windows; the loop's rate and frame -> steering latency from a subscriber on
the bus, the feed's ticks and images from `GET /live/status`.

Goal: with three dashboards the loop keeps >= 95% of its rate and p50 latency grows <= 5%.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
import zenoh

from bench.harness import Verdict, table, verdict
from services.analysis.live import IDLE_STOP_S
from services.core.bus import Bus
from services.core.messages import decode
from services.core.settings import Settings
from services.core.topics import FRAME, LATENT, STATE, STEERING, Topic
from services.stack.launcher import free_port, stop_process
from services.stack.processes import PROCESSES
from tests.helpers.processes import UpProcess

REPO = Path(__file__).resolve().parent.parent
SIM = "sim0"  # the simulator `slr up` runs
VIEWERS = 3
CONDITIONS = ("none", "three") * 4  # in turn, so drift from other jobs hits both alike
WARMUP_S = 10.0  # of driving before the first window: the models' first passes are slow
WINDOW_S = 10.0
OPENED_SETTLE_S = 3.0  # after every dashboard has its first event
CLOSED_SETTLE_S = IDLE_STOP_S + 1.0  # the feed unsubscribes this long after its last viewer
START_TIMEOUT_S = 120.0
RECEIVED_ENOUGH = 0.9  # of the ticks the feed built, each dashboard received


class Stack(UpProcess):
    """`slr up` on its own router and API ports and data directory."""

    def __init__(self, data_dir: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.api = f"http://127.0.0.1:{free_port()}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("SLR_")}
        env.update(
            SLR_ZENOH_CONNECT=self.endpoint,
            SLR_ZENOH_LISTEN=self.endpoint,
            SLR_API_PORT=self.api.rpartition(":")[2],
            SLR_DATA_DIR=data_dir,
            SLR_SIM_RATE_HZ="0",  # as fast as the loop goes: the rate is the headroom
            PYTHONPATH=str(REPO),
            PYTHONUNBUFFERED="1",
        )
        super().__init__(env, cwd=REPO)

    def service_processes(self) -> dict[str, psutil.Process]:
        """Each service's process by name, found by the module `slr up` started it as."""
        found = {}
        for child in psutil.Process(self.process.pid).children(recursive=True):
            command = child.cmdline()
            for spec in PROCESSES:
                if spec.module in command:
                    found[spec.name] = child
        return found


@dataclass
class LoopProbe:
    """Arrival times of frames, latents, steering and drive states at this process, taken first
    thing in zenoh's callback: one clock for frame -> steering latency, and for its two stages."""

    bus: Bus
    frames: list[tuple[float, int]] = field(default_factory=list)  # (perf_counter s, seq)
    latents: list[tuple[float, int]] = field(default_factory=list)
    steering: list[tuple[float, int]] = field(default_factory=list)
    states: list[tuple[float, str, int]] = field(default_factory=list)  # driver, takeovers

    def __post_init__(self) -> None:
        self._subscribers = [
            self._subscribe(FRAME, lambda t, m: self.frames.append((t, m.seq))),
            self._subscribe(LATENT, lambda t, m: self.latents.append((t, m.seq))),
            self._subscribe(STEERING, lambda t, m: self.steering.append((t, m.seq))),
            self._subscribe(
                STATE, lambda t, m: self.states.append((t, m.driver, m.expert_takeovers))
            ),
        ]

    def _subscribe(self, topic: Topic, record: Callable[[float, Any], None]) -> zenoh.Subscriber:
        def on_sample(sample: zenoh.Sample) -> None:
            arrived = time.perf_counter()
            record(arrived, decode(sample.payload.to_bytes(), str(sample.encoding), topic.schema))

        key = topic.key(self.bus.namespace, sim=SIM)
        return self.bus.session.declare_subscriber(key, on_sample)

    def wait_driving(self, deadline: float) -> None:
        """Until drive states arrive that slr's pipeline steered."""
        while time.monotonic() < deadline:
            if self.states and self.states[-1][1] == "bus":
                return
            time.sleep(0.2)
        raise RuntimeError(f"the loop never drove by the bus: states {self.states[-3:]}")

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def latencies_in(
    causes: list[tuple[float, int]], effects: list[tuple[float, int]], start: float, end: float
) -> tuple[list[float], int]:
    """Seconds from cause to effect (frame -> steering, say) for each effect arriving in the
    window, paired with the newest cause of its seq that arrived before it; and how many effects
    had no such cause."""
    events = sorted(
        [(t, 0, seq) for t, seq in causes if start - 1.0 <= t < end]
        + [(t, 1, seq) for t, seq in effects if start <= t < end]
    )
    cause_at: dict[int, float] = {}
    latencies, unpaired = [], 0
    for t, is_effect, seq in events:
        if not is_effect:
            cause_at[seq] = t
        elif seq in cause_at:
            latencies.append(t - cause_at.pop(seq))
        else:
            unpaired += 1
    return latencies, unpaired


@dataclass
class Window:
    condition: str
    seconds: float
    loop_hz: float
    frames_hz: float
    latencies: list[float]  # frame -> steering
    perception: list[float]  # frame -> latent
    unpaired: int
    takeovers: int  # ticks the expert steered because steering came late
    ticks: int  # the feed built in the window
    encoded: int  # images the feed encoded in the window
    watching: bool  # the feed was subscribed to the live keys during the window
    received: list[int]  # events each dashboard received in the window
    cpu_s: dict[str, float]  # CPU seconds per process in the window
    load: float  # the machine's 1-minute load average at the window's end: other jobs show


class Viewers:
    """`VIEWERS` dashboards in a process of their own (bench/dashboard_viewer.py)."""

    def __init__(self, api: str):
        self.process = subprocess.Popen(
            [sys.executable, "-m", "bench.dashboard_viewer", f"{api}/live", str(VIEWERS)],
            cwd=REPO,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        if self.process.stdout.readline().strip() != "ready":
            stop_process(self.process)
            raise RuntimeError("the dashboards did not get their first event")

    def close(self) -> list[dict]:
        """Stop them; what each dashboard received."""
        out, _ = self.process.communicate(timeout=30)
        dashboards = json.loads(out)
        for index, dashboard in enumerate(dashboards):
            if dashboard["errors"]:
                raise RuntimeError(f"dashboard {index}: {dashboard['errors']}")
        return dashboards


def cpu_seconds(processes: dict[str, psutil.Process]) -> dict[str, float]:
    return {name: sum(p.cpu_times()[:2]) for name, p in processes.items()}


def measure(
    condition: str,
    probe: LoopProbe,
    client: httpx.Client,
    stack: Stack,
    processes: dict[str, psutil.Process],
) -> tuple[Window, list[dict]]:
    """One window of `condition`; with dashboards, also what each of them received."""
    viewers = None
    if condition == "three":
        viewers = Viewers(stack.api)
        processes = {**processes, "dashboards": psutil.Process(viewers.process.pid)}
        time.sleep(OPENED_SETTLE_S)
    else:
        time.sleep(CLOSED_SETTLE_S)
    try:
        before = client.get(f"{stack.api}/live/status").json()
        cpu_before = cpu_seconds(processes)
        start, mono_start = time.perf_counter(), time.monotonic()
        time.sleep(WINDOW_S)
        end, mono_end = time.perf_counter(), time.monotonic()
        cpu_after = cpu_seconds(processes)
        after = client.get(f"{stack.api}/live/status").json()
    finally:
        dashboards = viewers.close() if viewers is not None else []
    states = [s for s in probe.states if start <= s[0] < end]
    if any(driver != "bus" for _, driver, _ in states):
        raise RuntimeError(f"the expert drove in the {condition} window, not slr's pipeline")
    latencies, unpaired = latencies_in(probe.frames, probe.steering, start, end)
    seconds = end - start
    window = Window(
        condition=condition,
        seconds=seconds,
        loop_hz=len(states) / seconds,
        frames_hz=sum(start <= t < end for t, _ in probe.frames) / seconds,
        latencies=latencies,
        perception=latencies_in(probe.frames, probe.latents, start, end)[0],
        unpaired=unpaired,
        takeovers=sum(max(0, b[2] - a[2]) for a, b in zip(states, states[1:], strict=False)),
        ticks=after["ticks"] - before["ticks"],
        encoded=after["encoded"] - before["encoded"],
        watching=before["watching"] or after["watching"],
        received=[sum(mono_start <= t < mono_end for t, _ in d["arrivals"]) for d in dashboards],
        cpu_s={name: cpu_after[name] - cpu_before[name] for name in cpu_after},
        load=os.getloadavg()[0],
    )
    return window, dashboards


def ms(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) * 1e3 if values else float("nan")


def cpu_percent(window: Window, process: str) -> float | str:
    if process not in window.cpu_s:
        return "—"
    return 100 * window.cpu_s[process] / window.seconds


def run() -> list[Verdict]:
    windows: list[Window] = []
    image_bytes = images = 0
    with tempfile.TemporaryDirectory() as data_dir, httpx.Client(timeout=10.0) as client:
        stack = Stack(data_dir)
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            stack.wait_healthy(stack.api, START_TIMEOUT_S)
            settings = Settings(zenoh_connect=[stack.endpoint], instance="bench-dashboard")
            with Bus.connect(settings, "bench") as bus:
                probe = LoopProbe(bus)
                try:
                    probe.wait_driving(deadline)
                    time.sleep(WARMUP_S)
                    processes = stack.service_processes()
                    for condition in CONDITIONS:
                        window, dashboards = measure(condition, probe, client, stack, processes)
                        windows.append(window)
                        images += sum(d["images"] for d in dashboards)
                        image_bytes += sum(d["image_bytes"] for d in dashboards)
                finally:
                    probe.close()
        finally:
            stack.stop()

    report(windows, images, image_bytes)

    def median_of(condition: str, value: Callable[[Window], float]) -> float:
        return statistics.median(value(w) for w in windows if w.condition == condition)

    loop_ratio = median_of("three", lambda w: w.loop_hz) / median_of("none", lambda w: w.loop_hz)
    p50_ratio = median_of("three", lambda w: ms(w.latencies, 50)) / median_of(
        "none", lambda w: ms(w.latencies, 50)
    )
    return [
        verdict(
            "bench_dashboard loop rate, three dashboards / none (medians of windows)",
            loop_ratio,
            0.95,
        ),
        verdict(
            "bench_dashboard p50 frame -> steering, three dashboards / none (medians of windows)",
            p50_ratio,
            1.05,
            higher_is_better=False,
        ),
    ]


def row(condition: str, windows: list[Window]) -> list[object]:
    """One window's figures, or the medians of several windows' figures."""

    def median(value: Callable[[Window], float | None]) -> float | str:
        values = [v for w in windows if (v := value(w)) is not None]
        return statistics.median(values) if values else "—"

    shares = [min(w.received) / w.ticks for w in windows if w.received and w.ticks]
    return [
        condition,
        median(lambda w: w.loop_hz),
        median(lambda w: ms(w.latencies, 50)),
        median(lambda w: ms(w.latencies, 99)),
        median(lambda w: ms(w.perception, 50)),
        sum(w.takeovers for w in windows),
        median(lambda w: statistics.median(w.received) / w.seconds if w.received else None),
        median(lambda w: w.ticks / w.seconds),
        f"{min(shares):.0%} {'yes' if min(shares) >= RECEIVED_ENOUGH else 'NO'}" if shares else "—",
        median(lambda w: w.encoded / w.seconds),
        median(lambda w: w.encoded / (w.frames_hz * w.seconds) if w.frames_hz else None),
        "yes" if any(w.watching for w in windows) else "no",
        median(lambda w: w.load),
    ]


def report(windows: list[Window], images: int, image_bytes: int) -> None:
    rows = [row(w.condition, [w]) for w in windows]
    for condition in dict.fromkeys(w.condition for w in windows):
        rows.append(row(f"{condition} med", [w for w in windows if w.condition == condition]))
    table(
        f"closed loop with {VIEWERS} dashboards on GET /live, or none, in {WINDOW_S:g} s windows "
        "in turn; med: the median of a condition's windows. p50, p99: frame -> steering, both "
        "arriving at one bus subscriber; perc.: p50 frame -> latent (the rest is control). "
        "Late: ticks the expert steered. Ev/s: events per second per dashboard; got: the fewest "
        f"events a dashboard got, of the ticks the feed built (yes: >= {RECEIVED_ENOUGH:.0%}). "
        "Img/s, img/fr: images the feed encoded (GET /live/status) per second and per frame. "
        "Feed: subscribed to the live keys. Load: 1-minute load average",
        [
            "condition",
            "loop Hz",
            "p50 ms",
            "p99 ms",
            "perc. ms",
            "late",
            "ev/s",
            "tick/s",
            "got",
            "img/s",
            "img/fr",
            "feed",
            "load",
        ],
        rows,
    )
    processes = sorted({name for w in windows for name in w.cpu_s})
    table(
        "CPU use per process (% of one core) in each window",
        ["condition", *processes],
        [[w.condition, *(cpu_percent(w, name) for name in processes)] for w in windows],
    )
    print(
        f"context: the dashboards decoded {images} images, {image_bytes / max(images, 1) / 1e3:.1f}"
        " kB each; a frame has 3 (camera, semantic map, reconstruction), so images/frame above 3 "
        "would mean the feed encodes per viewer"
    )
    if unpaired := sum(w.unpaired for w in windows):
        print(f"context: {unpaired} steering message(s) arrived without their frame")
