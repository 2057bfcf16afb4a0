"""Process plumbing the service shells share: logging, clean shutdown on signals, and (for the
model stages) the allocator setting that keeps activations from faulting in again per message."""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading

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


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
HEAP_BLOCK_MAX_BYTES = 32 * 2**20  # glibc's largest mmap threshold on 64-bit
KEEP_FREED_BYTES = 64 * 2**20
MALLOC_ENVIRONMENT = ("GLIBC_TUNABLES", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def keep_freed_memory() -> bool:
    """Have glibc's malloc serve blocks up to 32 MiB from its heap and trim the heap only once
    more than 64 MiB lies free at its top. By default a model's multi-megabyte activations go
    back to the kernel after each forward pass and fault in again on the next: about a
    thousand page faults per 200x88 perception frame (docs/benchmarks.md, bench_pipeline).
    Work that frees more than 64 MiB at once is still trimmed. Leaves malloc alone (False)
    where the C library is not glibc or the operator set its tunables."""
    if any(name in os.environ for name in MALLOC_ENVIRONMENT):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, HEAP_BLOCK_MAX_BYTES)) and bool(
        mallopt(M_TRIM_THRESHOLD, KEEP_FREED_BYTES)
    )
