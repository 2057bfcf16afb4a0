"""Process plumbing: the allocator policy every service starts with, the signals that stop
work, and how child processes are ended."""

import os
import platform
import signal
import subprocess
import sys
import time

import pytest

from services.runtime.process import (
    MALLOC_ENVIRONMENT,
    SPAWN,
    STOP_WAIT_S,
    end_processes,
    keep_freed_memory,
)
from tests.conftest import REPO

# perception forward passes in a fresh process, counting the page faults per frame of the later
# passes
FORWARDS = """
import resource, sys, torch
from services.runtime.process import keep_freed_memory
from services.models.perception import PerceptionConfig, PerceptionNet
if sys.argv[1] == "tuned" and not keep_freed_memory():
    sys.exit("keep_freed_memory() left malloc alone")
torch.set_num_threads(1)
batch = int(sys.argv[2])
model, x = PerceptionNet(PerceptionConfig(7)).eval(), torch.rand(batch, 3, 88, 200)
with torch.no_grad():
    for _ in range(3):
        model.decode(model.encode(x))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        model.decode(model.encode(x))
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10 / batch)
"""


def faults_per_frame(mode: str, batch: int) -> float:
    env = {k: v for k, v in os.environ.items() if k not in MALLOC_ENVIRONMENT}
    out = subprocess.run(
        [sys.executable, "-c", FORWARDS, mode, str(batch)],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=env,
    )
    # with glibc and no tunables set it must tune malloc: a False there fails here
    assert out.returncode == 0, out.stderr
    return float(out.stdout)


@pytest.mark.skipif(
    sys.platform != "linux" or platform.libc_ver()[0] != "glibc",
    reason="keep_freed_memory applies to glibc only",
)
@pytest.mark.parametrize("batch", [1, 32])  # 32 frames: blocks above glibc's mmap thresholds
def test_freed_activations_stay_in_the_heap_instead_of_faulting_in_again(batch):
    default, tuned = faults_per_frame("default", batch), faults_per_frame("tuned", batch)
    assert default > 200  # the kernel hands the activations back page by page, every pass
    assert tuned < default / 20


def test_an_operators_malloc_tunables_are_left_alone(monkeypatch):
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1048576")
    assert keep_freed_memory() is False


DROPPED_CTRL_C = """
import gc, os, signal, weakref
from services.runtime.process import interrupt_on_signals, raise_if_interrupted

interrupt_on_signals()


class Thing:
    pass


thing = Thing()
# Ctrl-C arriving while a weakref callback runs: Python prints the KeyboardInterrupt and drops it
watch = weakref.ref(thing, lambda ref: os.kill(os.getpid(), signal.SIGINT))
del thing
gc.collect()
print("the work went on")
try:
    raise_if_interrupted()
except KeyboardInterrupt as stop:
    print("stopped:", stop)
"""


def test_a_ctrl_c_python_dropped_in_a_weakref_callback_still_stops_the_work():
    run = subprocess.run(
        [sys.executable, "-c", DROPPED_CTRL_C], capture_output=True, text=True, timeout=60
    )
    assert "Exception ignored" in run.stderr and "KeyboardInterrupt" in run.stderr
    assert run.stdout.splitlines() == ["the work went on", "stopped: signal SIGINT"]


STOPPED_AT_A_STEP = """
import os, signal
from services.runtime.process import raise_if_interrupted, stop_at_steps_on

stop_at_steps_on(signal.SIGTERM)
for step in range(3):
    raise_if_interrupted()
    if step == 1:
        os.kill(os.getpid(), signal.SIGTERM)  # mid-step: the step still ends
    print("step", step, "done")
"""


def test_a_signal_told_to_stop_at_steps_ends_the_work_at_the_next_step_not_inside_one():
    run = subprocess.run(
        [sys.executable, "-c", STOPPED_AT_A_STEP], capture_output=True, text=True, timeout=60
    )
    assert run.stdout.splitlines() == ["step 0 done", "step 1 done"]
    assert run.returncode == -signal.SIGINT  # how Python ends on a KeyboardInterrupt
    assert "KeyboardInterrupt: signal SIGTERM" in run.stderr


def wait_forever(ready, ignore_sigterm: bool) -> None:
    if ignore_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ready.set()
    signal.pause()


def test_ended_processes_get_sigterm_first_and_sigkill_only_when_they_ignore_it():
    readies = [SPAWN.Event(), SPAWN.Event()]
    ends, ignores = (
        SPAWN.Process(target=wait_forever, args=(ready, ignore), daemon=True)
        for ready, ignore in zip(readies, (False, True), strict=True)
    )
    for process, ready in zip((ends, ignores), readies, strict=True):
        process.start()
        assert ready.wait(60)
    asked = []
    started = time.monotonic()
    end_processes([ends, ignores], lambda: asked.append(time.monotonic() - started))
    assert len(asked) == 1 and asked[0] < 1.0  # while they end, not after the wait
    assert (ends.exitcode, ignores.exitcode) == (-signal.SIGTERM, -signal.SIGKILL)
    assert STOP_WAIT_S <= time.monotonic() - started < STOP_WAIT_S + 5
