"""REST routes, one module per resource, and the lookups they share."""

from __future__ import annotations

from pathlib import Path

from fastapi import HTTPException, Request, status
from fastapi.responses import FileResponse

from services.analysis.jobs import artifacts, dataset_path
from services.core.topics import CHUNK


def job_or_404(request: Request, job_id: str, kinds: tuple[str, ...], noun: str) -> dict:
    job = request.app.state.store.job(job_id)
    if job is None or job["kind"] not in kinds:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no {noun} with id {job_id!r}")
    return job


def stored_dataset(request: Request, dataset_id: str) -> Path:
    """The file of a dataset recorded by POST /datasets; 404 when there is none."""
    path = dataset_path(request.app.state.settings.data_dir, dataset_id)
    if not CHUNK.match(dataset_id) or not path.exists():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no dataset with id {dataset_id!r}")
    return path


def job_figure(request: Request, job: dict, noun: str) -> FileResponse:
    path = artifacts(request.app.state.settings.data_dir, job["id"]) / "figure.png"
    if job["status"] != "done" or not path.exists():
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"{noun} {job['id']} has no figure yet (status {job['status']})",
        )
    return FileResponse(path, media_type="image/png")
