from fastapi import APIRouter

from services.analysis.api import LabelPublic
from services.core.labels import CARLA_LABELS

router = APIRouter(prefix="/labels", tags=["labels"])


@router.get("", response_model=list[LabelPublic])
def list_labels() -> list[LabelPublic]:
    """The 13 CARLA 0.8 labels with ids and colours."""
    return [LabelPublic(id=x.id, name=x.name, color=list(x.color)) for x in CARLA_LABELS]
