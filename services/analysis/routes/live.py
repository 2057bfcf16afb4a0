"""The dashboard's live stream (the feed: `live.py` in this package; docs/dashboard.md)."""

from fastapi import APIRouter, Response
from fastapi.sse import EventSourceResponse

from services.analysis.api import LiveStatus
from services.analysis.deps import State

router = APIRouter(prefix="/live", tags=["live"])


@router.get(
    "",
    # the route returns the response itself, typed as a plain Response: declared as an
    # EventSourceResponse, FastAPI would encode each event per viewer (the feed encodes it once)
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "`live` events, at most SLR_DASHBOARD_HZ a second (docs/dashboard.md)",
        }
    },
)
async def live(state: State) -> Response:
    """The newest camera frame, semantic map, reconstruction, steering and drive state of the
    watched simulator, the services alive and the job events, as server-sent events."""
    return EventSourceResponse(
        state.live.stream(), headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    )


@router.get("/status", response_model=LiveStatus)
def live_status(state: State) -> LiveStatus:
    """Whether the feed watches the bus, its ticks, the images it encoded and, per viewer,
    the ticks sent and skipped."""
    return LiveStatus(**state.live.status())
