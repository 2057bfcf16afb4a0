"""`docker compose up` for real: health, REST, host subscribers, and recovery from faults.

The tests share one stack and run in file order: the fault tests last, each leaving the stack
healthy again. Every recovery is timed (printed, and kept in build/compose/timings.json).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
import zenoh

from services.analysis.routes.dashboard import PAGE_DIR
from services.core.bus import Bus
from services.core.labels import CARLA_LABELS
from services.core.messages import DriveState, Steering
from services.core.topics import STATE, STEERING
from tests.compose.conftest import SERVICES, Stack
from tests.docs.test_topics_doc import snippet

pytestmark = [pytest.mark.compose, pytest.mark.timeout(1800)]
LOOP_TIMEOUT_S = 60.0


def steering_from_host(stack: Stack, count: int, timeout: float) -> list[Steering]:
    """Steering commands seen by a subscriber on this host, via the published router port."""
    got: list[Steering] = []
    deadline = time.monotonic() + timeout
    with Bus.connect(stack.bus_settings(), "host-tool") as bus:
        subscription = bus.subscribe(STEERING)
        while len(got) < count and time.monotonic() < deadline:
            received = subscription.recv(timeout=0.5)
            if received is not None:
                got.append(received.message)
    return got


def latest_state(stack: Stack, timeout: float = 10.0) -> DriveState | None:
    with Bus.connect(stack.bus_settings(), "host-tool") as bus:
        received = bus.subscribe(STATE).recv(timeout=timeout)
    return None if received is None else received.message


def wait_for_loop(stack: Stack, since: float) -> float:
    """Seconds from `since` until steering from slr's control drives the car again."""
    deadline = time.monotonic() + LOOP_TIMEOUT_S
    while time.monotonic() < deadline:
        if steering_from_host(stack, 1, timeout=2.0):
            state = latest_state(stack)
            if state is not None and state.driver == "bus":
                return time.monotonic() - since
    raise AssertionError(f"the closed loop did not resume within {LOOP_TIMEOUT_S:.0f} s")


def running(stack: Stack, services: tuple[str, ...]) -> dict[str, bool]:
    return {s: stack.inspect(s)["State"]["Running"] for s in services}


def test_every_service_is_healthy_and_on_the_bus(stack: Stack) -> None:
    with stack.client() as client:
        health = client.get("/health").json()
    assert health["status"] == "ok" and health["bus"] == "connected"
    assert {s["service"] for s in health["services"]} == set(SERVICES)


def test_a_host_tool_sees_steering_close_the_loop(stack: Stack) -> None:
    commands = steering_from_host(stack, 10, timeout=30.0)
    assert len(commands) == 10, f"only {len(commands)} steering commands in 30 s"
    assert all(c.model.startswith("control:") for c in commands)
    seqs = [c.seq for c in commands]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    state = latest_state(stack)
    assert state is not None and state.driver == "bus", "the car is not driven by slr's steering"


