"""A long command's progress: a bar on stderr at a terminal, timestamped lines without one."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from rich.console import Console

from services.cli.common import errors
from services.runtime.process import raise_if_interrupted

T = TypeVar("T")


class ProgressLines:
    """Progress as timestamped lines on stderr, for a log rather than a terminal (a redirect,
    nohup, a container's log), where a live bar would show nothing until the work ends: a
    line when a stage's text is new, at least `every_s` seconds apart otherwise (two workers'
    stages take turns in the text), and the final state. It takes the calls a rich `Progress`
    takes here."""

    def __init__(self, console: Console, every_s: float = 30.0, least_s: float = 1.0):
        self.console, self.every_s, self.least_s = console, every_s, least_s
        self.description, self.completed, self.total = "", 0.0, None
        self.shown, self.shown_text, self.seen = -float("inf"), None, set()

    def add_task(self, description: str, total: float | None = None) -> int:
        self.description, self.total = description, total
        self.show(force=True)
        return 0

    def update(
        self,
        task: int,
        *,
        completed: float | None = None,
        total: float | None = None,
        description: str | None = None,
    ) -> None:
        self.completed = self.completed if completed is None else completed
        self.total = self.total if total is None else total
        self.description = self.description if description is None else description
        self.show()

    def show(self, force: bool = False) -> None:
        """`force`: the first and the last line, left out when the line before says the same."""
        done = f"{self.completed:g}" + ("" if self.total is None else f"/{self.total:g}")
        percent = f" {100 * self.completed / self.total:3.0f}%" if self.total else ""
        text = f"{self.description}{percent} ({done})"
        since = time.monotonic() - self.shown
        new = self.description not in self.seen
        due = since >= self.every_s or (new and since >= self.least_s)
        if (force and text != self.shown_text) or (due and not force):
            line = f"{time.strftime('%H:%M:%S')} {text}"
            self.console.print(line, markup=False, soft_wrap=True)  # whole, for grep
            self.shown, self.shown_text = time.monotonic(), text
            self.seen.add(self.description)


@contextlib.contextmanager
def progress_bar(description: str, total: float | None) -> Iterator[tuple[Any, Any]]:
    """A bar on stderr and its task; the task's description is the bar's text, so a stage's
    message shows as the work goes (`bar.update(task, description=...)`). Without a
    terminal the bar is timestamped lines (`ProgressLines`)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.table import Column

    if not errors.is_terminal:
        lines = ProgressLines(errors)
        task = lines.add_task(description, total=total)
        yield lines, task
        lines.show(force=True)
        return
    with Progress(
        # a long stage text folds onto a second line rather than pushing the bar out
        TextColumn("{task.description}", table_column=Column(ratio=1, overflow="fold")),
        BarColumn(bar_width=20),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=errors,
        transient=False,
    ) as bar:
        yield bar, bar.add_task(description, total=total)


def with_percent_bar(description: str, work: Callable[[Callable[[float, str], None]], T]) -> T:
    """Run `work(progress)` under a 0..100 % bar; `progress(fraction, message)` moves it.
    Interrupted (Ctrl-C, SIGTERM), it says what was kept before the command ends."""
    try:
        with progress_bar(description, 100) as (bar, task):

            def moved(fraction: float, message: str) -> None:
                raise_if_interrupted()  # a Ctrl-C that Python dropped still ends the work
                text = f"{description}: {message}"
                bar.update(task, completed=round(fraction * 100), description=text)

            return work(moved)
    except KeyboardInterrupt:
        errors.print(
            f"{description}: stopped. What finished is kept (trained models in the cache, a "
            "search's finished steps); the same command goes on from there.",
            markup=False,
        )
        raise
