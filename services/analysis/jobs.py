"""Long work off the event loop: each job runs in a worker process, writes its progress and
result to the SQLite store and, when the service has a bus, publishes slr.JobEvent/1 on
`slr/analysis/jobs/{job}`."""

from __future__ import annotations

import multiprocessing
import traceback
from pathlib import Path
from typing import Any

from services.analysis.store import Store

CONTEXT = multiprocessing.get_context("spawn")  # no inherited sessions or threads


def artifacts(data_dir: Path, job_id: str) -> Path:
    return data_dir / "artifacts" / job_id


def work(
    job_id: str, kind: str, request: dict, db_path: str, data_dir: str, settings: dict | None
) -> None:
    """The worker process's body."""
    from services.analysis.studies import run_study
    from services.core.schemas import JobEvent, JobStatus

    store = Store(db_path)
    bus = publisher = None
    if settings is not None:
        from services.core.bus import Bus
        from services.core.settings import Settings
        from services.core.topics import JOB

        bus = Bus.connect(Settings(**settings), "analysis-worker")
        publisher = bus.publisher(JOB, job=job_id)

    def report(progress: float, message: str, status: str = "running", result=None) -> None:
        store.update_job(
            job_id,
            status=status,
            progress=round(progress, 4),
            message=message,
            **({"result": result} if result is not None else {}),
        )
        if publisher is not None:
            publisher.put(
                JobEvent(
                    job=job_id,
                    kind=kind,
                    status=JobStatus(status),
                    progress=min(1.0, max(0.0, progress)),
                    message=message,
                    result=result,
                )
            )

    try:
        report(0.0, "starting")
        workdir = artifacts(Path(data_dir), job_id)
        if kind == "dataset":
            result = record_dataset(job_id, request, Path(data_dir), bus, report)
        elif kind == "comparison":
            from services.analysis.comparisons import run_comparison
            from services.core.labels import RemappingTable

            table = RemappingTable.from_mapping(request["remapping"], request["mapping"])
            result = run_comparison(request, table, workdir, report)
        else:
            result = run_study(request, workdir, report)
        report(1.0, "done", "done", result)
    except Exception as err:  # the job failed: say why, keep the traceback for the log
        report(0.0, f"{type(err).__name__}: {err}", "failed")
        traceback.print_exc()
    finally:
        store.close()
        if bus is not None:
            bus.close()


def dataset_path(data_dir: Path, dataset_id: str) -> Path:
    return data_dir / "datasets" / f"{dataset_id}.h5"


def record_dataset(job_id: str, request: dict, data_dir: Path, bus, report) -> dict:
    """Ask the simulator for collection episodes and record them, sequence checked."""
    from services.core.datasets import Dataset
    from services.simulator.record import record

    if bus is None:
        raise RuntimeError("recording a dataset needs the bus")
    spec = {k: v for k, v in request.items() if k not in ("sim", "frames") and v is not None}
    frames = int(request["frames"])
    out = dataset_path(data_dir, job_id)
    out.parent.mkdir(parents=True, exist_ok=True)
    record(
        bus,
        request["sim"],
        frames,
        out,
        collect_spec=spec,
        source="POST /datasets",
        progress=lambda n: report(n / frames, f"recorded {n} of {frames} frames"),
    )
    with Dataset(out) as ds:
        return ds.info() | {"id": job_id}


class JobRunner:
    def __init__(self, store: Store, data_dir: Path, settings: dict | None):
        self.store = store
        self.data_dir = data_dir
        self.settings = settings
        self.processes: dict[str, Any] = {}

    def start(self, kind: str, request: dict) -> str:
        job_id = self.store.create_job(kind, request)
        process = CONTEXT.Process(
            target=work,
            daemon=True,
            args=(job_id, kind, request, str(self.store.path), str(self.data_dir), self.settings),
        )
        process.start()
        self.processes[job_id] = process
        return job_id

    def cancel(self, job_id: str) -> bool:
        process = self.processes.get(job_id)
        job = self.store.job(job_id)
        if job is None or job["status"] not in ("queued", "running"):
            return False
        if process is not None and process.is_alive():
            process.terminate()
            process.join(5)
        self.store.update_job(job_id, status="cancelled", message="cancelled on request")
        return True

    def shutdown(self) -> None:
        for job_id, process in self.processes.items():
            if process.is_alive():
                process.terminate()
                process.join(5)
                self.store.update_job(job_id, status="interrupted", message="the service stopped")
