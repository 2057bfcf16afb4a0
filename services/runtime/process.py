"""Process plumbing the service shells share: logging, clean shutdown on signals, and (for the
model stages) the allocator setting that keeps activations from faulting in again per message."""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from multiprocessing.process import BaseProcess

from services.core.settings import Settings


def configure_logging(settings: Settings, service: str) -> logging.Logger:
    logging.basicConfig(
        level=settings.log_level.upper(),
        format=f"%(asctime)s {service} %(levelname)s %(message)s",
        stream=sys.stderr,
        force=True,
    )
    return logging.getLogger(f"services.{service}")


def shutdown_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service leaves its loop and closes its session."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


INTERRUPTS: list[str] = []  # the signals that have asked this command to stop


def interrupt_on_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt in the main thread, so that a command cleans
    up the same way for both (its training workers stopped with it), and are remembered for
    `raise_if_interrupted`."""

    def on_signal(signum: int, _frame: object) -> None:
        INTERRUPTS.append(signal.Signals(signum).name)
        raise KeyboardInterrupt(f"signal {INTERRUPTS[-1]}")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def stop_at_steps_on(signum: signal.Signals) -> None:
    """The signal only remembered, for `raise_if_interrupted` to raise at the work's next step:
    for work that must stop between steps, never inside one."""
    signal.signal(signum, lambda got, _frame: INTERRUPTS.append(signal.Signals(got).name))


def raise_if_interrupted() -> None:
    """KeyboardInterrupt again when a signal has asked to stop: one raised while a weakref
    callback or a destructor ran (h5py's run often) is printed and dropped by Python, and the
    work would go on. Called between steps of the work, where nothing drops it."""
    if INTERRUPTS:
        raise KeyboardInterrupt(f"signal {INTERRUPTS[-1]}")


# child processes start as a fresh interpreter: no inherited torch threads, locks or sessions
SPAWN = multiprocessing.get_context("spawn")


def worker_server(preload: list[str]) -> multiprocessing.context.BaseContext:
    """The context worker pools start from: multiprocessing's forkserver, one per process,
    whose server imports the modules `preload` names when it first starts (one already running
    keeps what it imported; a worker imports the rest itself), so that workers do not each
    import torch anew. The server is a fresh interpreter that runs nothing but its imports: no
    worker inherits a torch thread, lock or session. A worker has the environment the server
    started with: what it needs is passed to it."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(preload)
    return context


STOP_WAIT_S = 3.0  # a terminated process that has not ended by then is killed


def end_processes(
    processes: Sequence[BaseProcess], once_asked: Callable[[], None] = lambda: None
) -> None:
    """SIGTERM to each process still running, so it can clean up; `once_asked` then runs
    (while they end); whatever has not ended within STOP_WAIT_S is killed."""
    for process in processes:
        if process.is_alive():
            process.terminate()
    once_asked()
    for process in processes:
        process.join(STOP_WAIT_S)
        if process.is_alive():
            process.kill()
            process.join()


M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's mallopt parameters
KEEP_FREED_BYTES = 2**30  # above a training step's working set, which it keeps for the next
MALLOC_ENVIRONMENT = ("GLIBC_TUNABLES", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def keep_freed_memory() -> bool:
    """Have glibc's malloc serve every block from its heap, never from a mapping of its own,
    and trim the heap only once more than 1 GiB lies free at its top. By default a model's
    multi-megabyte activations go back to the kernel after each forward pass and fault in
    again on the next: about a thousand page faults per 200x88 perception frame
    (docs/benchmarks.md, bench_pipeline); a training batch's blocks are larger than the
    largest mmap threshold glibc takes (32 MiB), so only no mapping at all keeps them. Leaves
    malloc alone (False) where the C library is not glibc or the operator set its tunables."""
    if any(name in os.environ for name in MALLOC_ENVIRONMENT):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, KEEP_FREED_BYTES))
