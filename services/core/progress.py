"""Progress of long work as every layer reports it: a callable taking the fraction done (0..1)
and a message. `within` maps a part's progress into the whole's; `quiet` is progress nobody
watches. Imports nothing of the project."""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[float, str], None]


def within(progress: Progress, lo: float, hi: float, stage: str = "") -> Progress:
    """`progress` of a part of the work that spans lo..hi of the whole; its messages follow
    `stage: ` when a stage is named."""
    prefix = f"{stage}: " if stage else ""
    return lambda p, message: progress(lo + (hi - lo) * p, prefix + message)


def quiet(done: float, message: str) -> None:
    """Progress that nobody watches."""
