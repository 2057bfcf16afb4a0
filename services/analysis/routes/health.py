from fastapi import APIRouter

from services.analysis.api import Health
from services.analysis.deps import State

router = APIRouter(prefix="/health", tags=["health"])


@router.get("", response_model=Health)
def health(state: State) -> Health:
    """Service, bus and database status; which slr services are alive on the bus."""
    services: list[dict[str, str]] = []
    bus_status = "not connected"
    if state.bus is not None:
        try:
            services = state.bus.alive(timeout_s=0.5)
            bus_status = "connected"
        except Exception as err:  # the bus may be down; health still answers
            bus_status = f"error: {err}"
    try:
        state.store.tables()
        database = "ok"
    except Exception as err:
        database = f"error: {err}"
    return Health(
        status="ok" if database == "ok" else "degraded",
        bus=bus_status,
        services=services,
        database=database,
    )
