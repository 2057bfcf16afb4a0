"""Run every benchmark module (`bench/bench_*.py`), or those named on the command line
(`training` or `bench_training`); `--json PATH` has a module that writes a record (training)
write it there. Exits 1 when a goal is not met."""

from __future__ import annotations

import argparse
import importlib
import inspect
import pkgutil
import sys
from pathlib import Path

from bench.harness import console
from services.runtime.process import keep_freed_memory


def modules() -> list[str]:
    return sorted(
        m.name
        for m in pkgutil.iter_modules([str(Path(__file__).parent)])
        if m.name.startswith("bench_")
    )


def main() -> None:
    known = modules()
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument("names", nargs="*", help=f"of {', '.join(known)} (default: all)")
    parser.add_argument("--json", type=Path, help="where a module that keeps a record writes it")
    args = parser.parse_args()
    names = [n if n.startswith("bench_") else f"bench_{n}" for n in args.names] or known
    unknown = [n for n in names if n not in known]
    if unknown:
        parser.error(f"no benchmark {', '.join(unknown)}; known: {', '.join(known)}")
    loaded = [importlib.import_module(f"bench.{name}") for name in names]
    recording = [m for m in loaded if "json_path" in inspect.signature(m.run).parameters]
    if args.json is not None and len(recording) != 1:
        parser.error("--json needs exactly one benchmark that writes a record (training)")
    keep_freed_memory()  # the model stages' malloc policy, so in-process rows compare alike
    verdicts = []
    for name, module in zip(names, loaded, strict=True):
        console.rule(f"[bold]{name}[/]: {module.__doc__.strip().splitlines()[0]}")
        kwargs = {"json_path": args.json} if module in recording and args.json else {}
        verdicts.extend(module.run(**kwargs))
    console.rule("[bold]summary")
    for line in verdicts:
        console.print(str(line))
    missed = [v for v in verdicts if not v.met]
    if missed:
        console.print(f"{len(missed)} goal(s) not met")
        sys.exit(1)


if __name__ == "__main__":
    main()
