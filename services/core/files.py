"""Writing a file so that a reader never sees half of it (write beside it, then rename), and
making a cached file once when several processes share the cache (what a killed writer left
half-written is removed by the next one)."""

from __future__ import annotations

import contextlib
import glob
import os
import threading
from collections.abc import Iterator
from pathlib import Path

from filelock import FileLock


def partial_path(path: Path) -> Path:
    """Where `path` is written before it is renamed into place."""
    return path.with_name(f"{path.name}.partial")


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[Path]:
    """A path to write `path`'s new content to, renamed onto `path` when the block ends; on an
    error it is removed and `path` keeps what it held. The name is this process's and thread's,
    so that two writers of one file never write into each other's."""
    partial = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.partial")
    try:
        yield partial
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)


@contextlib.contextmanager
def made_once(path: Path) -> Iterator[bool]:
    """Holds `path`'s lock file (`path.lock`) across processes; yields whether `path` still has
    to be made. A second process that needs the same file waits for the first to make it and
    then finds it, instead of making it again beside it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(path.with_name(f"{path.name}.lock")):
        # a writer of `path` holds this lock, so any partial file of it now is one a killed
        # writer left (atomic_write removes its own otherwise)
        for stale in path.parent.glob(f"{glob.escape(path.name)}.*.partial"):
            stale.unlink(missing_ok=True)
        yield not path.exists()
