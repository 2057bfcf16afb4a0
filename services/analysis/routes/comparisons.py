from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse

from services.analysis.api import ComparisonCreate, JobPublic
from services.analysis.jobs import artifacts, dataset_path
from services.core.topics import CHUNK

router = APIRouter(prefix="/comparisons", tags=["comparisons"])


def found(request: Request, job_id: str) -> dict:
    job = request.app.state.store.job(job_id)
    if job is None or job["kind"] != "comparison":
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no comparison with id {job_id!r}")
    return job


@router.post("", response_model=JobPublic, status_code=status.HTTP_202_ACCEPTED)
def start_comparison(body: ComparisonCreate, request: Request) -> JobPublic:
    """Table II for a remapping table: all labels vs remapped, trained and driven alike."""
    state = request.app.state
    table = state.store.table(body.remapping)
    if table is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"no remapping table named {body.remapping!r}"
        )
    job_request = body.model_dump() | {"mapping": table.as_dict()}
    if body.dataset is not None:
        path = dataset_path(state.settings.data_dir, body.dataset)
        if not CHUNK.match(body.dataset) or not path.exists():
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no dataset with id {body.dataset!r}")
        job_request["dataset_path"] = str(path)
    job_id = state.runner.start("comparison", job_request)
    return JobPublic(**state.store.job(job_id))


@router.get("/{job_id}", response_model=JobPublic)
def read_comparison(job_id: str, request: Request) -> JobPublic:
    """`{"rows": [{"model": "all_labels"|"remapped", "train_mse", "val_mse", "test_mse", ...}]}`"""
    return JobPublic(**found(request, job_id))


@router.get("/{job_id}/figure.png", response_class=FileResponse)
def comparison_figure(job_id: str, request: Request) -> FileResponse:
    job = found(request, job_id)
    path = artifacts(request.app.state.settings.data_dir, job_id) / "figure.png"
    if job["status"] != "done" or not path.exists():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"comparison {job_id} has no figure yet")
    return FileResponse(path, media_type="image/png")
