from fastapi import APIRouter, HTTPException, Request, status

from services.analysis.api import PipelineRemap, PipelineState
from services.core.schemas import RemapCommand, RemapReply
from services.core.topics import REMAP

router = APIRouter(prefix="/pipeline", tags=["pipeline"])


@router.put("/remapping", response_model=PipelineState)
def switch_remapping(body: PipelineRemap, request: Request) -> PipelineState:
    """Switch the live perception and control to the models trained for a table (409 when
    they are not trained for it, 503 when no pipeline is running)."""
    state = request.app.state
    if state.store.table(body.name) is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no remapping table named {body.name!r}")
    if state.bus is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "not connected to the bus")
    replies = state.bus.ask(REMAP, RemapCommand(name=body.name), RemapReply.SCHEMA, 10.0)
    if not replies:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            "no perception or control service answered on the bus",
        )
    refused = [r for r in replies if not r.ok]
    if refused:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            {"message": refused[0].message, "services": [r.model_dump() for r in replies]},
        )
    return PipelineState(remapping=body.name, services=[r.model_dump() for r in replies])
