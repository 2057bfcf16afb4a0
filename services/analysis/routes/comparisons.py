from fastapi import APIRouter, status
from fastapi.responses import FileResponse

from services.analysis.api import ComparisonJob, JobBase, JobId, errors, job_public, png
from services.analysis.deps import State, job_figure, job_or_404, stored_dataset, table_or_404
from services.studies.requests import ComparisonRequest

router = APIRouter(prefix="/comparisons", tags=["comparisons"])
KINDS = ("comparison",)


@router.post(
    "",
    response_model=ComparisonJob,
    status_code=status.HTTP_202_ACCEPTED,
    responses=errors(404, 422),
)
def start_comparison(body: ComparisonRequest, state: State) -> JobBase:
    """Table II for a remapping table: all labels vs remapped, trained and driven alike."""
    table = table_or_404(state, body.remapping)
    data = stored_dataset(state, body.dataset, "test") if body.dataset is not None else None
    job_id = state.runner.start("comparison", body, data, table)
    return job_public(state.store.job(job_id))


@router.get("", response_model=list[ComparisonJob])
def list_comparisons(state: State) -> list[JobBase]:
    return [job_public(job) for job in state.store.jobs(KINDS)]


@router.get("/{job_id}", response_model=ComparisonJob, responses=errors(404, 422))
def read_comparison(job_id: JobId, state: State) -> JobBase:
    """`{"rows": [{"model": "all_labels"|"remapped", "train_mse", "val_mse", "test_mse", ...}]}`"""
    return job_public(job_or_404(state, job_id, KINDS, "comparison"))


@router.get(
    "/{job_id}/figure.png",
    response_class=FileResponse,
    responses=png("Table II as bars") | errors(404, 422),
)
def comparison_figure(job_id: JobId, state: State) -> FileResponse:
    return job_figure(state, job_or_404(state, job_id, KINDS, "comparison"), "comparison")
