"""`slr up`: run the router and every service as child processes and stop them all cleanly.

Children run in their own sessions, so a terminal's Ctrl-C reaches only the launcher, which
forwards SIGTERM to each (router last) and kills whatever is left after the grace period. A
child that dies stops the rest, and the launcher says which one and why.
"""

from __future__ import annotations

import collections
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from services.core.bus import Bus
from services.core.secure import VIEWER, CertSet
from services.core.settings import SECURITY_ENV, Settings
from services.stack.processes import ProcessSpec

STOP_GRACE_S = 4.0  # SIGTERM, then SIGKILL: everything is gone within 5 s
READY_TIMEOUT_S = 60.0


class StartupError(RuntimeError):
    pass


@dataclass
class Child:
    spec: ProcessSpec
    process: subprocess.Popen
    tail: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=20))

    @property
    def pid(self) -> int:
        return self.process.pid

    def exited(self) -> int | None:
        return self.process.poll()

    def why(self) -> str:
        code = self.process.returncode
        reason = f"signal {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
        last = "\n".join(f"    {line}" for line in list(self.tail)[-8:]) or "    (no output)"
        return f"{self.spec.name} ({self.spec.module}) stopped with {reason}; last output:\n{last}"


SOCKET_PROTOCOLS = ("tcp", "tls")  # both a TCP socket: a port probe says the router listens


def tcp_endpoint(endpoints: list[str]) -> tuple[str, int] | None:
    """(host, port) of the first tcp or tls endpoint, with wildcard hosts made local."""
    for endpoint in endpoints:
        proto, _, address = endpoint.partition("/")
        if proto not in SOCKET_PROTOCOLS:
            continue
        host, _, port = address.rpartition(":")
        host = host.strip("[]")
        if host in ("0.0.0.0", "", "::"):
            host = "127.0.0.1"
        return host, int(port.split("#")[0])
    return None


def as_tls(endpoint: str) -> str:
    """`tcp/host:port` as `tls/host:port`: the secure router listens on the same address."""
    proto, _, address = endpoint.partition("/")
    return f"tls/{address}" if proto in SOCKET_PROTOCOLS else endpoint


