"""What a route needs from the running service, as FastAPI dependencies: the settings, the
SQLite store, the job runner and the bus (absent when the service runs without one)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
from fastapi import Depends, HTTPException, Request, status
from fastapi.responses import FileResponse

from services.analysis.jobs import JobRunner, artifacts, dataset_path
from services.analysis.store import Store
from services.core.datasets import DatasetError, require_split
from services.core.labels import RemappingTable
from services.core.messages import JobStatus
from services.core.settings import Settings
from services.core.topics import CHUNK

if TYPE_CHECKING:
    from services.analysis.live import LiveFeed
    from services.core.bus import Bus


@dataclass
class AnalysisState:
    settings: Settings
    store: Store
    runner: JobRunner
    bus: Bus | None = None
    bus_wait: str | None = None  # the router endpoints while the service waits for them
    samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    live: LiveFeed | None = None  # the dashboard's live stream

    def connected(self, bus: Bus) -> None:
        """The bus is up: routes use it, and jobs started from now on publish their events."""
        self.bus, self.bus_wait = bus, None
        self.runner.settings = self.settings.dump_for_child()

    @property
    def bus_status(self) -> str:
        if self.bus is not None:
            return "connected"
        if self.bus_wait is not None:
            return f"waiting for {self.bus_wait}"
        return "not connected"

    def remapping_samples(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Fig. 5's sample frames, rendered on first use and kept for the service's life."""
        if not self.samples:
            from services.studies.figures import remapping_samples

            self.samples = remapping_samples()
        return self.samples


def analysis_state(request: Request) -> AnalysisState:
    return request.app.state.analysis


State = Annotated[AnalysisState, Depends(analysis_state)]


def require_bus(state: AnalysisState) -> Bus:
    """The bus, or 503 naming the router the service waits for."""
    if state.bus is not None:
        return state.bus
    if state.bus_wait is not None:
        detail = f"this needs the bus: waiting for the Zenoh router at {state.bus_wait}"
    else:
        detail = "this needs the bus: the service runs without one"
    raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail)


def table_or_404(state: AnalysisState, name: str) -> RemappingTable:
    table = state.store.table(name)
    if table is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no remapping table named {name!r}")
    return table


def job_or_404(state: AnalysisState, job_id: str, kinds: tuple[str, ...], noun: str) -> dict:
    job = state.store.job(job_id)
    if job is None or job["kind"] not in kinds:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no {noun} with id {job_id!r}")
    return job


def cancel_job(state: AnalysisState, job_id: str, kinds: tuple[str, ...], noun: str) -> dict:
    """Cancel a queued or running job; 404 when there is none of these kinds, 409 when it
    has ended."""
    job_or_404(state, job_id, kinds, noun)
    if not state.runner.cancel(job_id):
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"the {noun} is not {JobStatus.QUEUED.value} or {JobStatus.RUNNING.value}",
        )
    return job_or_404(state, job_id, kinds, noun)


def stored_dataset(state: AnalysisState, dataset_id: str, split: str) -> Path:
    """The file of a dataset recorded by POST /datasets; 404 when there is none, 422 when it
    lacks the split the work measures on."""
    path = dataset_path(state.settings.data_dir, dataset_id)
    if not CHUNK.match(dataset_id) or not path.exists():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no dataset with id {dataset_id!r}")
    try:
        require_split(path, split)
    except DatasetError as err:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(err)) from None
    return path


def job_figure(state: AnalysisState, job: dict, noun: str) -> FileResponse:
    path = artifacts(state.settings.data_dir, job["id"]) / "figure.png"
    if job["status"] != "done" or not path.exists():
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"{noun} {job['id']} has no figure yet (status {job['status']})",
        )
    return FileResponse(path, media_type="image/png")
