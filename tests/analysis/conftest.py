import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx

from services.stack.launcher import free_port, stop_process
from tests.conftest import REPO


@dataclass
class ServedApi:
    url: str
    process: subprocess.Popen


def analysis_process(env: dict[str, str], output=subprocess.PIPE) -> subprocess.Popen:
    """`python -m services.analysis` with `env`; its log (stderr) to `output`."""
    return subprocess.Popen(
        [sys.executable, "-m", "services.analysis"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=output,
        text=True,
    )


@contextlib.contextmanager
def served_api(data_dir: Path, **env: str) -> Iterator[ServedApi]:
    """The analysis service (`python -m services.analysis`) on a free loopback port with these
    SLR_* settings; without SLR_ZENOH_CONNECT, no router at its endpoint: it serves, waiting for
    the bus."""
    port = free_port()
    child_env = {k: v for k, v in os.environ.items() if not k.startswith("SLR_")}
    child_env.update(
        PYTHONPATH=str(REPO),
        SLR_API_HOST="127.0.0.1",
        SLR_API_PORT=str(port),
        SLR_DATA_DIR=str(data_dir),
        SLR_ZENOH_CONNECT=f"tcp/127.0.0.1:{free_port()}",
    )
    child_env.update(env)
    process = analysis_process(child_env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(f"{url}/health", timeout=2)  # 503: it answers, waiting for the bus
                break
            except httpx.HTTPError:
                pass
            if process.poll() is not None:
                raise AssertionError(f"the API exited at start: {process.stderr.read()}")
            assert time.monotonic() < deadline, "the API did not come up"
            time.sleep(0.2)
        yield ServedApi(url, process)
    finally:
        stop_process(process)
