"""Every service answers its status queryable: malformed counts per kind, its subscriptions'
queues and drops, its process's figures; `slr health --verbose` prints them all."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from services.core.bus import Bus
from services.core.messages import ServiceStatus, Steering, decode
from services.core.settings import Settings
from services.core.topics import STATUS, STEERING, Delivery
from services.runtime.service import announce
from services.stack.health import describe_status, statuses
from tests.conftest import REPO, bus_env

pytestmark = pytest.mark.bus


def wait_until(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return condition()


def test_a_service_answers_with_its_malformed_counts_and_subscriptions(bus_settings: Settings):
    with Bus.connect(bus_settings, "control") as service, Bus.connect(bus_settings) as sender:
        inbox = service.subscribe(STEERING, delivery=Delivery.RELIABLE, sim="sim0")
        announce(service, "control")
        publisher = sender.publisher(STEERING, sim="sim0")
        assert wait_until(lambda: publisher.has_subscribers)
        publisher.put_raw(b"\x00not json")
        publisher.put_raw(b'{"schema":"slr.Steering/1","sim":"sim0","seq":1,"steer":9}')
        publisher.put(Steering(sim="sim0", seq=2, steer=0.5))
        assert inbox.recv(timeout=5).message.seq == 2
        found = statuses(bus_settings)
    ours = [s for s in found if s.service == "control"]
    assert len(ours) == 1  # the router's own status comes once it has started
    status = ours[0]
    assert status.pid == os.getpid() and status.instance == bus_settings.instance
    assert status.malformed == {"garbage": 1, "steer_range": 1} and not status.malformed_requests
    assert status.rss_bytes > 2**20 and status.open_fds > 0 and status.threads > 1
    assert status.declared >= 3  # the subscription, the status queryable, the token
    (subscription,) = status.subscriptions
    assert subscription.key_expr == f"{bus_settings.namespace}/control/sim0/steering"
    assert subscription.malformed == {"garbage": 1, "steer_range": 1}
    assert (subscription.received, subscription.delivered, subscription.queued) == (3, 1, 0)
    lines = describe_status(status)
    assert lines[0].startswith(f"control {bus_settings.instance} (pid {os.getpid()})")
    assert "malformed: garbage 1, steer_range 1" in lines[1]
    assert (
        f"{bus_settings.namespace}/control/sim0/steering (reliable, depth 2): queued 0" in lines[2]
    )
    assert "received 3, delivered 1, dropped 0" in lines[2]


def test_a_status_query_that_carries_garbage_is_answered_all_the_same(bus_settings: Settings):
    with Bus.connect(bus_settings, "perception") as service, Bus.connect(bus_settings) as asker:
        announce(service, "perception")
        # the queryable answers once its declaration has reached the router: a query sent
        # before then gets no reply, whatever it carries
        assert wait_until(lambda: "perception" in {s.service for s in statuses(bus_settings, 1.0)})
        namespace, instance = bus_settings.namespace, bus_settings.instance
        key = STATUS.key(namespace, service="perception", instance=instance)
        answers = []
        for payload in (b"\xff" * 1000, b"[" * 50_000, b""):
            replies = asker.session.get(key, payload=payload, timeout=5.0)
            answers += [decode(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    assert [type(a) for a in answers] == [ServiceStatus] * 3
    assert all(a.service == "perception" and a.pid == os.getpid() for a in answers)


def test_the_status_closes_with_the_bus(bus_settings: Settings):
    with Bus.connect(bus_settings, "analysis") as service:
        announce(service, "analysis")
        assert "analysis" in {s.service for s in statuses(bus_settings)}
    assert wait_until(lambda: "analysis" not in {s.service for s in statuses(bus_settings, 1.0)})


@pytest.mark.own_router
def test_slr_health_verbose_prints_every_service_status(router_endpoint: str):
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "health", "router", "--verbose"],
        env=bus_env(router_endpoint),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    first, *rest = done.stdout.splitlines()
    assert "router" in first and "is on the bus" in first
    assert rest[0].startswith("router ") and "RSS" in rest[0] and "threads" in rest[0]
    assert rest[1].strip() == "malformed: none"
