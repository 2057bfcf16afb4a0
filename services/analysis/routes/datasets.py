from fastapi import APIRouter, status

from services.analysis.api import DatasetCreate, DatasetJob, JobBase, JobId, errors, job_public
from services.analysis.deps import State, job_or_404, require_bus

router = APIRouter(prefix="/datasets", tags=["datasets"])
KINDS = ("dataset",)


@router.post(
    "",
    response_model=DatasetJob,
    status_code=status.HTTP_202_ACCEPTED,
    responses=errors(422, 503),
)
def create_dataset(body: DatasetCreate, state: State) -> JobBase:
    """Collect episodes from a running simulator over the bus into a stored dataset (the body
    is checked as the simulator will check it: 422 names what is wrong)."""
    require_bus(state)
    job_id = state.runner.start(
        "dataset", body.model_copy(update={"sim": body.sim or state.settings.sim_id})
    )
    return job_public(state.store.job(job_id))


@router.get("", response_model=list[DatasetJob])
def list_datasets(state: State) -> list[JobBase]:
    return [job_public(job) for job in state.store.jobs(KINDS)]


@router.get("/{dataset_id}", response_model=DatasetJob, responses=errors(404, 422))
def read_dataset(dataset_id: JobId, state: State) -> JobBase:
    """The recording job; when done, its result describes the stored dataset."""
    return job_public(job_or_404(state, dataset_id, KINDS, "dataset"))
