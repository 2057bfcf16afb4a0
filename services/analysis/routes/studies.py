from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse

from services.analysis.api import JobPublic, StudyCreate
from services.analysis.routes import job_figure, job_or_404, stored_dataset
from services.core.labels import CARLA_LABELS

router = APIRouter(prefix="/studies", tags=["studies"])
KINDS = ("label_removal", "gradcam")


def found(request: Request, job_id: str) -> dict:
    return job_or_404(request, job_id, KINDS, "study")


@router.post("", response_model=JobPublic, status_code=status.HTTP_202_ACCEPTED)
def start_study(body: StudyCreate, request: Request) -> JobPublic:
    """Start a study; it answers at once with the job, whose progress GET shows."""
    state = request.app.state
    job_request = body.model_dump()
    if body.camouflage:
        for name, target in body.camouflage.items():
            for label in (name, target):
                if label not in CARLA_LABELS:
                    raise HTTPException(
                        status.HTTP_422_UNPROCESSABLE_CONTENT,
                        {"message": f"unknown label {label!r}", "label": label},
                    )
    if body.dataset is not None:
        job_request["dataset_path"] = str(stored_dataset(request, body.dataset))
    job_id = state.runner.start(body.kind, job_request)
    return JobPublic(**state.store.job(job_id))


@router.get("", response_model=list[JobPublic])
def list_studies(request: Request) -> list[JobPublic]:
    return [JobPublic(**job) for job in request.app.state.store.jobs(KINDS)]


@router.get("/{job_id}", response_model=JobPublic)
def read_study(job_id: str, request: Request) -> JobPublic:
    """Status, progress and, when done, the result (labels ranked)."""
    return JobPublic(**found(request, job_id))


@router.post("/{job_id}/cancel", response_model=JobPublic)
def cancel_study(job_id: str, request: Request) -> JobPublic:
    found(request, job_id)
    if not request.app.state.runner.cancel(job_id):
        raise HTTPException(status.HTTP_409_CONFLICT, "the study is not queued or running")
    return JobPublic(**found(request, job_id))


@router.get("/{job_id}/figure.png", response_class=FileResponse)
def study_figure(job_id: str, request: Request) -> FileResponse:
    """Fig. 4 (label removal) or Fig. 3 (Grad-CAM overlays) as PNG, once the study is done."""
    job = found(request, job_id)
    return job_figure(request, job, "study")
