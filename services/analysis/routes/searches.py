from fastapi import APIRouter, status
from fastapi.responses import FileResponse

from services.analysis.api import JobBase, JobId, SearchJob, errors, job_public, png
from services.analysis.deps import State, cancel_job, job_figure, job_or_404, stored_dataset
from services.studies.requests import SearchRequest

router = APIRouter(prefix="/searches", tags=["searches"])
KINDS = ("search",)


@router.post(
    "",
    response_model=SearchJob,
    status_code=status.HTTP_202_ACCEPTED,
    responses=errors(404, 422),
)
def start_search(body: SearchRequest, state: State) -> JobBase:
    """Search for the smallest label set that still drives; it answers at once with the job,
    whose first message says what it will train."""
    data = stored_dataset(state, body.dataset, "test") if body.dataset is not None else None
    job_id = state.runner.start("search", body, data)
    return job_public(state.store.job(job_id))


@router.get("", response_model=list[SearchJob])
def list_searches(state: State) -> list[JobBase]:
    return [job_public(job) for job in state.store.jobs(KINDS)]


@router.get("/{job_id}", response_model=SearchJob, responses=errors(404, 422))
def read_search(job_id: JobId, state: State) -> JobBase:
    """Status, progress and, when done, every step's table (`steps[i].mapping`, ready for
    `PUT /remappings/{name}` as `{"mapping": ...}`), its MSEs with intervals, the chosen step,
    the paper's table and the closed loop."""
    return job_public(job_or_404(state, job_id, KINDS, "search"))


@router.post("/{job_id}/cancel", response_model=SearchJob, responses=errors(404, 409, 422))
def cancel_search(job_id: JobId, state: State) -> JobBase:
    return job_public(cancel_job(state, job_id, KINDS, "search"))


@router.get(
    "/{job_id}/figure.png",
    response_class=FileResponse,
    responses=png("class count against test MSE") | errors(404, 422),
)
def search_figure(job_id: JobId, state: State) -> FileResponse:
    """The greedy path's class count against test MSE, the paper's table and the chosen one."""
    return job_figure(state, job_or_404(state, job_id, KINDS, "search"), "search")
