"""The job runner: a request gets its job at once, whatever the worker server is doing, and a
job cancelled while its process starts is stopped once it has."""

import multiprocessing
import threading
import time
from collections.abc import Callable
from types import SimpleNamespace

import pytest

from services.analysis.jobs import JobRunner
from services.analysis.store import Store
from services.studies.requests import StudyRequest


class HeldProcess(multiprocessing.get_context("forkserver").Process):
    """A job's process whose start first runs `before_start`, as on a worker server still
    importing the studies (a class of the module: the process object is pickled to start)."""

    before_start: Callable[[], None] = staticmethod(lambda: None)
    started: list[multiprocessing.process.BaseProcess] = []

    def start(self) -> None:
        HeldProcess.before_start()
        super().start()
        HeldProcess.started.append(self)


@pytest.fixture
def held(monkeypatch) -> type[HeldProcess]:
    monkeypatch.setattr(HeldProcess, "started", [])
    return HeldProcess


def test_a_job_cancelled_while_its_process_starts_is_stopped_and_stays_cancelled(
    settings, held, monkeypatch
):
    store = Store(settings.data_dir / "analysis.sqlite")
    runner = JobRunner(store, settings.data_dir, None)
    starting, release = threading.Event(), threading.Event()
    monkeypatch.setattr(held, "before_start", lambda: starting.set() or release.wait())
    runner.context = SimpleNamespace(Process=held)
    started = held.started
    try:
        # no dataset: the job simulates the preset's, seconds of work to be stopped in
        job = runner.start("label_removal", StudyRequest(kind="label_removal"))
        assert runner.running() == [job]  # the request is answered: its job holds the slot
        assert starting.wait(30)
        assert store.job(job)["status"] == "queued"
        assert runner.cancel(job)
        assert store.job(job)["status"] == "cancelled" and runner.running() == []
        release.set()
        deadline = time.monotonic() + 30
        while not started or started[0].is_alive():
            assert time.monotonic() < deadline, "the started process was not stopped"
            time.sleep(0.1)
        # whatever the process wrote while it ran, the cancel is what the store keeps
        assert store.job(job)["status"] == "cancelled"
        assert store.job(job)["message"] == "cancelled on request"
    finally:
        release.set()
        runner.shutdown()
        store.close()


def test_a_service_stopping_while_a_job_starts_leaves_it_interrupted_and_stopped(
    settings, held, monkeypatch
):
    store = Store(settings.data_dir / "analysis.sqlite")
    runner = JobRunner(store, settings.data_dir, None, max_running=1)
    starting = threading.Event()
    # the server still importing while the service stops
    monkeypatch.setattr(held, "before_start", lambda: starting.set() or time.sleep(1.0))
    runner.context = SimpleNamespace(Process=held)
    try:
        first, queued = (
            runner.start("label_removal", StudyRequest(kind="label_removal")) for _ in range(2)
        )
        assert starting.wait(30)
    finally:
        runner.shutdown()  # returns once the started process is stopped
    [process] = held.started
    assert not process.is_alive()
    for job in (first, queued):
        assert store.job(job)["status"] == "interrupted"
        assert store.job(job)["message"] == "the service stopped"
    store.close()
