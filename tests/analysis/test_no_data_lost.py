"""No data lost: a service killed mid-study keeps every finished result, its running job reads
`interrupted` after the restart, and the job's processes go with it."""

import contextlib
import os
import signal
import sqlite3
import time

import httpx
import psutil
import pytest

from services.analysis.store import BUSY_TIMEOUT_S, Store
from services.core.messages import JobStatus
from tests.analysis.conftest import served_api
from tests.helpers.results import label_removal_result


def test_the_store_writes_ahead_and_waits_for_a_busy_writer(tmp_path):
    store = Store(tmp_path / "analysis.sqlite")
    try:
        assert store._db.execute("PRAGMA journal_mode").fetchone() == ("wal",)
        busy_ms = store._db.execute("PRAGMA busy_timeout").fetchone()[0]
        assert busy_ms == BUSY_TIMEOUT_S * 1000
    finally:
        store.close()


def job_groups(pid: int) -> list[int]:
    """The process groups of the jobs the service `pid` runs: each job leads a group of its own,
    its training workers in it."""
    groups = []
    for process in psutil.Process(pid).children(recursive=True):
        with contextlib.suppress(psutil.NoSuchProcess):
            if os.getpgid(process.pid) == process.pid:
                groups.append(process.pid)
    return groups


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_sigkill_during_a_study_keeps_finished_results_and_interrupts_the_running_job(tmp_path):
    data = tmp_path / "data"
    store = Store(data / "analysis.sqlite")
    finished = {}
    for seed in range(20):
        job_id = store.create_job("label_removal", {"kind": "label_removal", "seed": seed})
        # a finished study's whole typed result, each one its own
        typed = label_removal_result().model_copy(update={"baseline_mse": seed / 10})
        result = typed.model_dump(mode="json")
        store.update_job(job_id, status=JobStatus.DONE, progress=1.0, message="done", result=result)
        finished[job_id] = result
    store.close()

    with served_api(data) as served:
        api, service = served.url, served.process
        job_id = httpx.post(f"{api}/studies", json={"kind": "label_removal", "preset": "smoke"})
        job_id = job_id.json()["id"]
        deadline = time.monotonic() + 90
        while httpx.get(f"{api}/studies/{job_id}").json()["progress"] == 0:
            assert time.monotonic() < deadline, "the study made no progress"
            time.sleep(0.2)
        workers = job_groups(service.pid)
        assert workers, "the study runs in a process of its own"
        service.send_signal(signal.SIGKILL)  # while the job writes its progress
        service.wait(10)
        deadline = time.monotonic() + 10
        while any(group_alive(w) for w in workers):
            assert time.monotonic() < deadline, "the job outlived its service"
            time.sleep(0.2)

    with sqlite3.connect(data / "analysis.sqlite") as db:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    with served_api(data) as served:
        jobs = {job["id"]: job for job in httpx.get(f"{served.url}/studies").json()}
    for finished_id, result in finished.items():
        assert jobs[finished_id]["status"] == "done"
        assert jobs[finished_id]["result"] == result
    assert jobs[job_id]["status"] == "interrupted"
    assert jobs[job_id]["message"] == "the service restarted"
