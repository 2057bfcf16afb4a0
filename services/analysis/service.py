"""Analysis service shell: uvicorn on SLR_API_HOST:SLR_API_PORT at once, the bus when its router
answers. Until then `/health` says what it waits for and the routes that need the bus answer 503;
everything else (labels, remappings, studies, comparisons, results) works without it."""

from __future__ import annotations

import threading

import uvicorn

from services.analysis.app import create_app
from services.analysis.deps import AnalysisState
from services.analysis.security import check_bind
from services.runtime.service import Service, run_service

SERVICE = "analysis"


def join_bus(service: Service, state: AnalysisState) -> None:
    """Connect (logging what it waits for), then go on the bus as up and hand the session to
    the routes and to the jobs started from then on."""
    bus = service.connect()
    service.ready()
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
        uvicorn.run(app, host=settings.api_host, port=settings.api_port, log_level="warning")
        app.state.analysis.store.close()
