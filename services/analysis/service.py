"""Analysis service shell: uvicorn on SLR_API_HOST:SLR_API_PORT at once, the bus when its router
answers. Until then `/health` says what it waits for and the routes that need the bus answer 503;
everything else (labels, remappings, studies, comparisons, results) works without it."""

from __future__ import annotations

import threading
from types import FrameType

import uvicorn

from services.analysis.app import create_app
from services.analysis.deps import AnalysisState
from services.analysis.live import LiveFeed
from services.analysis.security import check_bind
from services.runtime.service import Service, run_service
from services.stack.health import api_answers

SERVICE = "analysis"
# what still runs this long after a stop is cancelled, rather than waited for
GRACEFUL_SHUTDOWN_S = 1


class AnalysisServer(uvicorn.Server):
    """uvicorn, ending the dashboards' live streams when a stop signal comes: an open stream
    never ends on its own, and uvicorn's shutdown waits for every response to end."""

    def __init__(self, config: uvicorn.Config, feed: LiveFeed):
        super().__init__(config)
        self.feed = feed

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        self.feed.end_streams()
        super().handle_exit(sig, frame)


def join_bus(service: Service, state: AnalysisState) -> None:
    """Connect (logging what it waits for), then go on the bus as up and hand the session to
    the routes and to the jobs started from then on."""
    bus = service.connect()
    service.ready(probe=lambda: api_answers(service.settings, 2.0))
    state.connected(bus)


def main() -> None:
    with run_service(SERVICE) as service:
        settings = service.settings
        check_bind(settings)  # before anything listens: the API would be open to the network
        app = create_app(settings, waits_for_bus=True)
        threading.Thread(
            target=join_bus, args=(service, app.state.analysis), name="join-bus", daemon=True
        ).start()
        service.log.info(
            "analysis on http://%s:%d (OpenAPI at /docs)", settings.api_host, settings.api_port
        )
        # uvicorn handles SIGINT/SIGTERM while it serves, then raises the signal again, which
        # only sets the service's stop event: the store and the bus still close
        config = uvicorn.Config(
            app,
            host=settings.api_host,
            port=settings.api_port,
            log_level="warning",
            timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        )
        AnalysisServer(config, app.state.analysis.live).run()
        app.state.analysis.store.close()
