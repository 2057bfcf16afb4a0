"""What an analysis job costs before its work: the seconds from `JobRunner.start` to the end
of a study that fails at once (a dataset that is not there), for jobs in turn, forked from the
runner's worker server and spawned as fresh interpreters, one runner after the other in this
process. The first forked job includes the server's start.

    .venv/bin/python scripts/job_start.py --jobs 3 --json start.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from services.analysis.jobs import JobRunner
from services.analysis.store import Store
from services.runtime.process import SPAWN
from services.studies.requests import StudyRequest

ENDED = ("failed", "done")


def job_seconds(started: str, jobs: int) -> list[dict[str, float]]:
    """Each job's seconds until `start` answered and until the job had ended."""
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        store = Store(root / "analysis.sqlite")
        runner = JobRunner(store, root, None)
        if started == "spawned":
            runner.context = SPAWN
        out = []
        try:
            for _ in range(jobs):
                began = time.monotonic()
                request = StudyRequest(kind="label_removal")
                job = runner.start("label_removal", request, root / "missing.h5")
                answered = time.monotonic() - began
                while store.job(job)["status"] not in ENDED:
                    time.sleep(0.01)
                out.append({"answered_s": answered, "ended_s": time.monotonic() - began})
        finally:
            runner.shutdown()
            store.close()
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=3, help="jobs in turn, each way")
    parser.add_argument("--json", type=Path, help="where to write the seconds")
    args = parser.parse_args()
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, not {args.jobs}")
    record = {way: job_seconds(way, args.jobs) for way in ("spawned", "forked")}
    for way, jobs in record.items():
        ended = ", ".join(f"{job['ended_s']:.2f}" for job in jobs)
        answered = max(job["answered_s"] for job in jobs)
        print(f"{way}: ended after {ended} s; start answered within {answered * 1000:.1f} ms")
    if args.json is not None:
        args.json.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
