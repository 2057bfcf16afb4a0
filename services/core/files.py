"""Writing a file so that a reader never sees half of it: write beside it, then rename."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path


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
