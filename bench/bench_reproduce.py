"""The reproduction: `slr reproduce --preset smoke` stage by stage from an empty model cache,
beside the same run again with every model cached. No goal: the times are what the README and
docs/benchmarks.md quote for it."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench.harness import Verdict, table
from services.studies.data import Caches
from services.studies.reproduce import reproduce
from services.studies.requests import ReproductionRequest


def run() -> list[Verdict]:
    stages = {}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        for state in ("empty cache", "full cache"):
            started = time.monotonic()
            request = ReproductionRequest(preset="smoke", part="all")
            results = reproduce(request, root / "repro", Caches.of(root / "data"))
            stages[state] = results.timings_s | {"wall": time.monotonic() - started}
    empty, full = stages["empty cache"], stages["full cache"]
    table(
        "slr reproduce --preset smoke, seconds per stage",
        ["stage", "empty cache", "full cache", "full / empty"],
        [[n, empty[n], full[n], full[n] / max(empty[n], 1e-9)] for n in empty],
    )
    return [
        Verdict(
            "smoke reproduction, wall with every model cached / from empty",
            full["wall"] / empty["wall"],
        )
    ]