def test_the_topics_doc_snippet_decodes_a_frame_from_the_stack(stack: Stack) -> None:
    env = {**os.environ, "ZENOH_ROUTER": f"tcp/127.0.0.1:{stack.router_port}"}
    done = subprocess.run(
        [sys.executable, "-c", snippet()], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert "rgb (88, 200, 3) uint8" in done.stdout


def test_the_image_serves_the_dashboard_its_files_and_a_live_stream(stack: Stack) -> None:
    with stack.client() as client:
        page = client.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        for name in sorted(p.name for p in PAGE_DIR.iterdir()):  # what the package ships
            assert client.get(f"/dashboard/{name}").status_code == 200, name
        docs = client.get("/docs").text
        assert "/docs-assets/swagger-ui-bundle.js" in docs and "cdn" not in docs.lower()
        assert client.get("/docs-assets/swagger-ui-bundle.js").status_code == 200
        with client.stream("GET", "/live", timeout=30) as response:
            for line in response.iter_lines():
                if line.startswith("data: "):
                    event = json.loads(line[len("data: ") :])
                    if event["camera"] is not None and event["state"] is not None:
                        break
        assert event["camera"].startswith("data:image/jpeg;base64,")
        assert event["state"]["driver"] == "bus" and event["bus"] == "connected"


def test_a_smoke_study_over_rest(stack: Stack) -> None:
    started = time.monotonic()
    with stack.client() as client:
        body = {"kind": "label_removal", "preset": "smoke"}
        assert httpx.post(f"{stack.api}/studies", json=body).status_code == 401  # no token
        job = client.post("/studies", json=body)
        assert job.status_code == 202, job.text
        job_id = job.json()["id"]
        deadline = time.monotonic() + 900
        while (job := client.get(f"/studies/{job_id}").json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, f"study still {job['status']} after 900 s"
            time.sleep(2.0)
        assert job["status"] == "done", job
        result = job["result"]
        assert result["baseline_mse"] > 0
        assert {r["label"] for r in result["labels"]} == set(CARLA_LABELS.names)
        figure = client.get(f"/studies/{job_id}/figure.png")
        assert figure.status_code == 200 and figure.content[:8] == b"\x89PNG\r\n\x1a\n"
    stack.record("smoke label-removal study over REST", time.monotonic() - started)


def test_a_killed_container_leaves_the_rest_running_and_rejoins_when_started(
    stack: Stack,
) -> None:
    others = tuple(s for s in SERVICES if s != "perception")
    subprocess.run(
        ["docker", "kill", stack.container("perception")], check=True, capture_output=True
    )
    time.sleep(3.0)
    assert all(running(stack, others).values()), running(stack, others)
    state = latest_state(stack)
    assert state is not None, "the simulator stopped publishing when perception died"
    assert state.driver == "expert", "without perception the expert must take over"
    started = time.monotonic()
    subprocess.run(
        ["docker", "start", stack.container("perception")], check=True, capture_output=True
    )
    stack.record("perception restarted: loop resumes", wait_for_loop(stack, started))
    stack.wait_healthy()


def test_a_crashed_service_is_restarted_by_its_policy(stack: Stack) -> None:
    info = stack.inspect("control")
    restarts = info["RestartCount"]
    started = time.monotonic()
    os.kill(info["State"]["Pid"], signal.SIGKILL)  # a crash, not a `docker stop`
    stack.record("control crashed: loop resumes", wait_for_loop(stack, started))
    assert stack.inspect("control")["RestartCount"] == restarts + 1
    stack.wait_healthy()


def test_a_restarted_router_is_rejoined_by_every_client(stack: Stack) -> None:
    started = time.monotonic()
    subprocess.run(
        ["docker", "restart", "-t", "5", stack.container("router")], check=True, capture_output=True
    )
    deadline = time.monotonic() + LOOP_TIMEOUT_S
    with stack.client() as client:
        while True:
            try:
                alive = {s["service"] for s in client.get("/health").json()["services"]}
            except Exception:  # analysis answers, but its bus may still be reconnecting
                alive = set()
            if alive == set(SERVICES):
                break
            assert time.monotonic() < deadline, f"after the router restart only {alive} rejoined"
            time.sleep(0.5)
    stack.record("router restarted: every client rejoined", time.monotonic() - started)
    stack.record("router restarted: loop resumes", wait_for_loop(stack, started))
    stack.wait_healthy()


def test_the_secure_profile_drives_the_loop_and_admits_only_logged_in_tls_clients(
    stack: Stack, tmp_path_factory
) -> None:
    """Last, as it replaces the stack: the same image under docker-compose.secure.yml."""
    from services.core.secure import SERVICE_USERS, CertSet, write_cert_set
    from services.core.settings import Settings

    certs = CertSet(tmp_path_factory.mktemp("certs"))
    write_cert_set(certs.root)
    image_user = 10001  # the Dockerfile's `slr`: a bind mount keeps the host's owner and mode
    secrets = (certs.router_key, certs.users_file, certs.api_token_file)
    for secret in (*secrets, *map(certs.password_file, SERVICE_USERS)):
        os.chown(secret, image_user, -1)
    stack.env["SLR_CERTS"] = str(certs.root)
    secure = ("-f", "docker-compose.yml", "-f", "docker-compose.secure.yml")
    stack.run("down", "--timeout", "10")
    started = time.monotonic()
    stack.run(*secure, "up", "-d", "--no-build")
    stack.wait_healthy(timeout=300)
    stack.record("secure profile: up until every healthcheck passes", time.monotonic() - started)

    viewer = Settings(
        zenoh_connect=[f"tls/localhost:{stack.router_port}"],
        zenoh_tls_root_ca=certs.ca,
        zenoh_user="viewer",
        zenoh_password_file=certs.password_file("viewer"),
        instance="host-viewer",
    )
    got: list[Steering] = []
    deadline = time.monotonic() + 60
    with Bus.connect(viewer, "host-viewer") as bus:
        steering, states = bus.subscribe(STEERING), bus.subscribe(STATE)
        while len(got) < 5 and time.monotonic() < deadline:
            received = steering.recv(timeout=0.5)
            if received is not None:
                got.append(received.message)
        state = states.recv(timeout=10)
    assert len(got) == 5 and all(c.model.startswith("control:") for c in got)
    assert state is not None and state.message.driver == "bus"

    plain = stack.bus_settings().model_copy(update={"zenoh_connect_timeout_ms": 3000})
    with pytest.raises(zenoh.ZError):  # a tcp client cannot join a tls router
        Bus.connect(plain, "host-tool").close()
