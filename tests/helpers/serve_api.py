"""Test helper process: the analysis app without a bus, served by uvicorn on
SLR_API_HOST:SLR_API_PORT until SIGTERM; its jobs stop on the way out, as in the service."""

import uvicorn

from services.analysis.app import create_app
from services.core.settings import Settings


def main() -> None:
    settings = Settings()
    app = create_app(settings)
    uvicorn.run(app, host=settings.api_host, port=settings.api_port, log_level="warning")
    app.state.analysis.store.close()


if __name__ == "__main__":
    main()
