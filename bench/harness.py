"""Small timing helpers shared by the benchmarks; results print as rich tables."""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

from rich.console import Console
from rich.table import Table

# logs and pipes get a width that fits every table; a terminal keeps its own
console = Console(highlight=False, width=None if sys.stdout.isatty() else 120)


def time_per_call(fn: Callable[[], object], min_time_s: float = 0.5, repeats: int = 5) -> float:
    """Median seconds per call over `repeats` batches of at least `min_time_s` each."""
    fn()  # warm-up
    calls = 1
    while True:
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        if time.perf_counter() - start >= min_time_s / repeats:
            break
        calls *= 2
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - start) / calls)
    return statistics.median(samples)


def table(title: str, columns: list[str], rows: list[list[object]]) -> None:
    out = Table(title=title, title_justify="left")
    for column in columns:
        out.add_column(column, justify="right" if column != columns[0] else "left")
    for row in rows:
        out.add_row(*(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row))
    console.print(out)


@dataclass(frozen=True)
class Verdict:
    """A benchmark's measured ratio against its goal; `goal` None: context, judged by nothing."""

    name: str
    ratio: float
    goal: float | None = None
    higher_is_better: bool = True

    @property
    def met(self) -> bool:
        if self.goal is None:
            return True
        return self.ratio >= self.goal if self.higher_is_better else self.ratio <= self.goal

    def __str__(self) -> str:
        # a difference far below 1 (a tolerance's side) keeps its digits
        ratio = f"{self.ratio:.1e}" if 0 < abs(self.ratio) < 1e-3 else f"{self.ratio:.3f}"
        if self.goal is None:
            return f"{self.name}: ratio {ratio} (context, no goal)"
        sign = ">=" if self.higher_is_better else "<="
        return (
            f"{self.name}: ratio {ratio} (goal {sign} {self.goal}) "
            f"{'MET' if self.met else 'NOT MET'}"
        )


def verdict(name: str, ratio: float, goal: float, higher_is_better: bool = True) -> Verdict:
    return Verdict(name, ratio, goal, higher_is_better)
