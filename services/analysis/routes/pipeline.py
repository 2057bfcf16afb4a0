from fastapi import APIRouter, HTTPException, status

from services.analysis.api import PipelineConflict, PipelineRemap, PipelineState, errors
from services.analysis.deps import State, require_bus, table_or_404
from services.core.messages import RemapCommand, RemapReply
from services.core.topics import REMAP

router = APIRouter(prefix="/pipeline", tags=["pipeline"])


@router.put(
    "/remapping",
    response_model=PipelineState,
    responses=errors(404, 409, 422, 503, e409=PipelineConflict),
)
def switch_remapping(body: PipelineRemap, state: State) -> PipelineState:
    """Switch the live perception and control to the models trained for a table (409 when
    they are not trained for it, 503 when no pipeline is running)."""
    table_or_404(state, body.name)
    bus = require_bus(state)
    replies = bus.ask(REMAP, RemapCommand(name=body.name), RemapReply.SCHEMA, 10.0)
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
