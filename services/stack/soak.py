"""`slr soak`: run the closed-loop stack (router, simulator, perception, control, analysis) on
free loopback ports for a while and watch it for leaks.

Each interval (a minute by default) it samples every process's RSS, open file descriptors and
threads (psutil, from outside), each service's queue depths (its `slr.ServiceStatus/1`), and
the loop's rate (DriveState samples per second over the interval). The verdict takes the first
sample as the baseline, since start-up work (imports, the first frames through the models)
settles in the first minute: RSS may grow less than `RSS_GROWTH` after it; descriptors and
threads may not grow at all, queues no more than a live ring holds; and the loop keeps, on
average over the later intervals, `RATE_KEPT` of its first rate.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import psutil

from services.core.bus import Bus
from services.core.messages import ServiceStatus
from services.core.settings import Settings
from services.core.topics import STATE, STATUS, Delivery
from services.stack.launcher import StartupError, Supervisor, free_port
from services.stack.processes import PROCESSES

RSS_GROWTH = 0.05  # of the RSS at the first sample
RATE_KEPT = 0.8  # of the loop's rate over the first interval
FIRST_STATE_TIMEOUT_S = 120.0
STATUS_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class ProcessFigures:
    process: str
    pid: int
    rss_bytes: int
    open_fds: int
    threads: int
    queued: int | None  # samples waiting in the service's subscriptions; None: no status came
    dropped: int | None  # overwritten in its live rings so far


@dataclass(frozen=True)
class SoakSample:
    elapsed_s: float  # since the loop's first state
    rate_hz: float  # DriveState samples per second since the sample before
    processes: tuple[ProcessFigures, ...]


@dataclass(frozen=True)
class Check:
    process: str
    figure: str  # rss_bytes | open_fds | threads | queued | rate_hz
    first: float
    last: float
    limit: float  # the most `last` may be (the least, for the rate)
    ok: bool

    def describe(self) -> str:
        if self.figure == "rss_bytes":
            name, shown = (
                "RSS MiB",
                [f"{v / 2**20:.1f}" for v in (self.first, self.last, self.limit)],
            )
        elif self.figure == "rate_hz":
            name, shown = "rate Hz", [f"{v:.2f}" for v in (self.first, self.last, self.limit)]
        else:
            name, shown = self.figure, [f"{v:g}" for v in (self.first, self.last, self.limit)]
        bound = "at least" if self.figure == "rate_hz" else "at most"
        first, last, limit = shown
        verdict = "ok" if self.ok else "FAILED"
        return f"{self.process} {name}: {first} -> {last} ({bound} {limit}) {verdict}"


@dataclass
class SoakResult:
    minutes: float
    interval_s: float
    samples: list[SoakSample] = field(default_factory=list)
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)

    def to_json(self) -> dict:
        return {
            "minutes": self.minutes,
            "interval_s": self.interval_s,
            "ok": self.ok,
            "samples": [asdict(s) for s in self.samples],
            "checks": [asdict(c) for c in self.checks],
        }


def figures_of(process: str, pid: int, status: ServiceStatus | None) -> ProcessFigures:
    """One process's figures now: psutil for the process, its status for the queues."""
    handle = psutil.Process(pid)
    with handle.oneshot():
        rss, fds, threads = handle.memory_info().rss, handle.num_fds(), handle.num_threads()
    return ProcessFigures(
        process=process,
        pid=pid,
        rss_bytes=rss,
        open_fds=fds,
        threads=threads,
        queued=None if status is None else status.queued,
        dropped=None if status is None else status.dropped,
    )


def verdict(samples: list[SoakSample], queue_allowance: int) -> list[Check]:
    """The checks of a soak: the first sample against the last (the rate: against the mean of
    the later ones)."""
    if len(samples) < 2:
        raise ValueError("a verdict needs at least two samples: the first is the baseline")
    first, last = samples[0], samples[-1]
    checks = []
    for before in first.processes:
        after = next((p for p in last.processes if p.process == before.process), None)
        if after is None:
            raise ValueError(f"{before.process} is missing from the last sample")
        limits = {
            "rss_bytes": before.rss_bytes * (1 + RSS_GROWTH),
            "open_fds": before.open_fds,
            "threads": before.threads,
        }
        if before.queued is not None and after.queued is not None:
            limits["queued"] = max(before.queued, queue_allowance)
        for figure, limit in limits.items():
            value = getattr(after, figure)
            ok = value < limit if figure == "rss_bytes" else value <= limit  # RSS: less than 5%
            checks.append(Check(before.process, figure, getattr(before, figure), value, limit, ok))
    # the mean over the later intervals: a job elsewhere on the machine may slow one of them
    floor = first.rate_hz * RATE_KEPT
    later = sum(s.rate_hz for s in samples[1:]) / (len(samples) - 1)
    checks.append(Check("loop", "rate_hz", first.rate_hz, later, floor, later >= floor))
    return checks


