"""`slr health`: the check behind every container's healthcheck, against a real router."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.core.bus import Bus
from services.core.settings import Settings
from services.runtime.health import HealthBeacon, HealthReport
from services.runtime.service import announce
from services.stack.health import check, instance_is_ours
from services.stack.launcher import free_port
from tests.conftest import bus_env
from tests.helpers.processes import router_process


@pytest.mark.bus
@pytest.mark.own_router
def test_the_router_is_healthy_and_a_missing_service_is_named(bus_settings: Settings) -> None:
    assert check(bus_settings.model_copy(update={"instance": "x"}), "router").healthy is False
    ours = Settings(zenoh_connect=bus_settings.zenoh_connect)  # default host-pid instance
    router = check(ours, "router")
    assert router.healthy, router.reason
    perception = check(ours, "perception", timeout_s=1.0)
    assert not perception.healthy
    assert "no perception token" in perception.reason and "router/" in perception.reason


@pytest.mark.bus
def test_a_token_from_another_host_does_not_count(bus_settings: Settings) -> None:
    with Bus.connect(bus_settings.model_copy(update={"instance": "otherhost-12"})) as bus:
        bus.declare_alive("control")
        ours = Settings(zenoh_connect=bus_settings.zenoh_connect)
        assert not check(ours, "control", timeout_s=1.0).healthy
        named = bus_settings.model_copy(update={"instance": "otherhost-12"})
        assert check(named, "control", timeout_s=1.0).healthy


def test_instances_match_by_host_unless_one_is_set() -> None:
    default = Settings()
    host = default.instance.rsplit("-", 1)[0]
    assert instance_is_ours(default, f"{host}-1")
    assert not instance_is_ours(default, "elsewhere-1")
    assert not instance_is_ours(Settings(instance="a"), f"{host}-1")


def test_no_router_is_unhealthy_quickly_and_the_cli_exits_1() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    report = check(Settings(zenoh_connect=[endpoint]), "router", timeout_s=1.0)
    assert not report.healthy and "cannot reach the router" in report.reason
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "health", "router", "--timeout", "1"],
        env=bus_env(endpoint),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1 and "cannot reach the router" in done.stdout


def test_an_unknown_service_is_a_usage_error() -> None:
    with pytest.raises(ValueError, match="known: router"):
        check(Settings(), "perceptoin")


def wait_for(condition, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return False


@pytest.mark.bus
def test_the_beacon_keeps_the_file_fresh_while_the_token_is_on_the_bus(
    bus_settings: Settings, tmp_path
) -> None:
    health_file = tmp_path / "health" / "slr.health"
    with Bus.connect(bus_settings.model_copy(update={"health_file": health_file})) as bus:
        announce(bus, "perception")
        assert wait_for(health_file.exists), "the beacon never touched its file"
        first = health_file.stat().st_mtime
        assert wait_for(lambda: health_file.stat().st_mtime > first), "the file went stale"
    assert not health_file.exists(), "a closed service must not leave a fresh health file"


@pytest.mark.bus
def test_a_failing_probe_keeps_the_file_away(bus_settings: Settings, tmp_path) -> None:
    health_file = tmp_path / "slr.health"
    with Bus.connect(bus_settings) as bus:
        bus.declare_alive("analysis")
        beacon = HealthBeacon(
            bus,
            "analysis",
            health_file,
            period_s=0.2,
            probe=lambda: HealthReport(False, "API down"),
        )
        try:
            assert wait_for(lambda: beacon.last.reason == "API down")
            assert not health_file.exists()
        finally:
            beacon.close()


@pytest.mark.bus
def test_without_a_token_the_beacon_says_so(bus_settings: Settings, tmp_path) -> None:
    with Bus.connect(bus_settings) as bus:  # no declare_alive: no token
        beacon = HealthBeacon(bus, "control", tmp_path / "h", period_s=0.2)
        try:
            assert wait_for(lambda: "not on the bus" in beacon.last.reason)
            assert not (tmp_path / "h").exists()
        finally:
            beacon.close()


def endpoint_and_health_file(tmp_path) -> tuple[str, Path]:
    """A free loopback endpoint for a router of the test's own, and where a beacon writes."""
    return f"tcp/127.0.0.1:{free_port()}", tmp_path / "slr.health"


@pytest.mark.bus
def test_a_client_cut_off_from_its_router_stops_touching_the_file(tmp_path) -> None:
    endpoint, health_file = endpoint_and_health_file(tmp_path)
    settings = Settings(zenoh_connect=[endpoint], instance="cut-1", health_file=health_file)
    with router_process(endpoint, bus_env(endpoint)):
        bus = Bus.connect(settings)
        beacon = announce(bus, "control")
        assert beacon is not None and wait_for(health_file.exists)
    try:  # the router is gone; zenoh still answers the client's own token locally
        assert wait_for(lambda: beacon.last.reason == "no router connected")
        touched = health_file.stat().st_mtime
        time.sleep(2 * beacon.period_s + 0.5)
        assert health_file.stat().st_mtime == touched, "a cut-off client kept its file fresh"
    finally:
        bus.close()


@pytest.mark.bus
def test_the_router_service_keeps_its_health_file_fresh(tmp_path) -> None:
    endpoint, health_file = endpoint_and_health_file(tmp_path)
    env = bus_env(endpoint, SLR_HEALTH_FILE=str(health_file))
    with router_process(endpoint, env):
        assert wait_for(health_file.exists), "a router has no router above it and is healthy"
        first = health_file.stat().st_mtime
        assert time.time() - first < 5, "the health file was not touched just now"
        assert wait_for(lambda: health_file.stat().st_mtime > first), "the file went stale"
