"""The FastAPI application: routes split by resource over one `AnalysisState` (settings,
store, jobs, bus), which routes receive through `services.analysis.deps`."""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import TYPE_CHECKING

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from services.analysis.deps import AnalysisState
from services.analysis.jobs import JobRunner
from services.analysis.live import LiveFeed
from services.analysis.routes import (
    comparisons,
    dashboard,
    datasets,
    docs,
    health,
    labels,
    live,
    models,
    pipeline,
    remappings,
    reproductions,
    searches,
    studies,
)
from services.analysis.routes.docs import DOCS_ASSETS
from services.analysis.security import harden
from services.analysis.store import Store
from services.core.settings import Settings

if TYPE_CHECKING:
    from services.core.bus import Bus


def create_app(settings: Settings, bus: Bus | None = None, waits_for_bus: bool = False) -> FastAPI:
    """The app over `bus`; with `waits_for_bus`, a bus that `AnalysisState.connected` hands
    over later (the service serves before its router answers)."""
    store = Store(settings.data_dir / "analysis.sqlite")
    store.interrupt_unfinished()  # what was running when the service last stopped

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        await app.state.analysis.live.close()
        app.state.analysis.runner.shutdown()

    # /docs and /redoc (routes/docs.py) from Swagger UI's and ReDoc's files in a package, not a
    # CDN: they work on a lab machine or in a container without internet
    app = FastAPIOffline(
        title="slr analysis",
        description="Label studies, remapping tables and comparisons for slr's pipeline.",
        version="0.1.0",
        lifespan=lifespan,
        static_url=DOCS_ASSETS,
        redoc_url=None,
    )
    runner = JobRunner(
        store, settings.data_dir, None, settings.api_max_running_jobs, settings.cluster
    )
    app.state.analysis = state = AnalysisState(settings, store, runner)
    state.live = LiveFeed(
        settings.dashboard_hz,
        settings.sim_id,
        bus=lambda: state.bus,
        bus_status=lambda: state.bus_status,
        table_of=store.table,
    )
    if bus is not None:
        state.connected(bus)
    elif waits_for_bus:
        state.bus_wait = ", ".join(settings.zenoh_connect)
    for module in (
        health,
        labels,
        live,
        remappings,
        pipeline,
        datasets,
        studies,
        comparisons,
        searches,
        reproductions,
        models,
        dashboard,
        docs,
    ):
        app.include_router(module.router)
    dashboard.mount_assets(app)
    harden(app, settings)
    return app
