"""The FastAPI application: routes split by resource, state (store, bus) on app.state."""

from __future__ import annotations

from fastapi import FastAPI

from services.analysis.routes import health, labels, pipeline, remappings
from services.analysis.store import Store
from services.core.settings import Settings


def create_app(settings: Settings, bus=None) -> FastAPI:
    app = FastAPI(
        title="slr analysis",
        description="Label studies, remapping tables and comparisons for slr's pipeline.",
        version="0.1.0",
    )
    app.state.settings = settings
    app.state.store = Store(settings.data_dir / "analysis.sqlite")
    app.state.bus = bus
    for module in (health, labels, remappings, pipeline):
        app.include_router(module.router)
    return app
