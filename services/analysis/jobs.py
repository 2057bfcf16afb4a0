"""Long work off the event loop: each job runs in a worker process, writes its progress and
result to the SQLite store and, when the service has a bus, publishes slr.JobEvent/1 on
`slr/analysis/jobs/{job}`."""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import signal
import threading
import traceback
from collections import deque
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from services.analysis.store import Store
from services.core.bus import Publisher
from services.core.collect_spec import CollectSpec
from services.core.labels import RemappingTable
from services.core.messages import JobStatus
from services.runtime.process import worker_server

if TYPE_CHECKING:
    from services.analysis.api import RecordedDataset
    from services.models.cache import TrainingCost

BUS_GRACE_S = 5.0  # a job's session opens in milliseconds while the router answers
# what every job imports, once, in the worker server: this module, the request models and the
# studies, the recorder, torch._dynamo, which an optimiser's first step imports, and the
# models' kernels, loaded
JOB_PRELOAD = [
    __name__,
    "services.analysis.api",
    "services.studies.reproduce",
    "services.simulator.record",
    "torch._dynamo",
    "services.models.kernels",
]


def artifacts(data_dir: Path, job_id: str) -> Path:
    return data_dir / "artifacts" / job_id


def work(
    job_id: str,
    kind: str,
    request: dict,
    db_path: str,
    data_dir: str,
    settings: dict | None,
    cluster: str | None,
) -> None:
    """The worker process's body; `cluster`: the service's Ray cluster address, if any."""
    from services.core.messages import JobEvent
    from services.runtime.process import keep_freed_memory

    keep_freed_memory()  # training and evaluation reuse their buffers instead of faulting
    os.setpgid(0, 0)  # a group of its own: stopping the job stops its training workers too
    die_with_service()

    store = Store(db_path)
    opening = None
    if settings is not None:
        from services.core.bus import BusOpening
        from services.core.settings import Settings

        opening = BusOpening(Settings(**settings), "analysis-worker")
        # a recording needs the bus; other work goes on without its events when the router
        # has gone, and publishes them once it answers again
        if kind == "dataset":
            opening.wait()
        else:
            with contextlib.suppress(Exception):  # the events wait; the work does not
                opening.wait(BUS_GRACE_S)
    publisher: Publisher | None = None

    def events() -> Publisher | None:
        nonlocal publisher
        bus = opening.bus if opening is not None else None
        if bus is not None and publisher is None:
            from services.core.topics import JOB

            publisher = bus.publisher(JOB, job=job_id)
        return publisher

    def report(
        progress: float,
        message: str,
        status: JobStatus = JobStatus.RUNNING,
        result: dict[str, Any] | None = None,
        plan: dict[str, Any] | None = None,
    ) -> None:
        store.update_job(
            job_id,
            status=status,
            progress=round(progress, 4),
            message=message,
            **({"result": result} if result is not None else {}),
            **({"plan": plan} if plan is not None else {}),
        )
        if (events_publisher := events()) is not None:
            events_publisher.put(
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
        bus = opening.bus if opening is not None else None
        result = run_job(kind, request, Path(data_dir), job_id, bus, report, cluster)
        report(1.0, "done", JobStatus.DONE, result.model_dump(mode="json"))
    except Exception as err:  # the job failed: say why, keep the traceback for the log
        report(0.0, f"{type(err).__name__}: {err}", JobStatus.FAILED)
        traceback.print_exc()
    finally:
        store.close()
        if opening is not None and opening.bus is not None:
            opening.bus.close()


def die_with_service() -> None:
    """Stop this job's whole group once the service that started it is gone (killed, say): a
    job left running would write over the `interrupted` its restarted service records."""
    service = multiprocessing.parent_process()

    def watch() -> None:
        service.join()  # returns once the service has gone
        os.killpg(0, signal.SIGKILL)

    threading.Thread(target=watch, name="watch-service", daemon=True).start()


def run_job(
    kind: str, request: dict, data_dir: Path, job_id: str, bus, report, cluster: str | None
) -> BaseModel:
    """One job's work, from the request as stored: the typed request, and what the service
    resolved for it (a stored dataset's path, a comparison's table as it was then)."""
    from services.analysis.api import DatasetCreate
    from services.studies.data import Caches
    from services.studies.requests import ComparisonRequest, SearchRequest, StudyRequest

    fields = dict(request)
    data = fields.pop("dataset_path", None)
    data = Path(data) if data else None
    from services.models.cluster import RayCluster

    workdir = artifacts(data_dir, job_id)
    caches = Caches.of(data_dir, RayCluster(cluster) if cluster else None)
    if kind == "dataset":
        return record_dataset(job_id, DatasetCreate.model_validate(fields), data_dir, bus, report)
    if kind == "comparison":
        from services.core.labels import RemappingTable
        from services.studies.comparisons import run_comparison

        mapping = fields.pop("mapping")
        comparison = ComparisonRequest.model_validate(fields)
        table = RemappingTable.from_mapping(comparison.remapping, mapping)
        return run_comparison(comparison, table, data, workdir, report, caches)
    if kind == "search":
        from services.studies.search import run_search

        return run_search(SearchRequest.model_validate(fields), data, workdir, report, caches)
    if kind == "reproduction":
        from services.studies.reproduce import reproduce
        from services.studies.requests import ReproductionRequest

        def planned(cost: TrainingCost) -> None:
            report(0.06, f"models: {cost.describe()}", plan=dataclasses.asdict(cost))

        request = ReproductionRequest.model_validate(fields)
        return reproduce(request, workdir, caches, report, planned)
    from services.studies.studies import run_study

    return run_study(StudyRequest.model_validate(fields), data, workdir, report, caches)


def dataset_path(data_dir: Path, dataset_id: str) -> Path:
    return data_dir / "datasets" / f"{dataset_id}.h5"


def record_dataset(job_id: str, body, data_dir: Path, bus, report) -> RecordedDataset:
    """Ask the simulator for collection episodes and record them, sequence checked."""
    from services.analysis.api import RecordedDataset
    from services.core.datasets import Dataset
    from services.simulator.record import record

    if bus is None:
        raise RuntimeError("recording a dataset needs the bus")
    out = dataset_path(data_dir, job_id)
    out.parent.mkdir(parents=True, exist_ok=True)
    record(
        bus,
        body.sim,
        body.frames,
        out,
        collect_spec=body.spec(),
        source="POST /datasets",
        progress=lambda n: report(n / body.frames, f"recorded {n} of {body.frames} frames"),
    )
    with Dataset(out) as ds:
        return RecordedDataset.model_validate(ds.info() | {"id": job_id})


class JobRunner:
    """Runs each job in a worker process of its own, at most `max_running` at a time: a job
    started beyond that waits `queued` (in the order they came) until one ends. The processes
    fork from a worker server that imports the studies once, when the first job starts; a
    dispatcher thread starts them, so that no request waits on the server."""

    POLL_S = 0.5  # how soon a finished job's slot goes to the next one

    def __init__(
        self,
        store: Store,
        data_dir: Path,
        settings: dict | None,
        max_running: int = 1,
        cluster: str | None = None,
    ):
        if max_running < 1:
            raise ValueError(f"max_running must be at least 1, not {max_running}")
        self.store = store
        self.data_dir = data_dir
        self.settings = settings
        self.cluster = cluster
        self.max_running = max_running
        self.context = worker_server(JOB_PRELOAD)
        # a slot's job and its process; None while the dispatcher starts it
        self.processes: dict[str, BaseProcess | None] = {}
        self.waiting: deque[tuple[str, str, dict]] = deque()  # queued, no slot yet
        self.starting: deque[tuple[str, str, dict]] = deque()  # a slot, no process yet
        # jobs cancelled or interrupted while their process started: their status, written
        # again once it is stopped (it may have said `running` meanwhile)
        self.ended_while_starting: dict[str, tuple[JobStatus, str]] = {}
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stopping = threading.Event()
        self._dispatcher = threading.Thread(target=self._dispatch, name="jobs", daemon=True)
        self._dispatcher.start()

    def start(
        self,
        kind: str,
        request: BaseModel,
        data: Path | None = None,
        table: RemappingTable | None = None,
    ) -> str:
        """Store the job (its request, the dataset it reads, a comparison's table as it is
        now) and give it a slot, or queue it while `max_running` jobs run."""
        # a collection spec keeps only its set fields: the simulator fills in the rest
        stored = request.model_dump(mode="json", exclude_unset=isinstance(request, CollectSpec))
        if data is not None:
            stored["dataset_path"] = str(data)
        if table is not None:
            stored["mapping"] = table.as_dict()
        job_id = self.store.create_job(kind, stored)
        with self._lock:
            self.waiting.append((job_id, kind, stored))
            self._fill_slots()
        return job_id

    def running(self) -> list[str]:
        """The jobs holding a slot: running, or their process starting."""
        with self._lock:
            return [j for j, p in self.processes.items() if p is None or p.is_alive()]

    def _fill_slots(self) -> None:
        """Give queued jobs the free slots and wake the dispatcher to start them (the caller
        holds the lock)."""
        self.processes = {j: p for j, p in self.processes.items() if p is None or p.is_alive()}
        while self.waiting and len(self.processes) < self.max_running:
            job = self.waiting.popleft()
            self.processes[job[0]] = None
            self.starting.append(job)
        if self.starting:
            self._wake.notify()

    def _dispatch(self) -> None:
        """Start the processes of the jobs given a slot, outside the lock: the first waits
        for the worker server to start and import the studies."""
        while True:
            with self._lock:
                self._wake.wait_for(lambda: self.starting or self._stopping.is_set(), self.POLL_S)
                if self._stopping.is_set():
                    return
                self._fill_slots()
                if not self.starting:
                    continue
                job_id, kind, stored = self.starting.popleft()
            db, data_dir = str(self.store.path), str(self.data_dir)
            # no daemon: a job trains in worker processes
            process = self.context.Process(
                target=work, args=(job_id, kind, stored, db, data_dir, self.settings, self.cluster)
            )
            process.start()
            with self._lock:
                if job_id in self.processes:
                    self.processes[job_id] = process
                    continue
                status, message = self.ended_while_starting.pop(job_id)
            stop(process)
            self.store.update_job(job_id, status=status, message=message)

    def _end(self, job_id: str, status: JobStatus, message: str) -> None:
        """Stop a job holding a slot and record why (the caller holds the lock)."""
        process = self.processes.pop(job_id)
        if process is None:  # the dispatcher stops it once started
            self.ended_while_starting[job_id] = (status, message)
        elif process.is_alive():
            stop(process)
        self.store.update_job(job_id, status=status, message=message)

    def cancel(self, job_id: str) -> bool:
        with self._lock:
            job = self.store.job(job_id)
            if job is None or job["status"] not in (JobStatus.QUEUED, JobStatus.RUNNING):
                return False
            message = "cancelled on request"
            self.waiting = deque(w for w in self.waiting if w[0] != job_id)
            if any(w[0] == job_id for w in self.starting):  # a slot, its process not begun
                self.starting = deque(w for w in self.starting if w[0] != job_id)
                del self.processes[job_id]
            if job_id in self.processes:  # its process runs, or the dispatcher starts it
                self._end(job_id, JobStatus.CANCELLED, message)
            else:
                self.store.update_job(job_id, status=JobStatus.CANCELLED, message=message)
            self._fill_slots()
        return True

    def shutdown(self) -> None:
        """Stop every running job and leave the queued ones: both read `interrupted`."""
        self._stopping.set()
        message = "the service stopped"
        with self._lock:
            self._wake.notify()
            for job_id, _, _ in (*self.waiting, *self.starting):
                self.processes.pop(job_id, None)
                self.store.update_job(job_id, status=JobStatus.INTERRUPTED, message=message)
            self.waiting.clear()
            self.starting.clear()
            for job_id in list(self.processes):
                self._end(job_id, JobStatus.INTERRUPTED, message)
        self._dispatcher.join()


def stop(process: multiprocessing.process.BaseProcess) -> None:
    """Terminate a job and every process it started (its process group)."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
    except ProcessLookupError:  # it has not made its group yet
        process.terminate()
    process.join(5)
    if process.is_alive():
        os.killpg(process.pid, signal.SIGKILL)
        process.join(5)
