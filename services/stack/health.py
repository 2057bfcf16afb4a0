"""Is a service up? `slr health` asks from outside; runtime/health.py is the beacon inside.

A service is healthy when it is connected to the router and its liveliness token is on the bus,
declared from this host (so a container's check speaks for that container's process, not a
namesake elsewhere); analysis must also answer `GET /health` over HTTP. With `SLR_HEALTH_FILE`
set, each service runs a `HealthBeacon` that checks its router session and asks for its own
token every 2 s, and touches the file when both hold: a container's healthcheck is then a file
age, not a new Python process per check on every container, every interval.

`statuses` asks every service for its `slr.ServiceStatus/1` (`slr health --verbose`): what it
counted as malformed, per kind, and each subscription's queue and drops.
"""

from __future__ import annotations

import json
import socket
import time
import urllib.error
import urllib.request

from services.core.bus import Bus
from services.core.messages import ServiceStatus
from services.core.settings import Settings
from services.core.topics import STATUS
from services.runtime.health import HealthReport
from services.stack.processes import PROCESSES

SERVICES = tuple(p.name for p in PROCESSES)


def instance_is_ours(settings: Settings, instance: str) -> bool:
    """A token's instance names this host: the same SLR_INSTANCE, or the default host-pid."""
    if "instance" in settings.model_fields_set:
        return instance == settings.instance
    return instance.rsplit("-", 1)[0] == settings.instance.rsplit("-", 1)[0]


def bearer_headers(settings: Settings) -> dict[str, str]:
    """The headers a client of this API sends: the token, when one is set."""
    if settings.api_token is None:
        return {}
    return {"Authorization": f"Bearer {settings.api_token.get_secret_value()}"}


def api_answers(settings: Settings, timeout_s: float) -> HealthReport:
    host = "127.0.0.1" if settings.api_host in ("0.0.0.0", "::", "") else settings.api_host
    url = f"http://{host}:{settings.api_port}/health"
    # slr sends the token with every call to the API it has one for, reads (open) included
    request = urllib.request.Request(url, headers=bearer_headers(settings))
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            body = json.loads(response.read())
    except (urllib.error.URLError, OSError, json.JSONDecodeError) as err:
        return HealthReport(False, f"{url} does not answer: {err}")
    if body.get("status") != "ok":
        return HealthReport(False, f"{url} says {body.get('status')!r}: {body}")
    return HealthReport(True, f"{url} ok")


def check(settings: Settings, service: str, timeout_s: float = 3.0) -> HealthReport:
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r}; known: {', '.join(SERVICES)}")
    quick = settings.model_copy(update={"zenoh_connect_timeout_ms": int(timeout_s * 1000)})
    deadline = time.monotonic() + timeout_s
    try:
        with Bus.connect(quick) as bus:
            while True:  # a token can reach the router a moment after its service connects
                tokens = bus.alive(timeout_s=max(0.1, min(1.0, deadline - time.monotonic())))
                ours = [
                    t["instance"]
                    for t in tokens
                    if t["service"] == service and instance_is_ours(settings, t["instance"])
                ]
                if ours or time.monotonic() >= deadline:
                    break
                time.sleep(0.2)
    except Exception as err:  # zenoh raises its own error type when no router answers
        where = ", ".join(settings.zenoh_connect)
        return HealthReport(False, f"cannot reach the router at {where}: {err}")
    if not ours:
        seen = ", ".join(f"{t['service']}/{t['instance']}" for t in tokens) or "nothing"
        return HealthReport(
            False, f"no {service} token from {socket.gethostname()} on the bus (seen: {seen})"
        )
    if service == "analysis":
        api = api_answers(settings, timeout_s)
        if not api.healthy:
            return api
    return HealthReport(True, f"{service} {', '.join(ours)} is on the bus")


def statuses(settings: Settings, timeout_s: float = 3.0) -> list[ServiceStatus]:
    """The status of every service on the bus, in `slr up`'s order."""
    quick = settings.model_copy(update={"zenoh_connect_timeout_ms": int(timeout_s * 1000)})
    with Bus.connect(quick, "health") as bus:
        answers = bus.ask(STATUS, None, ServiceStatus.SCHEMA, timeout_s=timeout_s)
    order = {name: index for index, name in enumerate(SERVICES)}
    return sorted(answers, key=lambda s: (order.get(s.service, len(order)), s.service, s.instance))


def kinds(counts: dict[str, int]) -> str:
    return ", ".join(f"{kind} {n}" for kind, n in sorted(counts.items())) or "none"


def describe_status(status: ServiceStatus) -> list[str]:
    """Lines for one service: the process, its malformed counts, then each subscription."""
    lines = [
        f"{status.service} {status.instance} (pid {status.pid}): up {status.uptime_s:.0f} s, "
        f"RSS {status.rss_bytes / 2**20:.1f} MiB, {status.open_fds} fds, "
        f"{status.threads} threads, {status.declared} declared on the bus",
        f"  malformed: {kinds(status.malformed)}"
        + (f" (requests: {kinds(status.malformed_requests)})" if status.malformed_requests else ""),
    ]
    for sub in status.subscriptions:
        lines.append(
            f"  {sub.key_expr} ({sub.delivery}, depth {sub.depth}): queued {sub.queued} "
            f"({sub.queued_bytes} B), received {sub.received}, delivered {sub.delivered}, "
            f"dropped {sub.dropped}, malformed {kinds(sub.malformed)}"
        )
    return lines
