"""Processes the tests and benchmarks start: a standalone router, and `slr up` as a child whose
output is read all along."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator

import psutil

from services.stack.launcher import StartupError, stop_process, tcp_endpoint, wait_for_port


@contextlib.contextmanager
def router_process(endpoint: str, env: dict[str, str] | None = None) -> Iterator[str]:
    """A standalone router (`python -m services.router`) on `endpoint`."""
    host, port = tcp_endpoint([endpoint]) or (None, None)
    if host is None:
        raise StartupError(f"{endpoint!r} is not a tcp endpoint")
    child_env = dict(env or os.environ)
    child_env.update(SLR_ZENOH_LISTEN=endpoint, PYTHONUNBUFFERED="1")
    process = subprocess.Popen(
        [sys.executable, "-m", "services.router"],
        env=child_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for_port(host, port, process=process)
        yield endpoint
    finally:
        stop_process(process)


RUNNING_LINE = "Ctrl-C stops everything"  # what `slr up` prints once every process is up


class UpProcess:
    """`slr up` as a child process, for the tests and benchmarks that drive a whole stack: its
    output is read all along (so it never blocks on a full pipe) and kept for their messages."""

    def __init__(self, env: dict[str, str], cwd: str | os.PathLike[str] | None = None):
        self.process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "up"],
            env=env,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.running = threading.Event()
        threading.Thread(target=self._pump, name="slr-up-output", daemon=True).start()

    def _pump(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line)
            if RUNNING_LINE in line:
                self.running.set()
        self.running.set()  # it exited: nobody waits for a line that never comes

    @property
    def output(self) -> str:
        return "".join(self.lines[-60:])

    def failed(self, why: str) -> StartupError:
        return StartupError(f"{why}; slr up said:\n{self.output}")

    def wait_running(self, timeout_s: float) -> None:
        """Until every process is up; StartupError (with its output) when it is not in time."""
        if not self.running.wait(timeout_s):
            raise self.failed(f"slr up did not start in {timeout_s:.0f} s")
        if self.process.poll() is not None:
            raise self.failed(f"slr up exited with {self.process.returncode}")

    def wait_healthy(self, api_url: str, timeout_s: float) -> None:
        """Until the analysis service's /health answers 200: it serves and holds the bus."""
        deadline = time.monotonic() + timeout_s
        self.wait_running(timeout_s)
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise self.failed(f"slr up exited with {self.process.returncode}")
            # not serving yet (URLError), or 503 while it waits (HTTPError): both OSErrors
            with (
                contextlib.suppress(OSError),
                urllib.request.urlopen(f"{api_url}/health", timeout=2) as answer,
            ):
                if answer.status == 200:
                    return
            time.sleep(0.5)
        raise self.failed(f"no 200 from {api_url}/health in {timeout_s:.0f} s")

    def stop(self, timeout_s: float = 10.0) -> None:
        stop_process(self.process, timeout_s=timeout_s)


def training_workers(parent: psutil.Process) -> set[int]:
    """The pids of `parent`'s training workers: what its worker server (multiprocessing's
    forkserver, among its children) has forked."""
    workers = set()
    for server in parent.children():
        try:  # a short-lived child may end, or be a zombie, between the listing and the read
            if "multiprocessing.forkserver" in " ".join(server.cmdline()):
                workers.update(child.pid for child in server.children())
        except psutil.NoSuchProcess:
            continue
    return workers


def kernel_signatures() -> dict[str, int]:
    """Run in a pool worker before anything else: how many compiled signatures each of the
    models' numba kernels holds there (none where the worker has yet to load them)."""
    from services.models import one_hot_conv, relu_max_pool

    kernels = {
        "one_hot_conv._forward": one_hot_conv._forward,
        "one_hot_conv._weight_grad": one_hot_conv._weight_grad,
        "relu_max_pool._forward": relu_max_pool._forward,
        "relu_max_pool._backward": relu_max_pool._backward,
    }
    return {name: len(kernel.signatures) for name, kernel in kernels.items()}
