"""The analysis service's own health probe: its HTTP API answers `GET /health` with "ok"."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

from services.analysis.security import bearer_headers
from services.core.settings import Settings
from services.runtime.health import HealthReport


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
