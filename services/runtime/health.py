"""The inside half of health: a beacon in each service that keeps SLR_HEALTH_FILE fresh while
the service holds a router session and its own liveliness token is on the bus, so a container's
healthcheck is a file age, not a new Python process per check."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from services.core.bus import Bus


@dataclass(frozen=True)
class HealthReport:
    healthy: bool
    reason: str


class HealthBeacon:
    """Touches `path` every `period_s` while this process's own token is visible on the bus."""

    def __init__(
        self,
        bus: Bus,
        service: str,
        path: Path,
        period_s: float = 2.0,
        probe: Callable[[], HealthReport] | None = None,
    ):
        self.bus, self.service, self.path = bus, service, path
        self.period_s, self.probe = period_s, probe
        self.last: HealthReport = HealthReport(False, "not checked yet")
        self._stop = threading.Event()
        self.path.unlink(missing_ok=True)  # a file left by a previous run says nothing of this one
        self._thread = threading.Thread(target=self._run, name=f"health-{service}", daemon=True)
        self._thread.start()

    def beat(self) -> HealthReport:
        instance = self.bus.settings.instance
        try:
            # a client cut off from its router still answers its own liveliness query: so a
            # client is healthy only while it holds a session with a router
            if self.bus.mode == "client" and not list(self.bus.session.info.routers_zid()):
                return HealthReport(False, "no router connected")
            tokens = self.bus.alive(
                timeout_s=min(1.0, self.period_s), service=self.service, instance=instance
            )
        except Exception as err:  # a closing session: report, never crash the service
            return HealthReport(False, f"bus error: {err}")
        if not tokens:
            return HealthReport(False, f"own token {self.service}/{instance} not on the bus")
        return self.probe() if self.probe is not None else HealthReport(True, "token on the bus")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.last = self.beat()
            if self.last.healthy:
                self.path.touch()
            self._stop.wait(self.period_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.period_s + 2.0)
        self.path.unlink(missing_ok=True)


def start_beacon(
    bus: Bus, service: str, probe: Callable[[], HealthReport] | None = None
) -> HealthBeacon | None:
    """The beacon for `service` when SLR_HEALTH_FILE asks for one; `probe` checks what the
    token cannot show (analysis: that its HTTP API answers)."""
    path = bus.settings.health_file
    if path is None:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    return HealthBeacon(bus, service, path, probe=probe)
