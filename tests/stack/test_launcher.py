"""`slr up`: start, report, forward signals, stop within 5 s; a child dying at start is named."""

import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from services.core.bus import Bus
from services.core.messages import DriveState
from services.core.secure import VIEWER, CertSet
from services.core.settings import Settings
from services.core.topics import STATE, Delivery
from services.stack.launcher import StartupError, Supervisor, free_port, stop_process
from services.stack.processes import PROCESSES, ProcessSpec, by_name
from tests.conftest import REPO, bus_env, secure_settings, slr_in_process

pytestmark = pytest.mark.bus


def slr_up(endpoint: str, *args: str, **env: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", *args],
        env=bus_env(endpoint, SLR_API_PORT=str(free_port()), **env),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def read_until(process: subprocess.Popen, marker: str, timeout_s: float = 30) -> str:
    lines: list[str] = []
    done = threading.Event()

    def pump() -> None:
        for line in process.stdout:
            lines.append(line)
            if marker in line:
                done.set()
                return
        done.set()

    threading.Thread(target=pump, daemon=True).start()
    done.wait(timeout_s)
    return "".join(lines)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_slr_up_starts_reports_and_stops_cleanly(sig):
    port = free_port()
    process = slr_up(f"tcp/127.0.0.1:{port}")
    try:
        shown = read_until(process, "Ctrl-C stops everything")
        assert "slr is running" in shown and "router" in shown and str(port) in shown
        with socket.socket() as probe:
            assert probe.connect_ex(("127.0.0.1", port)) == 0
        started = time.monotonic()
        process.send_signal(sig)
        rest, _ = process.communicate(timeout=10)
        took = time.monotonic() - started
    finally:
        process.kill()
    assert process.returncode == 0, rest
    assert took < 5.0 and f"stopped {len(PROCESSES)} process(es)" in rest
    with socket.socket() as probe:  # the router is gone too
        assert probe.connect_ex(("127.0.0.1", port)) != 0


def test_slr_up_refuses_a_port_already_in_use():
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        port = squatter.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-m", "services.cli", "up"],
            env=bus_env(f"tcp/127.0.0.1:{port}"),
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert out.returncode != 0
    assert "already in use" in out.stderr


def test_a_child_dying_at_start_stops_the_rest_and_is_named():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(zenoh_connect=[endpoint], zenoh_listen=[endpoint])
    specs = [PROCESSES[0], ProcessSpec("broken", "tests.helpers.crash_at_start", "dies")]
    supervisor = Supervisor(settings, specs, lambda line: None, threading.Event())
    with pytest.raises(StartupError) as err:
        supervisor.start()
    supervisor.shutdown()
    message = str(err.value)
    assert "broken" in message and "exit code 1" in message
    assert "no such model store" in message
    assert all(child.exited() is not None for child in supervisor.children)


def test_service_selection():
    assert [p.name for p in by_name(None)] == [p.name for p in PROCESSES]
    assert by_name(["router"])[0].name == "router"
    with pytest.raises(ValueError, match="unknown service 'radar'"):
        by_name(["radar"])


@pytest.mark.slow
def test_slr_up_secure_drives_the_closed_loop_over_tls(cert_set: CertSet):
    port = free_port()
    process = slr_up(
        f"tcp/127.0.0.1:{port}",
        "--secure",
        str(cert_set.root),
        SLR_SIM_TOWN="Town02",
        SLR_SIM_STEER_TIMEOUT_S="2.0",  # a loaded machine still answers in time
    )
    try:
        shown = read_until(process, "Ctrl-C stops everything", timeout_s=90)
        assert f"tls/127.0.0.1:{port}" in shown, shown
        viewer = secure_settings(cert_set, f"tls/127.0.0.1:{port}", VIEWER)
        with Bus.connect(viewer, "pytest") as bus:
            states = bus.subscribe(STATE, delivery=Delivery.RELIABLE)
            driven: list[DriveState] = []
            while len(driven) < 20:
                received = states.recv(timeout=30)
                assert received is not None, "no state from the secure stack"
                driven.append(received.message)
    finally:
        stop_process(process)
    assert all(state.driver == "bus" for state in driven), [s.driver for s in driven]
    assert driven[-1].expert_takeovers == 0  # the learned pipeline steered every tick
    assert len({round(state.steer_applied, 6) for state in driven}) > 1  # the model's steering


def test_slr_up_secure_listens_where_the_set_says_unless_told_otherwise(tmp_path, monkeypatch):
    port = free_port()
    made = slr_in_process("certs", str(tmp_path / "certs"), "--port", str(port))
    assert made.exit_code == 0, made.output
    certs = CertSet(tmp_path / "certs").check()
    assert f"SLR_ZENOH_CONNECT=tls/localhost:{port}" in certs.env_file("viewer").read_text()
    monkeypatch.delenv("SLR_ZENOH_LISTEN", raising=False)
    supervisor = Supervisor(
        Settings(_env_file=None), by_name(None), lambda line: None, threading.Event(), certs
    )
    assert supervisor.listen == [f"tls/127.0.0.1:{port}"]
    assert supervisor.connect == f"tls/127.0.0.1:{port}"
    told = Settings(_env_file=None, zenoh_listen=["tcp/127.0.0.1:7447"])
    supervisor = Supervisor(told, by_name(None), lambda line: None, threading.Event(), certs)
    assert supervisor.listen == ["tls/127.0.0.1:7447"]  # SLR_ZENOH_LISTEN wins


def test_secure_children_get_their_own_login_and_never_the_operators(cert_set, monkeypatch):
    monkeypatch.setenv("SLR_ZENOH_USER", "viewer")
    monkeypatch.setenv("SLR_ZENOH_PASSWORD", "the-operators")
    monkeypatch.setenv("SLR_API_TOKEN", "the-operators-token-0123456789")
    settings = Settings(zenoh_listen=["tcp/0.0.0.0:7447"], zenoh_user=None, zenoh_password=None)
    supervisor = Supervisor(settings, by_name(None), lambda line: None, threading.Event(), cert_set)
    assert supervisor.connect == "tls/127.0.0.1:7447" and supervisor.listen == ["tls/0.0.0.0:7447"]
    router = supervisor.child_env(by_name(["router"])[0])
    assert router["SLR_ZENOH_LISTEN"] == "tls/0.0.0.0:7447"
    assert router["SLR_ZENOH_ACCESS_CONTROL"] == "true" and "SLR_ZENOH_USER" not in router
    for spec in by_name(None)[1:]:
        env = supervisor.child_env(spec)
        assert env["SLR_ZENOH_USER"] == spec.name and "SLR_ZENOH_PASSWORD" not in env
        assert env["SLR_ZENOH_PASSWORD_FILE"] == str(cert_set.password_file(spec.name))
        # the API takes the set's token, never one of the operator's environment
        token_file = str(cert_set.api_token_file) if spec.name == "analysis" else None
        assert env.get("SLR_API_TOKEN_FILE") == token_file and "SLR_API_TOKEN" not in env
