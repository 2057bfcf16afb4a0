"""Analysis service shell: settings, the bus session, uvicorn on SLR_API_HOST:SLR_API_PORT."""

from __future__ import annotations

import uvicorn

from services.analysis.app import create_app
from services.core.bus import Bus
from services.core.runtime import configure_logging
from services.core.settings import Settings

SERVICE = "analysis"


def main() -> None:
    settings = Settings()
    log = configure_logging(settings, SERVICE)
    with Bus.connect(settings, SERVICE) as bus:
        bus.declare_alive()
        app = create_app(settings, bus)
        log.info(
            "analysis on http://%s:%d (OpenAPI at /docs)", settings.api_host, settings.api_port
        )
        uvicorn.run(app, host=settings.api_host, port=settings.api_port, log_level="warning")
        app.state.analysis.store.close()
