"""Run every benchmark module (`bench/bench_*.py`), or those named on the command line."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path

from bench.harness import console
from services.runtime.process import keep_freed_memory


def main() -> None:
    keep_freed_memory()  # the model stages' malloc policy, so in-process rows compare alike
    names = sys.argv[1:] or sorted(
        m.name
        for m in pkgutil.iter_modules([str(Path(__file__).parent)])
        if m.name.startswith("bench_")
    )
    verdicts = []
    for name in names:
        module = importlib.import_module(f"bench.{name}")
        console.rule(f"[bold]{name}[/]: {module.__doc__.strip().splitlines()[0]}")
        verdicts.extend(module.run())
    console.rule("[bold]summary")
    for line in verdicts:
        console.print(line)


if __name__ == "__main__":
    main()
