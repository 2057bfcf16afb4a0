from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse

from services.analysis.api import ComparisonCreate, JobPublic
from services.analysis.routes import job_figure, job_or_404, stored_dataset

router = APIRouter(prefix="/comparisons", tags=["comparisons"])


def found(request: Request, job_id: str) -> dict:
    return job_or_404(request, job_id, ("comparison",), "comparison")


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
        job_request["dataset_path"] = str(stored_dataset(request, body.dataset))
    job_id = state.runner.start("comparison", job_request)
    return JobPublic(**state.store.job(job_id))


@router.get("/{job_id}", response_model=JobPublic)
def read_comparison(job_id: str, request: Request) -> JobPublic:
    """`{"rows": [{"model": "all_labels"|"remapped", "train_mse", "val_mse", "test_mse", ...}]}`"""
    return JobPublic(**found(request, job_id))


@router.get("/{job_id}/figure.png", response_class=FileResponse)
def comparison_figure(job_id: str, request: Request) -> FileResponse:
    job = found(request, job_id)
    return job_figure(request, job, "comparison")
