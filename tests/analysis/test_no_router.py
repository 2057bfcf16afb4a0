"""The analysis service serves REST before its router answers: `/health` says what it waits for,
what needs the bus answers 503 naming the router, the rest works, and the bus joins later."""

import time

import httpx
import pytest

from services.stack.launcher import free_port
from tests.analysis.conftest import analysis_process
from tests.conftest import bus_env
from tests.helpers.processes import router_process


def get_when_up(url: str, timeout_s: float = 60) -> httpx.Response:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return httpx.get(url, timeout=2)
        except httpx.TransportError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@pytest.mark.slow
@pytest.mark.bus
def test_analysis_serves_without_a_router_and_joins_the_bus_when_it_comes(tmp_path):
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    api = f"http://127.0.0.1:{port}"
    log = (tmp_path / "analysis.log").open("w")
    env = bus_env(endpoint, SLR_API_PORT=str(port), SLR_DATA_DIR=str(tmp_path / "data"))
    service = analysis_process(env, output=log)
    try:
        health = get_when_up(f"{api}/health")
        assert health.status_code == 503
        assert health.json()["bus"] == f"waiting for {endpoint}"
        assert health.json()["status"] == "starting"
        assert (
            f"waiting for the Zenoh router at {endpoint}" in (tmp_path / "analysis.log").read_text()
        )

        # what needs the bus names the router it waits for
        switch = httpx.put(f"{api}/pipeline/remapping", json={"name": "paper"})
        assert switch.status_code == 503 and endpoint in switch.json()["detail"]
        record = httpx.post(f"{api}/datasets", json={"frames": 10})
        assert record.status_code == 503 and endpoint in record.json()["detail"]

        # the rest works: labels, tables, studies on simulated data
        assert httpx.get(f"{api}/labels").status_code == 200
        mapping = {label["name"]: "None" for label in httpx.get(f"{api}/labels").json()}
        mapping |= {"Roads": "Roads", "RoadLines": "RoadLines"}
        table = httpx.put(f"{api}/remappings/roads", json={"mapping": mapping})
        assert table.status_code in (200, 201), table.text
        study = httpx.post(f"{api}/studies", json={"kind": "label_removal", "preset": "smoke"})
        assert study.status_code == 202
        job_id, deadline = study.json()["id"], time.monotonic() + 90
        while (job := httpx.get(f"{api}/studies/{job_id}").json())["progress"] == 0:
            assert job["status"] in ("queued", "running"), job
            assert time.monotonic() < deadline, f"the study made no progress: {job}"
            time.sleep(0.5)
        assert httpx.post(f"{api}/studies/{job_id}/cancel").status_code == 200

        with router_process(endpoint, bus_env(endpoint)):
            deadline = time.monotonic() + 30
            while (health := httpx.get(f"{api}/health")).status_code != 200:
                assert time.monotonic() < deadline, health.json()
                time.sleep(0.5)
            assert health.json()["bus"] == "connected"
            assert {"service": "analysis"} in [
                {"service": s["service"]} for s in health.json()["services"]
            ]
            # the bus is there; no pipeline answers yet
            switch = httpx.put(f"{api}/pipeline/remapping", json={"name": "paper"})
            assert (
                switch.status_code == 503 and "no perception or control" in switch.json()["detail"]
            )
    finally:
        service.terminate()
        service.wait(15)
        log.close()
