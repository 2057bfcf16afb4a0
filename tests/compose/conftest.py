"""The compose stack under test: built from this checkout, run by a real Docker engine.

`make compose-test` starts the engine (scripts/compose/engine.sh); these fixtures pick a base
image, stage local build inputs, build the one image, bring the five containers up on free host
ports, and take down exactly what they brought up: containers, network, volume, the built
image, and whatever the scripts noted in build/compose/created.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from services.core.settings import Settings
from services.stack.health import bearer_headers
from services.stack.launcher import free_port
from services.stack.processes import PROCESSES

REPO = Path(__file__).resolve().parents[2]
STATE = REPO / "build" / "compose"
PROJECT = "slr-compose-test"
IMAGE = f"{PROJECT}:latest"
BUILD_LABEL = PROJECT  # on every image our build makes, the intermediate ones too
SERVICES = tuple(p.name for p in PROCESSES)
HEALTHY_TIMEOUT_S = 300.0


def compose_command() -> list[str]:
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.fail("neither `docker compose` nor `docker-compose` is available (scripts/compose)")


def script(name: str, env: dict[str, str]) -> str:
    done = subprocess.run(
        [str(REPO / "scripts" / "compose" / name)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.fail(f"{name} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""


@dataclass
class Stack:
    compose: list[str]
    env: dict[str, str]
    router_port: int
    api_port: int
    timings: dict[str, float] = field(default_factory=dict)

    def run(self, *args: str, check: bool = True, timeout: float = 900) -> str:
        done = subprocess.run(
            [*self.compose, "-p", PROJECT, *args],
            cwd=REPO,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        if check and done.returncode != 0:
            raise AssertionError(f"{' '.join(args)} failed:\n{done.stdout[-2000:]}{done.stderr}")
        return done.stdout

    def container(self, service: str) -> str:
        found = self.run("ps", "--all", "-q", service).split()  # v2 lists running ones only
        assert found, f"no container for {service}"
        return found[0]

    def inspect(self, service: str) -> dict:
        done = subprocess.run(
            ["docker", "inspect", self.container(service)], capture_output=True, text=True
        )
        assert done.returncode == 0, f"docker inspect {service}: {done.stderr}"
        return json.loads(done.stdout)[0]

    def health(self, service: str) -> str:
        state = self.inspect(service)["State"]
        return state.get("Health", {}).get("Status", state["Status"])

    def wait_healthy(self, services: tuple[str, ...] = SERVICES, timeout: float = 120.0) -> float:
        """Seconds until every service's healthcheck passes."""
        start = time.monotonic()
        while True:
            states = {s: self.health(s) for s in services}
            if all(v == "healthy" for v in states.values()):
                return time.monotonic() - start
            if time.monotonic() - start > timeout:
                logs = self.run("logs", "--tail", "30", check=False)
                raise AssertionError(f"not healthy after {timeout:.0f} s: {states}\n{logs}")
            time.sleep(1.0)

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    def client(self) -> httpx.Client:
        """A REST client with the stack's token, as `slr` sends it."""
        headers = bearer_headers(Settings(api_token=self.env.get("SLR_API_TOKEN")))
        return httpx.Client(base_url=self.api, timeout=30.0, headers=headers)

    def bus_settings(self) -> Settings:
        """Settings for a tool on this host that joins the stack through the published port."""
        endpoint = f"tcp/127.0.0.1:{self.router_port}"
        return Settings(zenoh_connect=[endpoint], zenoh_listen=[endpoint], instance="host-tool")

    def record(self, what: str, seconds: float) -> None:
        self.timings[what] = round(seconds, 2)
        print(f"\n[compose] {what}: {seconds:.2f} s", flush=True)


def remove_built_images() -> None:
    listed = subprocess.run(
        ["docker", "images", "-q", "--filter", f"label=io.slr.build={BUILD_LABEL}"],
        capture_output=True,
        text=True,
    )
    ids = sorted(set(listed.stdout.split()))
    if ids:
        subprocess.run(["docker", "rmi", "-f", *ids], capture_output=True)


def remove_created(keep_images: bool) -> None:
    """Undo what the scripts noted: staged build files always, the images they made (a
    debootstrapped or pulled base) unless they are kept for the next run."""
    created = STATE / "created"
    if not created.exists():
        return
    kept = []
    for line in created.read_text().splitlines():
        kind, _, what = line.partition(" ")
        if kind == "file":
            (REPO / what).unlink(missing_ok=True)
        elif keep_images:
            kept.append(line)
        else:
            subprocess.run(["docker", "rmi", "-f", what], capture_output=True)
    if kept:
        created.write_text("".join(f"{line}\n" for line in kept))
    else:
        created.unlink()


@pytest.fixture(scope="session")
def stack() -> Iterator[Stack]:
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        pytest.fail("no Docker engine answers; run `make compose-test`, which starts one")
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLR_")}
    env["SLR_COMPOSE_STATE"] = str(STATE)
    keep = os.environ.get("SLR_COMPOSE_KEEP_IMAGES") == "1"
    router_port = free_port()
    api_port = free_port()
    while api_port == router_port:
        api_port = free_port()
    stack = Stack(compose_command(), env, router_port, api_port)
    try:
        base = script("base-image.sh", env)
        torch_index = script("stage-build.sh", env)
        env.update(
            SLR_IMAGE=IMAGE,
            SLR_BUILD_LABEL=BUILD_LABEL,
            SLR_BASE_IMAGE=base,
            SLR_TORCH_INDEX_URL=torch_index,
            SLR_ROUTER_PORT=str(stack.router_port),
            SLR_API_PORT=str(stack.api_port),
            SLR_API_TOKEN=secrets.token_urlsafe(24),  # compose passes it to the analysis API
        )
        started = time.monotonic()
        stack.run("build", "router")  # one image serves all five services
        stack.record("image build", time.monotonic() - started)
        started = time.monotonic()
        stack.run("up", "-d", "--no-build")
        stack.wait_healthy(timeout=HEALTHY_TIMEOUT_S)
        stack.record("up until every healthcheck passes", time.monotonic() - started)
        yield stack
    finally:
        if stack.timings:
            STATE.mkdir(parents=True, exist_ok=True)
            (STATE / "timings.json").write_text(json.dumps(stack.timings, indent=2) + "\n")
        down = stack.run("down", "--volumes", "--remove-orphans", "--timeout", "10", check=False)
        print(f"\n[compose] down:\n{down}", flush=True)
        if not keep:
            remove_built_images()
        remove_created(keep)
