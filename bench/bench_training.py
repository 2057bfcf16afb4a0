"""Training and the reproduction: samples/s per model through slr's training loop, two models
trained in one process (both cores) beside the same two in two worker processes (one torch
thread each), and `slr reproduce --preset smoke` stage by stage with an empty model cache beside
a full one."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from bench.harness import table, verdict
from services.models.cache import ModelCache, TrainJob
from services.models.train import TrainConfig
from services.simulator.collect import corl2017_specs, write_dataset
from services.studies.data import Caches
from services.studies.reproduce import reproduce

FRAMES = 400  # Town01 frames of the benchmark's data (a quarter more on Town02)
KINDS = ("steering-rgb", "steering-semantic", "perception", "control")


def jobs(kind: str, data: Path) -> list[TrainJob]:
    """Two models of `kind` that differ only by seed (control reads its own perception)."""
    out = []
    for seed in (0, 1):
        config = TrainConfig(epochs=1, seed=seed)
        if kind == "control":
            perception = TrainJob("perception", data, config)
            out.append(
                TrainJob("control", data, TrainConfig(epochs=5, seed=seed), perception=perception)
            )
        else:
            out.append(TrainJob(kind, data, config))
    return out


def train_twice(kind: str, data: Path, root: Path) -> list[list[object]]:
    rows = []
    for workers in (1, 2):
        cache = ModelCache(root / f"{kind}-{workers}")
        todo = jobs(kind, data)
        if kind == "control":  # its perception models are not what this row measures
            cache.ensure([job.perception for job in todo], lambda p, m: None, workers)
        started = time.monotonic()
        cache.ensure(todo, lambda p, m: None, workers)
        wall = time.monotonic() - started
        models = [cache.fetch(job) for job in todo]
        rate = [m.metrics["samples_per_s"] for m in models]
        samples = sum(
            m.provenance["split_frames"]["train"] * m.provenance["train_config"]["epochs"]
            for m in models
        )
        rows.append([kind, f"{workers} x {2 // workers} threads", min(rate), samples / wall, wall])
    return rows


def run() -> list[str]:
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        data = root / "data.h5"
        write_dataset(
            corl2017_specs(FRAMES, FRAMES // 4, 0, episode_frames=40),
            data,
            source="bench",
            split_rule="corl2017",
        )
        rows = [row for kind in KINDS for row in train_twice(kind, data, root)]
        table(
            f"training at 200x88, batch 32, two models per row ({FRAMES} Town01 frames)",
            ["model", "processes x threads", "samples/s per model", "samples/s, both", "wall s"],
            rows,
        )
        stages = {}
        for state in ("empty cache", "full cache"):
            started = time.monotonic()
            results = reproduce("smoke", root / "repro", Caches.of(root / "reproduce-data"))
            stages[state] = results.timings_s | {"wall": time.monotonic() - started}
        names = list(stages["empty cache"])
        table(
            "slr reproduce --preset smoke, seconds per stage",
            ["stage", "empty cache", "full cache", "full / empty"],
            [
                [
                    n,
                    stages["empty cache"][n],
                    stages["full cache"][n],
                    stages["full cache"][n] / max(stages["empty cache"][n], 1e-9),
                ]
                for n in names
            ],
        )
    # the training loop's own rate: what decides long trainings, where starting the workers and
    # loading the data (the wall column's difference) no longer weigh
    per_model = {(r[0], r[1]): r[2] for r in rows}
    return [
        verdict(
            f"{kind}: training loop, two workers (one thread each) over one process (two threads)",
            2 * per_model[(kind, "2 x 1 threads")] / per_model[(kind, "1 x 2 threads")],
            1.0,
        )
        for kind in KINDS
    ]