def port_open(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex((host, port)) == 0


class Supervisor:
    """Runs the router and the services; with `secure` (a `slr certs` set), the router listens
    on tls/ with users and access control, on the set's endpoint unless the settings name one
    (SLR_ZENOH_LISTEN), and each service logs in as its own user."""

    def __init__(
        self,
        settings: Settings,
        specs: list[ProcessSpec],
        echo: Callable[[str], None],
        stop: threading.Event,
        secure: CertSet | None = None,
    ):
        self.settings = settings
        self.specs = specs
        self.echo = echo
        self.children: list[Child] = []
        self.stop = stop
        self.secure = secure
        self.extra_env: dict[str, str] = {}
        listen = settings.zenoh_listen
        if secure is not None and "zenoh_listen" not in settings.model_fields_set:
            listen = [secure.router_listen]  # where the set's env files say the router is
        router = tcp_endpoint(listen)
        if router is None:
            raise StartupError("SLR_ZENOH_LISTEN names no tcp or tls endpoint for the router")
        self.router_host, self.router_port = router
        sockets = [e for e in listen if e.partition("/")[0] in SOCKET_PROTOCOLS]
        proto = "tls" if secure is not None else sockets[0].partition("/")[0]
        self.connect = f"{proto}/{self.router_host}:{self.router_port}"
        self.listen = [as_tls(endpoint) if secure is not None else endpoint for endpoint in listen]

    def child_env(self, spec: ProcessSpec | None = None) -> dict[str, str]:
        env = dict(os.environ)
        if any(s.name == "control" for s in self.specs):  # the learned pipeline drives
            env.setdefault("SLR_SIM_CLOSED_LOOP", "true")
        env.update(self.extra_env)
        env.update(
            SLR_ZENOH_CONNECT=self.connect,
            SLR_ZENOH_LISTEN=",".join(self.listen),
            SLR_NAMESPACE=self.settings.namespace,
            PYTHONUNBUFFERED="1",
        )
        if self.secure is not None and spec is not None:
            for name in SECURITY_ENV:  # the operator's own login must not reach a service
                env.pop(name, None)
            if spec.name == "router":
                env.update(self.secure.router_env(",".join(self.listen)))
            else:
                env.update(self.secure.client_env(spec.name, self.connect))
        return env

    def spawn(self, spec: ProcessSpec) -> Child:
        process = subprocess.Popen(
            [sys.executable, "-m", spec.module],
            env=self.child_env(spec),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C goes to us; we forward it
            text=True,
            bufsize=1,
        )
        child = Child(spec, process)
        threading.Thread(target=self._pump, args=(child,), daemon=True).start()
        self.children.append(child)
        return child

    def _pump(self, child: Child) -> None:
        assert child.process.stdout is not None
        for line in child.process.stdout:
            line = line.rstrip()
            child.tail.append(line)
            self.echo(f"[{child.spec.name}] {line}")

    def dead_child(self) -> Child | None:
        return next((c for c in self.children if c.exited() is not None), None)

    def wait_until(self, ready: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not ready():
            dead = self.dead_child()
            if dead is not None:
                dead.process.wait()
                time.sleep(0.2)  # let the pump thread read the last lines
                raise StartupError(f"{dead.spec.name} died at start: {dead.why()}")
            if self.stop.is_set():
                raise StartupError("interrupted while starting")
            if time.monotonic() > deadline:
                raise StartupError(f"timed out after {READY_TIMEOUT_S:.0f} s waiting for {what}")
            time.sleep(0.1)

    def start(self) -> None:
        if port_open(self.router_host, self.router_port):
            raise StartupError(
                f"{self.router_host}:{self.router_port} is already in use: another router or "
                "slr up is running (set SLR_ZENOH_LISTEN to use another port)"
            )
        router, *services = self.specs
        self.spawn(router)
        self.wait_until(lambda: port_open(self.router_host, self.router_port), "the router")
        for spec in services:
            self.spawn(spec)
        if services:
            wanted = {s.name for s in services}
            client = self.settings.model_copy(update={"zenoh_connect": [self.connect]})
            if self.secure is not None:  # asks only who is alive: the viewer may
                client = client.model_copy(update=self.secure.client_settings(VIEWER, self.connect))
            with Bus.connect(client, "launcher") as bus:
                self.wait_until(
                    lambda: wanted <= {p["service"] for p in bus.alive(timeout_s=0.5)},
                    "every service's liveliness token",
                )

    def watch(self) -> Child | None:
        """Block until a stop is asked for (None) or a child dies (that child)."""
        while not self.stop.wait(0.2):
            dead = self.dead_child()
            if dead is not None:
                dead.process.wait()
                time.sleep(0.2)
                return dead
        return None

    def shutdown(self) -> float:
        """SIGTERM every child (router last), SIGKILL what is left after the grace period."""
        started = time.monotonic()
        for child in reversed(self.children):
            if child.exited() is None:
                child.process.send_signal(signal.SIGTERM)
        deadline = started + STOP_GRACE_S
        for child in reversed(self.children):
            try:
                child.process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.echo(f"{child.spec.name} did not stop in {STOP_GRACE_S:.0f} s: killing it")
                child.process.kill()
                child.process.wait()
        return time.monotonic() - started


def wait_for_port(
    host: str, port: int, timeout_s: float = 15.0, process: subprocess.Popen | None = None
) -> None:
    deadline = time.monotonic() + timeout_s
    while not port_open(host, port):
        if process is not None and process.poll() is not None:
            raise StartupError(f"process exited with {process.returncode} before {host}:{port}")
        if time.monotonic() > deadline:
            raise StartupError(f"nothing listens on {host}:{port} after {timeout_s:.0f} s")
        time.sleep(0.05)


def stop_process(process: subprocess.Popen, timeout_s: float = STOP_GRACE_S) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]
