"""The start-up every service shares: a client says which router it waits for, and when."""

import threading
import time

import pytest

from services.core import bus as bus_module
from services.core.bus import connect_waiting
from services.core.settings import Settings
from services.stack.launcher import free_port
from tests.conftest import bus_env
from tests.helpers.processes import router_process


def test_a_client_says_what_it_waits_for_until_the_router_answers(monkeypatch):
    monkeypatch.setattr(bus_module, "WAIT_REPORT_EVERY_S", 0.5)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(zenoh_connect=[endpoint], zenoh_listen=[endpoint])
    said: list[tuple[float, str]] = []
    started = time.monotonic()
    found: list = []
    waiting = threading.Thread(
        target=lambda: found.append(
            connect_waiting(settings, "test", say=lambda s: said.append((time.monotonic(), s)))
        )
    )
    waiting.start()
    time.sleep(1.3)
    assert not found, "connected with no router"
    with router_process(endpoint, bus_env(endpoint)):
        waiting.join(30)
        assert found and found[0] is not None
        found[0].close()
    lines = [line for _, line in said]
    assert lines[0] == f"waiting for the Zenoh router at {endpoint}"
    assert said[0][0] - started < 0.2, "the first line comes at once"
    assert any(
        line.startswith(f"still waiting for the Zenoh router at {endpoint}") for line in lines
    )
    assert lines[-1] == f"connected to the Zenoh router at {endpoint}"


def test_a_stop_signal_ends_the_wait():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    started = time.monotonic()
    bus = connect_waiting(Settings(zenoh_connect=[endpoint]), "test", say=lambda _: None, stop=stop)
    assert bus is None
    assert time.monotonic() - started < 2


@pytest.mark.parametrize("service", ["simulator", "control"])
def test_a_service_started_without_a_router_logs_that_it_waits(service, tmp_path):
    """Each service says so at once, names the endpoint and stops cleanly on SIGTERM."""
    import signal
    import subprocess
    import sys

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = subprocess.Popen(
        [sys.executable, "-m", f"services.{service}"],
        env=bus_env(endpoint, SLR_DATA_DIR=str(tmp_path)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 60
        while "waiting for the Zenoh router" not in line and time.monotonic() < deadline:
            line = process.stdout.readline()
            if not line and process.poll() is not None:
                break
        assert f"waiting for the Zenoh router at {endpoint}" in line
        process.send_signal(signal.SIGTERM)
        assert process.wait(10) == 0
    finally:
        process.kill()
        process.wait()
