"""Is a service up? The check behind `slr health` and every container's healthcheck.

A service is healthy when its liveliness token is on the bus, declared from this host (so a
container's check speaks for that container's process, not a namesake elsewhere); analysis must
also answer `GET /health` over HTTP.
"""

from __future__ import annotations

import json
import socket
import time
import urllib.error
import urllib.request
from dataclasses import dataclass

from services.core.bus import Bus
from services.core.settings import Settings
from services.processes import PROCESSES

SERVICES = tuple(p.name for p in PROCESSES)


@dataclass(frozen=True)
class HealthReport:
    healthy: bool
    reason: str


def instance_is_ours(settings: Settings, instance: str) -> bool:
    """A token's instance names this host: the same SLR_INSTANCE, or the default host-pid."""
    if "instance" in settings.model_fields_set:
        return instance == settings.instance
    return instance.rsplit("-", 1)[0] == settings.instance.rsplit("-", 1)[0]


def api_answers(settings: Settings, timeout_s: float) -> HealthReport:
    host = "127.0.0.1" if settings.api_host in ("0.0.0.0", "::", "") else settings.api_host
    url = f"http://{host}:{settings.api_port}/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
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
