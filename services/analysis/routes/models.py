"""The model cache (`SLR_DATA_DIR/cache/models`): every model a study, comparison or
reproduction trained, under the id that hashes what determined its weights."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import APIRouter, HTTPException, status

from services.analysis.api import ModelId, ModelPublic, errors
from services.analysis.deps import AnalysisState, State

if TYPE_CHECKING:
    from services.models.cache import ModelCache

router = APIRouter(prefix="/models", tags=["models"])


def model_cache(state: AnalysisState) -> ModelCache:
    # imported here: reading checkpoints brings in torch, which the service's start does without
    from services.models.cache import ModelCache

    return ModelCache.default(state.settings.data_dir)


@router.get("", response_model=list[ModelPublic])
def list_models(state: State) -> list[ModelPublic]:
    """Every cached model, newest first (files that are not readable checkpoints are left out)."""
    return [ModelPublic(**entry.public()) for entry in model_cache(state).entries()]


@router.get("/{model_id}", response_model=ModelPublic, responses=errors(404, 422))
def read_model(model_id: ModelId, state: State) -> ModelPublic:
    """One cached model: its kind, label set, training data, seed and metrics."""
    from services.models.checkpoint import CheckpointError

    try:
        entry = model_cache(state).entry(model_id)
    except CheckpointError as err:  # an unknown or malformed id, or an unreadable file
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(err)) from None
    return ModelPublic(**entry.public())
