from fastapi import APIRouter, Response, status

from services.analysis.api import Health
from services.analysis.deps import State

router = APIRouter(prefix="/health", tags=["health"])


@router.get(
    "",
    response_model=Health,
    responses={503: {"model": Health, "description": "waiting for the bus"}},
)
def health(state: State, response: Response) -> Health:
    """Service, bus and database status; which slr services are alive on the bus. 503 while
    the service waits for its router (`bus` names the endpoints)."""
    services: list[dict[str, str]] = []
    bus_status = state.bus_status
    if state.bus is not None:
        try:
            services = state.bus.alive(timeout_s=0.5)
        except Exception as err:  # the bus may be down; health still answers
            bus_status = f"error: {err}"
    try:
        state.store.tables()
        database = "ok"
    except Exception as err:
        database = f"error: {err}"
    overall = "ok" if database == "ok" else "degraded"
    if state.bus_wait is not None:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
        overall = "starting" if database == "ok" else overall
    return Health(
        status=overall,
        bus=bus_status,
        services=services,
        database=database,
    )
