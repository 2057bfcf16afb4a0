"""scripts/cpu_by_test.py counts a process a test starts for that test, with its CPU time."""

import json
import os
import subprocess
import sys

from tests.conftest import REPO

BUSY = "import time\nend = time.process_time() + 0.6\nwhile time.process_time() < end: pass"


def test_a_child_process_counts_for_the_test_its_environment_names(tmp_path):
    record = tmp_path / "cpu.json"
    # its arguments may name pytest's temporary folders: it is still the test's own process
    child = (
        f"import subprocess, sys; subprocess.run([sys.executable, '-c', {BUSY!r}, "
        "'/tmp/pytest-of-root/x'])"
    )
    run = subprocess.run(
        [sys.executable, "scripts/cpu_by_test.py", "--json", str(record), "--"]
        + [sys.executable, "-c", child],
        cwd=REPO,
        env={**os.environ, "PYTEST_CURRENT_TEST": "tests/x.py::test_busy (call)"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr
    busy = [p for p in json.loads(record.read_text()) if BUSY[:20] in p["command"]]
    assert len(busy) == 1 and busy[0]["test"] == "tests/x.py::test_busy"
    assert 0.4 <= busy[0]["cpu_s"] <= 2.0
    assert "tests/x.py::test_busy" in run.stdout.split("costliest tests:")[1]
