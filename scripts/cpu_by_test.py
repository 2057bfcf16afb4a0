"""Where a test run's CPU goes: runs a command (default: the suite as `make test` runs it) and
reads every process's CPU time from /proc as it runs, each process started after the command
counted for the test whose name its environment carries (PYTEST_CURRENT_TEST, inherited by
what a test starts). Prints CPU-s by test file and the costliest tests; `--json PATH` keeps
every process's record. Linux only; a process that lives under one sampling interval is
missed. Pool workers fork from their process's worker server and carry its environment: those of
a pool started inside a pytest process count for the test that first started that server.

    .venv/bin/python scripts/cpu_by_test.py --json cpu.json -- .venv/bin/pytest -n 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")
INTERVAL_S = 0.3
YOUNG_S = 2.0
DEFAULT = [sys.executable, "-m", "pytest", "-n", "2", "--dist", "loadgroup"]


def boot_ticks_now() -> float:
    """Ticks since boot, the clock /proc/PID/stat's start times count in."""
    return float(Path("/proc/uptime").read_text().split()[0]) * TICK


def read_process(pid: str) -> tuple[int, float] | None:
    """(start time in ticks since boot, CPU seconds so far), None once it has gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return int(fields[19]), (int(fields[11]) + int(fields[12])) / TICK


def describe(pid: str) -> tuple[str, str]:
    """The process's command line and the test it was started for ("" for none)."""
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return "", ""
    test = next(
        (v[len(b"PYTEST_CURRENT_TEST=") :] for v in environ if v.startswith(b"PYTEST_CURRENT_")),
        b"",
    )
    return command.strip()[:300], test.decode(errors="replace").split(" (")[0]


def sample(command: list[str]) -> tuple[int, list[dict]]:
    started = boot_ticks_now() - TICK  # a tick of slack for the clock's rounding
    run = subprocess.Popen(command)
    me = str(os.getpid())
    seen: dict[tuple[str, int], dict] = {}
    while True:
        for pid in filter(str.isdigit, os.listdir("/proc")):
            now = read_process(pid)
            if now is None or now[0] < started or pid == me:
                continue
            key = (pid, now[0])
            # a child shows its parent's command line until it execs: read again while young
            if key not in seen or boot_ticks_now() - now[0] < YOUNG_S * TICK:
                process_command, test = describe(pid)
                if process_command or key not in seen:  # empty: it went while being read
                    seen[key] = {"pid": int(pid), "command": process_command, "test": test}
            seen[key]["cpu_s"] = now[1]
        if run.poll() is not None:
            return run.returncode, list(seen.values())
        time.sleep(INTERVAL_S)


PYTEST_PROCESSES = ("bin/pytest", "-m pytest", "exec(eval(sys.stdin")  # main, xdist workers


def where(process: dict) -> str:
    if any(mark in process["command"] for mark in PYTEST_PROCESSES):
        return "(the pytest processes: tests run in them)"
    return process["test"] or "(no test in its environment)"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write every process's record here")
    parser.add_argument("--top", type=int, default=15, help="how many tests to list")
    parser.add_argument("command", nargs="*", help="what to run (after --)")
    args = parser.parse_args()
    returncode, processes = sample(args.command or DEFAULT)
    by_test: dict[str, float] = defaultdict(float)
    for process in processes:
        by_test[where(process)] += process["cpu_s"]
    by_file: dict[str, float] = defaultdict(float)
    for test, cpu in by_test.items():
        by_file[test.split("::")[0]] += cpu
    total = sum(by_test.values())
    print(f"\n{len(processes)} processes, {total:.0f} CPU-s")
    for title, rows in (("by test file", by_file), ("costliest tests", by_test)):
        print(f"\n{title}:")
        for name, cpu in sorted(rows.items(), key=lambda row: -row[1])[: args.top]:
            print(f"{cpu:8.1f}  {name}")
    if args.json is not None:
        args.json.write_text(json.dumps(processes, indent=1))
    return returncode


if __name__ == "__main__":
    sys.exit(main())
