"""POST /datasets: a running simulator collects episodes over the bus, recorded reliably into a
stored dataset that studies can then use."""

import subprocess
import sys
import time

import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.core.bus import Bus
from services.core.settings import Settings
from services.core.topics import JOB, Delivery
from services.stack.launcher import stop_process
from tests.conftest import REPO, bus_env


def wait(client, path, timeout_s=240):
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(path).json()
        if job["status"] in ("done", "failed", "cancelled", "interrupted"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.5)


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_record_a_dataset_over_the_bus_then_study_it(router_endpoint, bus_settings, tmp_path):
    simulator = subprocess.Popen(
        [sys.executable, "-m", "services.simulator"],
        cwd=REPO,
        env=bus_env(router_endpoint, SLR_SIM_TOWN="Town02", SLR_SIM_RATE_HZ="40"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with Bus.connect(bus_settings, "pytest") as bus:
            deadline = time.monotonic() + 60
            while "simulator" not in {p["service"] for p in bus.alive(0.5)}:
                assert time.monotonic() < deadline, "no simulator"
                time.sleep(0.3)
            settings = bus_settings.model_copy(update={"data_dir": tmp_path})
            with TestClient(create_app(settings, bus)) as client:
                assert (
                    client.post("/datasets", json={"frames": 5, "town": "Atlantis"}).status_code
                    == 422
                )
                refused = client.post("/datasets", json={"frames": 5, "paint": "carla10"})
                assert refused.status_code == 422 and "carla10" in refused.text
                answer = client.post(
                    "/datasets",
                    json={
                        "frames": 40,
                        "seed": 1,
                        "town": "Town02",
                        "weathers": [1, 3],
                        "episode_frames": 8,
                        "paint": "carla09",
                    },
                )
                assert answer.status_code == 202
                job = wait(client, f"/datasets/{answer.json()['id']}")
                assert job["status"] == "done", job["message"]
                assert job["result"]["frames"] == 40 and job["result"]["episodes"] == 5
                assert job["result"]["weathers"] == [1, 3] and job["result"]["paint"] == "carla09"
                events = bus.subscribe(JOB, delivery=Delivery.RELIABLE)
                study = client.post(
                    "/studies", json={"kind": "label_removal", "dataset": job["id"], "split": "val"}
                ).json()
                study = wait(client, f"/studies/{study['id']}")
                assert study["status"] == "done", study["message"]
                assert study["result"]["model"]["frames"]["eval"] == 8
                seen = []  # progress also went out on <namespace>/analysis/jobs/{id}
                while (received := events.recv(timeout=5)) is not None:
                    if received.message.job == study["id"]:
                        seen.append(received.message)
                        if received.message.status == "done":
                            break
                assert received.key == f"{bus_settings.namespace}/analysis/jobs/{study['id']}"
                assert seen[-1].status == "done" and seen[-1].result["labels"]
                progress = [e.progress for e in seen]
                assert len(progress) > 3 and progress == sorted(progress)
    finally:
        stop_process(simulator)


def test_without_a_bus_recording_is_unavailable(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as client:
        assert client.post("/datasets", json={"frames": 10}).status_code == 503
        assert client.get("/datasets/0123456789ab").status_code == 404
        assert client.get("/datasets/nope").status_code == 422
        assert client.get("/datasets").json() == []
