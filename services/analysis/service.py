"""Analysis service shell: settings, the bus session, uvicorn on SLR_API_HOST:SLR_API_PORT."""

from __future__ import annotations

import uvicorn

from services.analysis.app import create_app
from services.analysis.security import check_bind
from services.core.settings import Settings
from services.runtime.service import run_service

SERVICE = "analysis"


def main() -> None:
    check_bind(Settings())  # before anything starts: the API would be open to the network
    with run_service(SERVICE) as service:
        settings = service.settings
        bus = service.connect()
        service.ready()
        app = create_app(settings, bus)
        service.log.info(
            "analysis on http://%s:%d (OpenAPI at /docs)", settings.api_host, settings.api_port
        )
        # uvicorn handles SIGINT/SIGTERM while it serves, then raises the signal again, which
        # only sets the service's stop event: the store and the bus still close
        uvicorn.run(app, host=settings.api_host, port=settings.api_port, log_level="warning")
        app.state.analysis.store.close()
