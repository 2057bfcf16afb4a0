"""The search's ranking step at a preset's size: every merge of the 13 classes ranked for the
preset's seeds on its validation split, in the model cache's training workers (one thread
each, side by side, already running as a search keeps them), and whether each run ranks the
same. The data and the all-label steering CNNs come from the data folder's caches, simulated
and trained first when missing.

    .venv/bin/python scripts/search_ranking.py --preset default --runs 2 --json ranking.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from services.core.labels import IDENTITY
from services.core.settings import Settings
from services.models.train import load_split
from services.studies.data import Caches, preset_data
from services.studies.label_removal import merge_candidates
from services.studies.requests import SearchRequest
from services.studies.search import search_jobs


def processor() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.partition(":")[2].strip()
    return platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    caches = Caches.of(Settings().data_dir)
    data = preset_data(args.preset, 0, caches, lambda p, m: None)
    jobs = search_jobs(SearchRequest(preset=args.preset, seed=0, drive=False), data, IDENTITY)
    print(caches.models.cost(jobs).describe(), flush=True)
    with caches.models.kept_workers():
        caches.models.ensure(jobs, lambda p, m: None)
        models = [caches.models.fetch(job) for job in jobs]
        val = load_split(data, "val", needs_semantic=True)
        # the workers running, as a search's first round of training leaves them
        caches.models.in_workers(abs, [(0,)] * (os.cpu_count() or 1), lambda done: None)
        runs, rankings = [], []
        for run in range(args.runs):
            started = time.perf_counter()
            ranked = merge_candidates(models, IDENTITY, val, caches.models)
            seconds = round(time.perf_counter() - started, 1)
            rankings.append(ranked)
            same = ranked == rankings[0]
            print(f"run {run + 1}: {seconds} s, the same ranking as run 1: {same}", flush=True)
            runs.append({"seconds": seconds, "same_ranking": same})
    record = {
        "what": (
            f"merge_candidates at the {args.preset} preset: {len(models)} all-label steering "
            f"CNNs, {len(val.steer)} validation frames, {len(IDENTITY.target_labels)} classes; "
            f"in {os.cpu_count()} training workers of one thread each, already started (a search "
            "keeps them)"
        ),
        "machine": f"{processor()}, {os.cpu_count()} cores",
        "runs": runs,
    }
    if args.json:
        args.json.write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
