"""The one start-up every service shares: `run_service(name)` reads the settings, sets up logging
and the stop event (SIGINT, SIGTERM), opens the bus on request, and owns the service's liveliness
token and health beacon, all closed when the service leaves the `with`."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterator

from services.core.bus import Bus, connect_waiting
from services.core.settings import Settings
from services.runtime.health import HealthBeacon, HealthReport, start_beacon
from services.runtime.process import configure_logging, shutdown_event
from services.runtime.status import start_status


def announce(
    bus: Bus, service: str, probe: Callable[[], HealthReport] | None = None
) -> HealthBeacon | None:
    """Answer `service`'s status queries, declare its liveliness token (so whoever sees the
    token can ask for the status) and, when SLR_HEALTH_FILE asks for one, start its health
    beacon; all close with the bus (the beacon first, while the token still stands)."""
    start_status(bus, service)
    bus.declare_alive(service)
    beacon = start_beacon(bus, service, probe)
    if beacon is not None:
        bus.own(beacon)
    return beacon


class Service:
    """A running service: its name, settings, logger, stop event and (once connected) its bus."""

    def __init__(
        self,
        name: str,
        settings: Settings,
        log: logging.Logger,
        stop: threading.Event,
        mode: str | None = None,
    ):
        self.name, self.settings, self.log, self.stop = name, settings, log, stop
        self.mode = mode  # the session's mode; the settings' when None
        self.beacon: HealthBeacon | None = None
        self._bus: Bus | None = None

    def connect(self) -> Bus:
        """Open the service's session, logging what it waits for until the router answers; a
        stop signal while it waits ends the service. A separate step from `run_service`, so
        that work which can fail (loading models) fails before a client waits for its router."""
        if self._bus is not None:
            raise RuntimeError(f"{self.name} is already connected")
        bus = connect_waiting(self.settings, self.name, self.mode, self.log.info, self.stop)
        if bus is None:
            self.log.info("%s stopped before the router answered", self.name)
            raise SystemExit(0)
        self._bus = bus
        return bus

    @property
    def bus(self) -> Bus:
        if self._bus is None:
            raise RuntimeError(f"{self.name} is not connected yet: call connect() first")
        return self._bus

    def ready(self, probe: Callable[[], HealthReport] | None = None) -> None:
        """Go on the bus as up: the liveliness token (declared after the subscriptions, so whoever
        waits for the token finds them in place) and the health beacon, with `probe` if given."""
        self.beacon = announce(self.bus, self.name, probe)

    def close(self) -> None:
        if self._bus is not None:
            self._bus.close()


@contextlib.contextmanager
def run_service(name: str, mode: str | None = None) -> Iterator[Service]:
    """The service `name` with settings from the environment; its bus closes on leaving."""
    settings = Settings()
    service = Service(name, settings, configure_logging(settings, name), shutdown_event(), mode)
    try:
        yield service
    finally:
        service.close()
