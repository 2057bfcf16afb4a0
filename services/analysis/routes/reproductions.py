from fastapi import APIRouter, status

from services.analysis.api import JobBase, JobId, ReproductionJob, errors, job_public
from services.analysis.deps import State, cancel_job, job_or_404
from services.studies.requests import ReproductionRequest

router = APIRouter(prefix="/reproductions", tags=["reproductions"])
KINDS = ("reproduction",)


@router.post(
    "", response_model=ReproductionJob, status_code=status.HTTP_202_ACCEPTED, responses=errors(422)
)
def start_reproduction(body: ReproductionRequest, state: State) -> JobBase:
    """`slr reproduce` as a job: the paper's part, the part beyond it, or both, on the preset's
    simulated data. It answers at once; once the data is there, the job's `plan` says what it
    trains (models, how many are cached, about how long) before any of it trains."""
    return job_public(state.store.job(state.runner.start("reproduction", body)))


@router.get("", response_model=list[ReproductionJob])
def list_reproductions(state: State) -> list[JobBase]:
    return [job_public(job) for job in state.store.jobs(KINDS)]


@router.get("/{job_id}", response_model=ReproductionJob, responses=errors(404, 422))
def read_reproduction(job_id: JobId, state: State) -> JobBase:
    """Status, progress, the plan and, when done, results.json's content (the report and
    figures are in the job's artifacts folder)."""
    return job_public(job_or_404(state, job_id, KINDS, "reproduction"))


@router.post("/{job_id}/cancel", response_model=ReproductionJob, responses=errors(404, 409, 422))
def cancel_reproduction(job_id: JobId, state: State) -> JobBase:
    return job_public(cancel_job(state, job_id, KINDS, "reproduction"))
