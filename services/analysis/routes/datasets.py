from fastapi import APIRouter, HTTPException, Request, status

from services.analysis.api import DatasetCreate, JobPublic
from services.analysis.routes import job_or_404
from services.simulator.collect import CollectSpec, parse_size

router = APIRouter(prefix="/datasets", tags=["datasets"])


def found(request: Request, dataset_id: str) -> dict:
    return job_or_404(request, dataset_id, ("dataset",), "dataset")


@router.post("", response_model=JobPublic, status_code=status.HTTP_202_ACCEPTED)
def create_dataset(body: DatasetCreate, request: Request) -> JobPublic:
    """Collect episodes from a running simulator over the bus into a stored dataset."""
    state = request.app.state
    if state.bus is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "not connected to the bus")
    try:  # the same checks the simulator will make, answered here as 422
        width, height = parse_size(body.size)
        CollectSpec(
            frames=body.frames,
            seed=body.seed,
            town=body.town,
            weathers=tuple(body.weathers),
            noise=body.noise,
            episode_frames=body.episode_frames,
            width=width,
            height=height,
            **{k: v for k, v in (("paint", body.paint), ("camera", body.camera)) if v is not None},
        )
    except ValueError as err:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(err)) from None
    job_request = body.model_dump() | {"sim": body.sim or state.settings.sim_id}
    job_id = state.runner.start("dataset", job_request)
    return JobPublic(**state.store.job(job_id))


@router.get("", response_model=list[JobPublic])
def list_datasets(request: Request) -> list[JobPublic]:
    return [JobPublic(**job) for job in request.app.state.store.jobs(("dataset",))]


@router.get("/{dataset_id}", response_model=JobPublic)
def read_dataset(dataset_id: str, request: Request) -> JobPublic:
    """The recording job; when done, its result describes the stored dataset."""
    return JobPublic(**found(request, dataset_id))
