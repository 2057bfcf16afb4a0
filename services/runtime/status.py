"""Every service answers `slr/status/{service}/{instance}` with an `slr.ServiceStatus/1`: its
malformed samples and requests per kind, each subscription's queue, drops and counts, and its
process's memory, descriptors and threads (what `slr health --verbose` and `slr soak` read).

A thread of the service polls the queryable, so no zenoh callback waits on the service and the
service's own loop is never held up by a query. A query needs no payload; one it carries is
ignored, as the answer depends on nothing the sender says.
"""

from __future__ import annotations

import logging
import os
import threading
import time

import psutil

from services.core.bus import Bus
from services.core.messages import ServiceStatus
from services.core.topics import STATUS

log = logging.getLogger(__name__)
POLL_S = 0.1  # a status query waits at most this long for its answer to start


def service_status(
    bus: Bus, service: str, started: float, process: psutil.Process
) -> ServiceStatus:
    """The status of `service` as its bus counts it now."""
    with process.oneshot():
        rss, fds, threads = process.memory_info().rss, process.num_fds(), process.num_threads()
    return ServiceStatus(
        service=service,
        instance=bus.settings.instance,
        pid=process.pid,
        uptime_s=round(time.monotonic() - started, 3),
        rss_bytes=rss,
        open_fds=fds,
        threads=threads,
        declared=bus.declared,
        malformed=bus.malformed.snapshot(),
        malformed_requests=bus.malformed_requests.snapshot(),
        subscriptions=[s.status() for s in bus.subscriptions],
    )


class StatusResponder:
    """Answers status queries for `service` from a thread of its own until closed."""

    def __init__(self, bus: Bus, service: str, poll_s: float = POLL_S):
        self.bus, self.service, self.poll_s = bus, service, poll_s
        self.started = time.monotonic()
        self.process = psutil.Process(os.getpid())
        self.queryable, self.key = bus.queryable(
            STATUS, service=service, instance=bus.settings.instance
        )
        self.answered = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"status-{service}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            query = self.queryable.try_recv()
            if query is None:
                self._stop.wait(self.poll_s)
                continue
            try:
                Bus.reply(query, self.key, self.status())
                self.answered += 1
            except Exception:  # a closing session: the service stops anyway, never crash it
                if not self._stop.is_set():
                    log.exception("%s: could not answer a status query", self.service)

    def status(self) -> ServiceStatus:
        return service_status(self.bus, self.service, self.started, self.process)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.poll_s + 2.0)


def start_status(bus: Bus, service: str) -> StatusResponder:
    """The service's status queryable; it closes with the bus."""
    responder = StatusResponder(bus, service)
    bus.own(responder)
    return responder
