from typing import get_args

from fastapi import APIRouter, status
from fastapi.responses import FileResponse

from services.analysis.api import JobBase, JobId, StudyJob, errors, job_public, png
from services.analysis.deps import State, cancel_job, job_figure, job_or_404, stored_dataset
from services.studies.requests import StudyKind, StudyRequest

router = APIRouter(prefix="/studies", tags=["studies"])
KINDS = get_args(StudyKind)


@router.post(
    "",
    response_model=StudyJob,
    status_code=status.HTTP_202_ACCEPTED,
    responses=errors(404, 422),
)
def start_study(body: StudyRequest, state: State) -> JobBase:
    """Start a study; it answers at once with the job, whose progress GET shows."""
    data = stored_dataset(state, body.dataset, body.split) if body.dataset is not None else None
    job_id = state.runner.start(body.kind, body, data)
    return job_public(state.store.job(job_id))


@router.get("", response_model=list[StudyJob])
def list_studies(state: State) -> list[JobBase]:
    return [job_public(job) for job in state.store.jobs(KINDS)]


@router.get("/{job_id}", response_model=StudyJob, responses=errors(404, 422))
def read_study(job_id: JobId, state: State) -> JobBase:
    """Status, progress and, when done, the result (labels ranked)."""
    return job_public(job_or_404(state, job_id, KINDS, "study"))


@router.post("/{job_id}/cancel", response_model=StudyJob, responses=errors(404, 409, 422))
def cancel_study(job_id: JobId, state: State) -> JobBase:
    return job_public(cancel_job(state, job_id, KINDS, "study"))


@router.get(
    "/{job_id}/figure.png",
    response_class=FileResponse,
    responses=png("Fig. 4 or Fig. 3") | errors(404, 422),
)
def study_figure(job_id: JobId, state: State) -> FileResponse:
    """Fig. 4 (label removal) or Fig. 3 (Grad-CAM overlays) as PNG, once the study is done."""
    return job_figure(state, job_or_404(state, job_id, KINDS, "study"), "study")
