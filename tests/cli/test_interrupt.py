"""Ctrl-C (SIGINT to the command's process group) and SIGTERM stop a study, a comparison, a
search and a reproduction within 5 s, their training workers with them; nothing half-written
stays in the model cache, and the same command run again counts the models it had trained as
cached."""

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from services.models.cache import ModelCache
from tests.conftest import REPO
from tests.helpers.processes import training_workers

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

COMMANDS = {
    "study": ["study", "retrain", "--seeds", "2"],
    "compare": ["compare"],
    "search": ["search", "--no-drive", "--top-k", "2"],  # two merges a step: in workers
    "reproduce": ["reproduce"],
}
# run again, a study's and a reproduction's plan line count the models they find cached (a
# comparison's is the same cache's count; a search says what it trains at most)
SAYS_WHAT_IS_CACHED = {"study", "reproduce"}
STOP_WITHIN_S = 5.0
PLAN = re.compile(r"(\d+) models to train \((\d+) cached\)")


def as_a_shell_starts_it() -> None:
    """SIGINT's default action, as a terminal's shell gives a command; tests run in the
    background of a shell without job control inherit SIGINT ignored, and so would the
    command."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Command:
    """`slr ARGS --preset smoke` in a process group of its own, its output collected."""

    def __init__(self, args: list[str], data_dir: Path, out: Path):
        self.process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args, "--preset", "smoke", "--out", str(out)],
            cwd=REPO,
            env={**os.environ, "SLR_DATA_DIR": str(data_dir)},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
            preexec_fn=as_a_shell_starts_it,
        )
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, done, what: str, timeout_s: float = 300.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            assert self.process.poll() is None, f"ended before {what}: {self.lines[-5:]}"
            assert time.monotonic() < deadline, f"no {what} in {timeout_s} s: {self.lines[-5:]}"
            time.sleep(0.1)

    def workers(self) -> list[psutil.Process]:
        """Every process the command started: its training workers and their server."""
        return psutil.Process(self.process.pid).children(recursive=True)

    def training(self) -> int:
        return len(training_workers(psutil.Process(self.process.pid)))

    def stop(self, signum: int) -> float:
        """Ctrl-C's SIGINT to the whole group, SIGTERM to the command alone; seconds it took."""
        started = time.monotonic()
        if signum == signal.SIGINT:
            os.killpg(self.process.pid, signum)
        else:
            self.process.send_signal(signum)
        self.process.wait(timeout=30)
        return time.monotonic() - started


def ended(process: psutil.Process) -> bool:
    """Gone, or a zombie: ended, its exit status not yet collected by whoever inherited it (an
    orphan's new parent reaps it in its own time)."""
    try:
        return process.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def cached(cache: ModelCache) -> list[str]:
    return sorted(path.stem for path in cache.root.glob("*.safetensors"))


@pytest.mark.parametrize(
    ("command", "signum"),
    [
        ("study", signal.SIGINT),
        ("compare", signal.SIGINT),
        ("search", signal.SIGINT),
        ("reproduce", signal.SIGTERM),
    ],
)
def test_a_stopped_command_ends_with_its_workers_and_goes_on_from_its_models(
    command, signum, tmp_path, shared_caches
):
    data_dir = tmp_path / "data"
    # the simulated data from the session's cache, the models the test's own
    (shared_caches / "datasets").mkdir(parents=True, exist_ok=True)
    (data_dir / "cache").mkdir(parents=True)
    (data_dir / "cache" / "datasets").symlink_to(shared_caches / "datasets")
    cache = ModelCache.default(data_dir)
    run = Command(COMMANDS[command], data_dir, tmp_path / "out")
    if command in SAYS_WHAT_IS_CACHED:  # a model to find cached when it runs again
        run.wait_for(lambda: cache.root.is_dir() and cached(cache), "trained model")
    run.wait_for(lambda: run.training() >= 2, "training workers")
    workers = run.workers()
    took = run.stop(signum)
    assert took <= STOP_WITHIN_S, f"{command} took {took:.1f} s to stop"
    assert run.process.returncode != 0
    _, alive = psutil.wait_procs(workers, timeout=2)
    running = [w for w in alive if not ended(w)]
    assert not running, f"{[w.pid for w in running]} of {command}'s processes still run"
    assert "stopped. What finished is kept" in "\n".join(run.lines)
    # every model file in the cache a whole, readable one: a killed worker's write is none
    kept = cached(cache)
    assert sorted(entry.id for entry in cache.entries()) == kept

    if command not in SAYS_WHAT_IS_CACHED:
        return
    again = Command(COMMANDS[command], data_dir, tmp_path / "out")
    plans = lambda: [m for line in again.lines if (m := PLAN.search(line))]  # noqa: E731
    again.wait_for(plans, "plan")
    again.stop(signal.SIGINT)
    models, found = (int(n) for n in plans()[0].groups())
    assert found >= len(kept) and models >= 1