class RateMeter:
    """Arrival times of one simulator's DriveState samples, taken by a thread that always waits
    for the next one."""

    def __init__(self, bus: Bus, sim: str):
        self.subscription = bus.subscribe(STATE, delivery=Delivery.RELIABLE, sim=sim)
        self.arrivals: list[float] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._run, name="soak-rate", daemon=True).start()

    def _run(self) -> None:
        while not self.subscription.closed:
            if self.subscription.recv(timeout=0.2) is not None:
                with self._lock:
                    self.arrivals.append(time.monotonic())

    def first(self) -> float | None:
        with self._lock:
            return self.arrivals[0] if self.arrivals else None

    def rate(self, start: float, end: float) -> float:
        """Samples per second in [start, end); older arrivals are forgotten."""
        with self._lock:
            self.arrivals = [t for t in self.arrivals if t >= start]
            count = sum(t < end for t in self.arrivals)
        return count / (end - start)


def soak(
    settings: Settings,
    minutes: float,
    interval_s: float,
    on_sample: Callable[[SoakSample], None],
    stop: threading.Event,
) -> SoakResult:
    """Run the stack for `minutes` after its loop starts, sampling every `interval_s`; a stop
    asked for ends it early, without a verdict."""
    if minutes <= 0 or interval_s <= 0:
        raise ValueError("minutes and interval must be positive")
    count = max(2, math.ceil(round(minutes * 60 / interval_s, 6)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    local = settings.model_copy(update={"zenoh_connect": [endpoint], "zenoh_listen": [endpoint]})
    supervisor = Supervisor(local, list(PROCESSES), lambda line: None, stop)
    supervisor.extra_env = {
        "SLR_API_PORT": str(free_port()),
        "SLR_SIM_CLOSED_LOOP": "true",
        "SLR_DATA_DIR": str(settings.data_dir),
    }
    result = SoakResult(minutes, interval_s)
    try:
        supervisor.start()
        with Bus.connect(local, "soak") as bus:
            meter = RateMeter(bus, local.sim_id)
            first_state = lambda: meter.first() is not None  # noqa: E731
            if not watch(supervisor, stop, first_state, FIRST_STATE_TIMEOUT_S, "the first state"):
                return result
            started = previous = meter.first()
            for index in range(1, count + 1):
                due = started + index * interval_s
                if not watch(supervisor, stop, lambda due=due: time.monotonic() >= due):
                    return result
                now = time.monotonic()
                answers = bus.ask(STATUS, None, ServiceStatus.SCHEMA, STATUS_TIMEOUT_S)
                statuses = {status.service: status for status in answers}
                figures = tuple(
                    figures_of(c.spec.name, c.pid, statuses.get(c.spec.name))
                    for c in supervisor.children
                )
                sample = SoakSample(round(now - started, 3), meter.rate(previous, now), figures)
                previous = now
                result.samples.append(sample)
                on_sample(sample)
    finally:
        supervisor.shutdown()
    result.checks = verdict(result.samples, local.live_depth)
    return result


def watch(
    supervisor: Supervisor,
    stop: threading.Event,
    until: Callable[[], bool],
    timeout_s: float | None = None,
    what: str = "",
) -> bool:
    """Wait until `until()` holds; False when a stop is asked for. A child that dies, or the
    timeout passing, raises StartupError."""
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while not until():
        if stop.wait(0.2):
            return False
        dead = supervisor.dead_child()
        if dead is not None:
            dead.process.wait()
            time.sleep(0.2)  # the pump reads its last lines
            raise StartupError(f"{dead.spec.name} died during the soak: {dead.why()}")
        if deadline is not None and time.monotonic() > deadline:
            raise StartupError(f"timed out after {timeout_s:.0f} s waiting for {what}")
    return True
